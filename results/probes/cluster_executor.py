"""Does a run on a Dask cluster take as long as in a process of its own? The grid sends its runs
(grid_run) to the cluster's executor (Client.get_executor), as plain tasks.

On a local cluster of two single-threaded worker processes (as test_udrl.py's lab cluster),
runs each (learner, seed) as the grid does, a task of the cluster's executor, and again here,
alone in this process (run_one, one thread). Prints, per run, the seconds spent refitting f and
acting (result.json's fit_seconds and act_seconds) both ways, their ratio, and whether the two
give the same curve; then, per learner, the median ratios.

Usage, from the checkout: python results/probes/cluster_executor.py [ITERATIONS]
  (default 6: Acrobot-v1 at 60 steps, rf and knn, seeds 1 and 2, as test_udrl.py's lab grid)
"""

import sys
import tempfile
from pathlib import Path

import numpy as np
from distributed import Client, LocalCluster

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
import udrl


def main(iterations: int) -> None:
    base = udrl.Settings(
        env="Acrobot-v1", iterations=iterations, episodes_per_iter=3, warm_up=8, eval_episodes=3, max_steps=60
    )
    runs = [udrl.resolved(udrl.dataclasses.replace(base, learner=n, seed=k)) for n in ("rf", "knn") for k in (1, 2)]
    out = Path(tempfile.mkdtemp(prefix="cluster-executor-"))
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0") as cluster:
        with Client(cluster) as client:
            client.upload_file(udrl.__file__)
            executor = client.get_executor(pure=False)
            grid = [task.result()[1] for task in [executor.submit(udrl.grid_run, s, out / "grid") for s in runs]]
    udrl.limit_threads()
    alone = [udrl.run_one(s, udrl.run_dir(out / "alone", s), quiet=True) for s in runs]
    print("run                 fit s: alone / as the grid   act s: alone / as the grid   same curve")
    ratios = {"fit": [], "act": []}
    for s, a, g in zip(runs, alone, grid, strict=True):
        for k in ratios:
            ratios[k].append(a[f"{k}_seconds"] / g[f"{k}_seconds"])
        curves = [(udrl.run_dir(out / way, s) / "curve.csv").read_text(encoding="utf-8") for way in ("alone", "grid")]
        same = [[row.rsplit(",", 1)[0] for row in curve.splitlines()] for curve in curves]
        print(
            f"{s.learner:4s} seed {s.seed}          {a['fit_seconds']:6.2f} / {g['fit_seconds']:5.2f} "
            f"({ratios['fit'][-1]:4.1f}x)          {a['act_seconds']:6.2f} / {g['act_seconds']:5.2f} "
            f"({ratios['act'][-1]:4.1f}x)        {same[0] == same[1]}"
        )
    for learner in ("rf", "knn"):
        mine = [i for i, s in enumerate(runs) if s.learner == learner]
        fit, act = (np.median([ratios[k][i] for i in mine]) for k in ("fit", "act"))
        print(f"{learner}: alone, its refits take {fit:.2f}x and its acting {act:.2f}x as long (medians)")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 6)
