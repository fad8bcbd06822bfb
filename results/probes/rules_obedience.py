"""Do the rules obey as the agent does, and does their distillation see the states where the
command decides? For one saved agent: the rules' table at depths 1-6 (return, obedience error
beside the agent's, where the command enters the rules), the depth that --rules prints, and,
for the states that distilling that depth labelled, how many are asked for little (d_r <= 5)
and in how many of those the agent's action changes when it is asked for the evaluation
command instead: the states where the command decides.

Usage, from the checkout, on a committed agent (or one made with --out DIR: DIR/agent.zip):
  python results/probes/rules_obedience.py results/agents/CartPole-v0-rf-seed42/agent.zip
"""

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
import udrl


def main(path: Path) -> None:
    agent = udrl.load_agent(path, quiet=True)
    s = agent.settings
    returns, horizons = udrl.obedience_commands(agent)
    print(f"{s.env} / {s.learner} / seed {s.seed}; obedience commands (d_r, d_h):")
    print("  " + ", ".join(f"({r:.1f}, {h:.1f})" for r, h in zip(returns, horizons, strict=True)))
    rows, trees = udrl.rules_table(agent, range(1, 7))
    names = udrl.feature_names(s.env, trees[0].n_features_in_ - 2)
    print("depth  return (agent)      obedience error (agent)  the command enters through")
    for r, tree in zip(rows, trees, strict=True):
        enters = "; ".join(udrl.command_entries(udrl.merged_rules(tree), names)) or "-"
        print(
            f"{r['depth']:5d}  {r['return_mean']:8.2f} ({r['agent_return_mean']:.2f})"
            f"  {r['obedience_error']:8.1f} ({r['agent_obedience_error']:.1f})       {enters}"
        )
    k = udrl.chosen_index(rows)
    print(f"--rules prints depth {rows[k]['depth']}")

    labelled, teacher = [], udrl.teacher_actions
    udrl.teacher_actions = lambda agent, X: labelled.append(X) or teacher(agent, X)
    udrl.distill(agent, rows[k]["depth"])
    udrl.teacher_actions = teacher
    X = np.concatenate(labelled)
    low = X[X[:, -2] <= 5]
    asked_more = low.copy()
    asked_more[:, -2:] = udrl.evaluation_command(agent)
    decides = int((teacher(agent, low) != teacher(agent, asked_more)).sum())
    print(
        f"distilling depth {rows[k]['depth']} labelled {len(X)} states: {len(low)} asked for d_r <= 5 "
        f"({100 * len(low) / len(X):.1f}%), in {decides} of which the agent acts otherwise when asked for the "
        "evaluation command"
    )


if __name__ == "__main__":
    main(Path(sys.argv[1]))
