"""Does a run on a Dask cluster take as long as in a process of its own? The grid sends its runs
through joblib's dask backend, which inside each task is also the default backend of
scikit-learn's own joblib calls (a forest's trees, k-NN's neighbour queries).

On a local cluster of two single-threaded worker processes (as test_udrl.py's lab cluster),
runs each (learner, seed) twice as a task of joblib's dask backend: as run_one alone, and as the
grid runs it (grid_cell, which runs with joblib's sequential backend). Prints, per run, the
seconds spent refitting f and acting (result.json's fit_seconds and act_seconds) both ways,
their ratio, and whether the two give the same curve; then, per learner, the median ratios.

Usage, from the checkout: python results/probes/cluster_joblib.py [ITERATIONS]
  (default 6: Acrobot-v1 at 60 steps, rf and knn, seeds 1 and 2, as test_udrl.py's lab grid)
"""

import sys
import tempfile
from pathlib import Path

import numpy as np
from distributed import Client, LocalCluster
from joblib import Parallel, delayed, parallel_config

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
import udrl


def as_run_one(settings, out):
    udrl.limit_threads()
    return settings, udrl.run_one(settings, udrl.run_dir(out, settings), quiet=True)


def main(iterations: int) -> None:
    base = udrl.Settings(
        env="Acrobot-v1", iterations=iterations, episodes_per_iter=3, warm_up=8, eval_episodes=3, max_steps=60
    )
    runs = [udrl.resolved(udrl.dataclasses.replace(base, learner=n, seed=k)) for n in ("rf", "knn") for k in (1, 2)]
    out = Path(tempfile.mkdtemp(prefix="cluster-joblib-"))
    found = {}
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0") as cluster:
        with Client(cluster) as client:
            client.upload_file(udrl.__file__)
            for way, task in (("run_one", as_run_one), ("grid_cell", udrl.grid_cell)):
                with parallel_config(backend="dask"):
                    done = Parallel(n_jobs=-1)(delayed(task)(s, out / way) for s in runs)
                found[way] = [result for _, result in done]
    print("run                 fit s: alone / as the grid   act s: alone / as the grid   same curve")
    ratios = {"fit": [], "act": []}
    for s, alone, grid in zip(runs, found["run_one"], found["grid_cell"], strict=True):
        for k in ratios:
            ratios[k].append(alone[f"{k}_seconds"] / grid[f"{k}_seconds"])
        curves = [(udrl.run_dir(out / way, s) / "curve.csv").read_text(encoding="utf-8") for way in found]
        same = [row.rsplit(",", 1)[0] for row in curves[0].splitlines()] == [
            row.rsplit(",", 1)[0] for row in curves[1].splitlines()
        ]
        print(
            f"{s.learner:4s} seed {s.seed}          {alone['fit_seconds']:6.2f} / {grid['fit_seconds']:5.2f} "
            f"({ratios['fit'][-1]:4.1f}x)          {alone['act_seconds']:6.2f} / {grid['act_seconds']:5.2f} "
            f"({ratios['act'][-1]:4.1f}x)        {same}"
        )
    for learner in ("rf", "knn"):
        mine = [i for i, s in enumerate(runs) if s.learner == learner]
        fit, act = (np.median([ratios[k][i] for i in mine]) for k in ("fit", "act"))
        print(f"{learner}: alone, its refits take {fit:.1f}x and its acting {act:.1f}x as long (medians)")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 6)
