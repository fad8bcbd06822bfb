"""The distilled rules of a grid folder, per learner and depth: the rules' return beside the agent's.

Reads DIR/ENV/<learner>/seed<k>/rules.csv, written by a grid run with --rules (for the
committed CartPole-v1 runs: python udrl.py --env CartPole-v1 --learner rf nn --seeds 5
--jobs 2 --out results --rules 1,2,3,4). Prints, per learner and depth, the mean over seeds
of the rules' and the agents' evaluation (100 greedy episodes each, the same command and
episode seeds), each seed's rules return, the mean agreement on the rules' own states, at
how many seeds the rules come within 5% of their agent, the mean obedience error of the rules
and of the agents (udrl.obedience_error), and at how many seeds the rules keep both the return
and the obedience (udrl.keeps_return and udrl.keeps_command: what --rules prints).

Usage, from the checkout: python results/probes/rules_table.py results CartPole-v1
"""

import csv
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
import udrl


def main(out: Path, env: str) -> None:
    print(f"{env}: rules distilled from each seed's agent (mean over seeds)\n")
    print(
        "| learner | depth | rules' return | agents' return | each seed's rules | agreement | within 5% "
        "| rules' obedience error | agents' | keep both |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for learner in sorted(p.name for p in (out / env).iterdir() if p.is_dir()):
        tables = {}
        for path in sorted((out / env / learner).glob("seed*/rules.csv")):
            with open(path, newline="", encoding="utf-8") as f:
                tables[path.parent.name] = list(csv.DictReader(f))
        if not tables:
            continue
        depths = sorted({int(r["depth"]) for rows in tables.values() for r in rows})
        for depth in depths:
            rows = [r for rs in tables.values() for r in rs if int(r["depth"]) == depth]
            rules = np.array([float(r["return_mean"]) for r in rows])
            agents = np.array([float(r["agent_return_mean"]) for r in rows])
            agreement = np.mean([float(r["agreement_on_rules_states"]) for r in rows])
            near = int(np.sum(rules >= agents - 0.05 * np.abs(agents)))
            each = " ".join(f"{v:.2f}" for v in rules)
            numbers = [{k: float(v) for k, v in r.items()} for r in rows]
            errors = (
                np.mean([r["obedience_error"] for r in numbers]),
                np.mean([r["agent_obedience_error"] for r in numbers]),
            )
            both = sum(udrl.keeps_return(r) and udrl.keeps_command(r) for r in numbers)
            print(
                f"| {learner} | {depth} | {rules.mean():.2f} | {agents.mean():.2f} | {each} | {agreement:.3f} "
                f"| {near} of {len(rows)} | {errors[0]:.1f} | {errors[1]:.1f} | {both} of {len(rows)} |"
            )


if __name__ == "__main__":
    main(Path(sys.argv[1]), sys.argv[2])
