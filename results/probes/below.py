"""The cells below the paper by the authors' statistic, and whether the same runs could have reached it.

For each cell of DIR/summary.csv whose authors' statistic is below the paper's value: over how
wide a range its five seed means (CartPole, no cross-evaluation) or its 25 (agent, command)
pair medians (Acrobot, LunarLander: cross.json) lie, and how many of them reach the paper.

Usage, from the checkout: python results/probes/below.py results
"""

import csv
import json
import sys
from pathlib import Path

import numpy as np


def main(out: Path) -> None:
    with open(out / "summary.csv", newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    for row in rows:
        if not row["paper_mean"] or float(row["authors_value"]) >= float(row["paper_mean"]):
            continue
        ours, paper = float(row["authors_value"]), float(row["paper_mean"])
        cross = out / row["env"] / row["learner"] / "cross.json"
        if cross.exists():
            values = [float(np.median(p["returns"])) for p in json.loads(cross.read_text(encoding="utf-8"))["pairs"]]
            what = "pair medians"
        else:
            values = [float(v) for v in row["seed_means"].split()]
            what = "seed means"
        reach = sum(v >= paper for v in values)
        print(
            f"{row['env']} {row['learner']}: {ours:.2f} [{paper:.2f}]; {len(values)} {what} "
            f"{min(values):.2f} to {max(values):.2f}, {reach} at or above the paper"
        )


if __name__ == "__main__":
    main(Path(sys.argv[1]))
