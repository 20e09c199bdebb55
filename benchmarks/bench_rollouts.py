"""Benchmark the simulated Experiment 1: rollouts per second per core and full-grid wall time with 1 and 2 workers.

    python benchmarks/bench_rollouts.py                 # full grid: 14 actions x 14 foods x 10 trials, 1 and 2 workers
    python benchmarks/bench_rollouts.py --trials 3      # the default grid
    python benchmarks/bench_rollouts.py --profile rice  # where one food's time goes (cProfile, top functions)

One dask task per food (local processes, one thread each), as the runner fans out the rollouts stage. Prints per-food
seconds per rollout from the 1-worker run, and checks that the 2-worker grid gives identical rows.
"""
from __future__ import annotations

import argparse
import cProfile
import pstats
import sys
import time
from pathlib import Path

import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline import catalog  # noqa: E402
from pipeline.runner import RunConfig, Runner  # noqa: E402
from stages import food_models, reference, rollouts  # noqa: E402

REF = reference.path("action_schema_data.csv").parent


def paper_actions() -> pd.DataFrame:
    """The actions the pipeline builds from the paper's schema points (its regression entry point)."""
    import tempfile
    root = Path(tempfile.mkdtemp(prefix="acqlib-bench-actions-"))
    cfg = RunConfig(data=root / "data", raw=root / "raw", reports=root / "reports", manifests=root / "man", workers=1,
                    schema_csv=REF / "action_schema_data.csv")
    Runner(cfg, log=lambda *a: None).run(["actions"])
    return catalog.load("actions", cfg.data)


def _task(acts: pd.DataFrame, fm_row: pd.DataFrame, params: dict):
    t, c = time.perf_counter(), time.process_time()
    out = rollouts.run({"actions": acts, "food_models": fm_row}, params)["rollouts"]
    return out, time.perf_counter() - t, time.process_time() - c


def grid(acts, fm, params, workers: int):
    from dask.distributed import Client, LocalCluster

    with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None) as cl, \
            Client(cl) as client:
        t = time.perf_counter()
        futs = [client.submit(_task, acts, fm.iloc[[i]], params, pure=False) for i in range(len(fm))]
        res = client.gather(futs)
        wall = time.perf_counter() - t
    rows = pd.concat([r[0] for r in res], ignore_index=True)
    return rows, wall, {fm["food"].iloc[i]: r[1:] for i, r in enumerate(res)}


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--workers", default="1,2")
    ap.add_argument("--foods", default="")
    ap.add_argument("--profile", default="")
    ap.add_argument("--save", default="", help="write the first run's rollouts table here (Parquet)")
    a = ap.parse_args(argv)
    acts = paper_actions()
    fm = food_models.run({}, food_models.STAGE["params"])["food_models"]
    if a.foods:
        fm = fm[fm["food"].isin(a.foods.split(","))]
    params = {**rollouts.STAGE["params"], "trials": a.trials}
    if a.profile:
        prof = cProfile.Profile()
        prof.enable()
        _task(acts, fm[fm["food"] == a.profile], {**params, "trials": 1})
        prof.disable()
        pstats.Stats(prof).sort_stats("tottime").print_stats(15)
        return
    n = len(acts) * len(fm) * a.trials
    print(f"grid: {len(acts)} actions x {len(fm)} foods x {a.trials} trials = {n} rollouts")
    results = {}
    worker_list = [int(x) for x in a.workers.split(",")]
    ws_first = worker_list[0]
    for w in worker_list:
        rows, wall, per_food = grid(acts, fm, params, w)
        results[w] = rows
        if a.save and w == ws_first:
            rows.to_parquet(a.save)
        cpu = sum(c for _, c in per_food.values())
        print(f"workers={w}: wall {wall:.1f} s, {n / wall:.2f} rollouts/s, {n / wall / w:.2f} rollouts/s per core; "
              f"task CPU {cpu:.1f} s = {n / cpu:.2f} rollouts per CPU-second (independent of other load)")
        if w == ws_first:
            per = len(acts) * a.trials
            for f, (s, c) in sorted(per_food.items(), key=lambda kv: -kv[1][1]):
                print(f"  {f:16s} wall {s:6.1f} s  CPU {c:6.1f} s  {c / per:.3f} CPU s/rollout")
    ws = sorted(results)
    for w in ws[1:]:
        same = results[ws[0]].sort_values(["food", "action", "trial"]).reset_index(drop=True).equals(
            results[w].sort_values(["food", "action", "trial"]).reset_index(drop=True))
        print(f"rows identical with {ws[0]} and {w} workers: {same}")


if __name__ == "__main__":
    main()
