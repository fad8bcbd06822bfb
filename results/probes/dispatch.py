"""Which runs depend on the CPU's vector instructions? Short runs under emulated dispatch levels.

For each level below, trains the grid's seed-42 runs for N iterations into OUT/<level>/, with the
libraries' own switches set in the run's environment (numpy: NPY_DISABLE_CPU_FEATURES; torch:
ATEN_CPU_CAPABILITY; OpenBLAS: OPENBLAS_CORETYPE; glibc's maths library: GLIBC_TUNABLES). Prints,
per (env, learner), the first iteration at which each level's curve departs from the committed
one in results/ and from this machine's own ('here'), all columns but the seconds, '-' where all
N rows are equal; each level's evaluation after N iterations; and each level's training time as
a multiple of here's. 'V2 machine' emulates a machine without AVX2 and FMA, its maths library
included; 'pinned' is this machine with the three libraries held to that level.

Usage, from the checkout: python results/probes/dispatch.py OUT N [ENV ...]
  (default ENV: CartPole-v0 Acrobot-v1; two runs at a time)
"""

import json
import os
import subprocess
import sys
from pathlib import Path

PINNED = {"NPY_DISABLE_CPU_FEATURES": "X86_V3", "ATEN_CPU_CAPABILITY": "default", "OPENBLAS_CORETYPE": "Sandybridge"}
LEVELS = {
    "here": {},
    "numpy X86_V2": {"NPY_DISABLE_CPU_FEATURES": "X86_V3"},
    "torch DEFAULT": {"ATEN_CPU_CAPABILITY": "default"},
    "OpenBLAS Sandybridge": {"OPENBLAS_CORETYPE": "Sandybridge"},
    "pinned": PINNED,
    "V2 machine": {**PINNED, "GLIBC_TUNABLES": "glibc.cpu.hwcaps=-AVX2,-FMA"},
}
LEARNERS = ["nn", "rf", "et", "adaboost", "gb", "knn"]


def rows(path: Path) -> list[str]:
    return [row.rsplit(",", 1)[0] for row in path.read_text(encoding="utf-8").splitlines()[1:]]


def first_difference(ours: list[str], theirs: list[str]) -> str:
    for i, (a, b) in enumerate(zip(ours, theirs, strict=False), 1):
        if a != b:
            return str(i)
    return "-"


def run(out: Path, level: str, env: str, learner: str) -> Path:
    return out / level.replace(" ", "_") / env / learner / "seed42"


def main(out: Path, n: int, envs: list[str]) -> None:
    for level, switches in LEVELS.items():
        folder = out / level.replace(" ", "_")
        if not (folder / "summary.csv").exists():
            command = [sys.executable, "udrl.py", "--env", *envs, "--learner", *LEARNERS, "--iterations", str(n)]
            command += ["--jobs", "2", "--quiet", "--out", str(folder)]
            subprocess.run(command, env={**os.environ, **switches}, check=True)
    print(f"Each cell: the first iteration that departs from results/, then from 'here' ('-': none of {n});")
    print(f"the evaluation after {n} iterations.\n")
    print("| env | learner | " + " | ".join(LEVELS) + " |")
    print("|---|---|" + "---|" * len(LEVELS))
    seconds = {level: 0.0 for level in LEVELS}
    for env in envs:
        for learner in LEARNERS:
            committed = rows(Path("results") / env / learner / "seed42" / "curve.csv")
            here = rows(run(out, "here", env, learner) / "curve.csv")
            cells = []
            for level in LEVELS:
                ours = rows(run(out, level, env, learner) / "curve.csv")
                result = json.loads((run(out, level, env, learner) / "result.json").read_text(encoding="utf-8"))
                seconds[level] += result["train_seconds"]
                cells.append(
                    f"{first_difference(ours, committed)} / {first_difference(ours, here)}, {result['eval_mean']:.2f}"
                )
            print(f"| {env} | {learner} | " + " | ".join(cells) + " |")
    print(
        "\ntraining time, all runs, as a multiple of here's: "
        + ", ".join(f"{level} {seconds[level] / seconds['here']:.2f}" for level in LEVELS)
    )


if __name__ == "__main__":
    main(Path(sys.argv[1]), int(sys.argv[2]), sys.argv[3:] or ["CartPole-v0", "Acrobot-v1"])
