"""Is udrl.train from a script as fast as the command line? nn on CartPole-v0 for 10 iterations
(seed 42), on cores kept busy by one spinning process, three ways, alternately: udrl.train from a
script with udrl as committed at REV (train did not limit threads), udrl.train from a script with
the working tree's udrl, and `python udrl.py` (which limits them for the whole process). Prints
each way's median seconds and its ratio to the command line's.

Usage, from the checkout: python results/probes/train_threads.py REV [REPEATS]   (default 3)
"""

import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parents[2]
FLAGS = ["--env", "CartPole-v0", "--learner", "nn", "--iterations", "10", "--eval-episodes", "1", "--quiet"]
SCRIPT = "import sys; sys.path.insert(0, {folder!r}); import udrl; "
SCRIPT += "udrl.train(udrl.Agent(udrl.Settings(env='CartPole-v0', learner='nn', iterations=10)))"


def main(rev: str, repeats: int) -> None:
    before = Path(tempfile.mkdtemp())
    source = subprocess.run(["git", "show", f"{rev}:udrl.py"], capture_output=True, encoding="utf-8", cwd=HERE)
    (before / "udrl.py").write_text(source.stdout, encoding="utf-8")
    ways = {
        f"script, udrl at {rev}": [sys.executable, "-c", SCRIPT.format(folder=str(before))],
        "script, udrl now": [sys.executable, "-c", SCRIPT.format(folder=str(HERE))],
        "command line, udrl now": [sys.executable, str(HERE / "udrl.py"), *FLAGS],
    }
    spinner = subprocess.Popen([sys.executable, "-c", "while True: pass"])  # a busy core
    try:
        seconds = {way: [] for way in ways}
        for _ in range(repeats):
            for way, command in ways.items():
                start = time.perf_counter()
                subprocess.run(command, check=True, capture_output=True)
                seconds[way].append(time.perf_counter() - start)
    finally:
        spinner.kill()
    line = statistics.median(seconds["command line, udrl now"])
    for way, found in seconds.items():
        print(f"{way:28s} {statistics.median(found):6.1f} s  ({statistics.median(found) / line:.2f}x the command line)")


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]) if len(sys.argv) > 2 else 3)
