"""What does loading a committed agent cost, before and now? Loads each committed agent
(results/agents/NAME/agent.zip) as committed at REV with udrl as committed at REV, and as it is in
the working tree with the working tree's udrl, alternately, and prints the median seconds of
each, their ratio and the two files' sizes. (udrl before 1.1 read its model with skops: pip install
skops==0.16.0 for REVs before the agent file became data.)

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


def at(rev: str, path: str) -> bytes:
    return subprocess.run(["git", "show", f"{rev}:{path}"], capture_output=True, cwd=HERE, check=True).stdout


def main(rev: str, repeats: int) -> None:
    folder = Path(tempfile.mkdtemp())
    (folder / "udrl_before.py").write_bytes(at(rev, "udrl.py"))
    old, new = module("udrl_before", folder / "udrl_before.py"), module("udrl", HERE / "udrl.py")
    for path in sorted((HERE / "results" / "agents").glob("*/agent.zip")):
        before = folder / f"{path.parent.name}.zip"
        before.write_bytes(at(rev, path.relative_to(HERE).as_posix()))
        seconds = {"before": [], "now": []}
        for _ in range(repeats):
            for way, udrl, file in (("before", old, before), ("now", new, path)):
                start = time.perf_counter()
                udrl.load_agent(file, quiet=True)
                seconds[way].append(time.perf_counter() - start)
        a, b = (statistics.median(seconds[way]) for way in ("before", "now"))
        sizes = f"{before.stat().st_size / 1e6:.2f} MB -> {path.stat().st_size / 1e6:.2f} MB"
        print(f"{path.parent.name:38s} before {a:.3f} s, now {b:.3f} s: {b / a:.2f}x; {sizes}")


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]) if len(sys.argv) > 2 else 5)
