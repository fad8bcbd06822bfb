"""What do the checks of a loaded agent cost? Loads each committed agent (results/agents/) with
udrl as committed at REV (before the checks) and with the working tree's udrl, alternately, and
prints the median seconds of each and their ratio.

Usage, from the checkout: python results/probes/load_cost.py REV [REPEATS]   (default 5)
"""

import importlib.util
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parents[2]


def module(name: str, path: Path):
    spec = importlib.util.spec_from_file_location(name, path)
    found = importlib.util.module_from_spec(spec)
    sys.modules[name] = found
    spec.loader.exec_module(found)
    return found


def main(rev: str, repeats: int) -> None:
    before = Path(tempfile.mkdtemp()) / "udrl_before.py"
    before.write_text(
        subprocess.run(
            ["git", "show", f"{rev}:udrl.py"], capture_output=True, encoding="utf-8", cwd=HERE, check=True
        ).stdout,
        encoding="utf-8",
    )
    old, new = module("udrl_before", before), module("udrl", HERE / "udrl.py")
    for path in sorted((HERE / "results" / "agents").glob("*/agent.zip")):
        seconds = {"before": [], "now": []}
        for _ in range(repeats):
            for way, udrl in (("before", old), ("now", new)):
                start = time.perf_counter()
                udrl.load_agent(path, quiet=True)
                seconds[way].append(time.perf_counter() - start)
        a, b = (statistics.median(seconds[way]) for way in ("before", "now"))
        print(f"{path.parent.name:38s} before {a:.3f} s, now {b:.3f} s: {b / a:.2f}x")


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]) if len(sys.argv) > 2 else 5)
