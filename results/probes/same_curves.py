"""Does a re-run reproduce the runs it repeats? Each curve.csv of a grid folder against the same
run's committed curve (at a git revision) or against another folder's, all columns but the last
(seconds, which is wall time). Where both sides have them, also the run's exploratory commands
(commands.csv) and its evaluation's returns (result.json's eval_returns).

Training is deterministic per seed, so a re-run of an unchanged learner on the same kind of
machine must give the same curve, row for row; a shorter re-run (--iterations N) is compared on
its N rows. Prints one line per run and a count.

Usage, from the checkout:
  python results/probes/same_curves.py DIR [REV]     against results/ as committed at REV (HEAD)
  python results/probes/same_curves.py DIR OTHER     against the grid folder OTHER
"""

import json
import subprocess
import sys
from pathlib import Path


def other_file(against: str, run: Path) -> str | None:
    if Path(against).is_dir():
        path = Path(against) / run
        return path.read_text(encoding="utf-8") if path.exists() else None
    shown = subprocess.run(
        ["git", "show", f"{against}:results/{run.as_posix()}"], capture_output=True, encoding="utf-8"
    )
    return shown.stdout if shown.returncode == 0 else None


def main(folder: Path, against: str) -> None:
    same = differ = 0
    for curve in sorted(folder.glob("*/*/seed*/curve.csv")):
        run = curve.relative_to(folder)
        theirs = other_file(against, run)
        if theirs is None:
            print(f"{run}: not in {against}")
            continue
        ours = [row.rsplit(",", 1)[0] for row in curve.read_text(encoding="utf-8").splitlines()]
        theirs = [row.rsplit(",", 1)[0] for row in theirs.splitlines()][: len(ours)]
        if ours != theirs:
            differ += 1
            first = next(i for i, (a, b) in enumerate(zip(ours, theirs, strict=False)) if a != b)
            print(f"{run}: DIFFERS from iteration {first}")
            continue
        also, other = [], []  # what else was compared, and what of it differs
        if len(ours) == len(theirs) and (theirs_commands := other_file(against, run.with_name("commands.csv"))):
            also.append("commands")
            if (folder / run.with_name("commands.csv")).read_text(encoding="utf-8") != theirs_commands:
                other.append("commands")
        if len(ours) == len(theirs) and (theirs_result := other_file(against, run.with_name("result.json"))):
            also.append("evaluation")
            mine = json.loads((folder / run.with_name("result.json")).read_text(encoding="utf-8"))
            if mine["eval_returns"] != json.loads(theirs_result)["eval_returns"]:
                other.append("evaluation")
        if other:
            differ += 1
            print(f"{run}: the same curve, but its {' and '.join(other)} DIFFER")
        else:
            same += 1
            print(f"{run}: identical ({len(ours) - 1} iterations{''.join(', ' + a for a in also)})")
    print(f"{same} identical, {differ} different")


if __name__ == "__main__":
    main(Path(sys.argv[1]), sys.argv[2] if len(sys.argv) > 2 else "HEAD")
