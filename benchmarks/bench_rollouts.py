"""Benchmark the simulated Experiment 1 through the runner: the full grid's wall time, before and after the speed
work, in one run, and whether the outcomes changed.

    python benchmarks/bench_rollouts.py                  # full grid (14 actions x 14 foods x 10 trials), 2 workers
    python benchmarks/bench_rollouts.py --trials 3       # the default grid
    python benchmarks/bench_rollouts.py --workers 1,2    # several worker counts (rows must be identical)
    python benchmarks/bench_rollouts.py --profile rice   # where one food's time goes (cProfile, top functions)
    python benchmarks/bench_rollouts.py --before sim_rest_skip_pile=false --foods rice,mashed_potatoes,noodles
                                                         # one speed switch off as "before"; a subset of foods
    python benchmarks/bench_rollouts.py --before-ref main --before ""
                                                         # "before" is the code of git ref main (a refactor must
                                                         # give the same rows: every column compared)

"before" runs the rollouts stage with the speed work switched off (shared.sim_rest_stop=false: the full 3 s hold;
shared.sim_approach_skip=false: every free-space step of the approach simulated; or the settings given with --before),
"after" with the defaults. Each is a
fresh artifact root (the paper's schema points through the regression entry point), so each timing is the rollouts
stage alone, as the runner fans it out (rollout_plan keys, local dask processes). It then counts the rollouts whose
outcome (success, failure class) differs, and compares the success rates per (action, food). With --before-ref the
"before" run is the bench of that git ref (`git archive`d to a temporary directory, run there in a subprocess with its
own PYTHONPATH), so a refactor is timed against the code it replaces in the same run; whole tables are compared too.
"""
from __future__ import annotations

import argparse
import cProfile
import json
import os
import pstats
import re
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

REPO = Path(__file__).resolve().parents[1]
# the code under test: this checkout, or (--before-ref) an exported tree this script runs against in a subprocess
ROOT = Path(os.environ.get("ACQLIB_BENCH_TREE") or REPO)
sys.path.insert(0, str(ROOT))

from pipeline import catalog  # noqa: E402
from pipeline.runner import RunConfig, Runner  # noqa: E402
from stages import reference  # noqa: E402

SCHEMA = reference.path("action_schema_data.csv")
SLOW = {"sim_rest_stop": False, "sim_approach_skip": False}
REST_ONLY = {"sim_approach_skip": False}


def run_grid(trials: int, workers: int, extra: dict, tag: str, foods: list[str] | None = None
             ) -> tuple[pd.DataFrame, float, float]:
    root = Path(tempfile.mkdtemp(prefix=f"acqlib-bench-rollouts-{tag}-"))
    cfg = dict(data=root / "data", raw=root / "raw", reports=root / "reports", manifests=root / "man",
               schema_csv=SCHEMA)
    pre = {}
    if foods:   # a subset of the food models
        pre = {"food_models": {"only_foods": list(foods)}}
    Runner(RunConfig(**cfg, workers=1, overrides=pre), log=lambda *a: None).run(["rollout_plan"])  # inputs, not timed
    over = {**pre, "shared": {**extra, "sim_trials": trials}}
    t, cpu = time.perf_counter(), _cpu()
    Runner(RunConfig(**cfg, workers=workers, overrides=over), log=lambda *a: None).run(["rollouts"])
    wall, cpu = time.perf_counter() - t, _cpu() - cpu
    return catalog.load("rollouts", cfg["data"]), wall, cpu


def _cpu() -> float:
    """CPU seconds of this process and its finished worker processes: on a shared machine a steadier measure than
    wall time (the runner's pool has ended when run() returns, so its workers are counted; 1 worker runs here)."""
    return sum(r.ru_utime + r.ru_stime for r in (resource.getrusage(resource.RUSAGE_SELF),
                                                 resource.getrusage(resource.RUSAGE_CHILDREN)))


def run_grid_at(ref: str, trials: int, workers: int, extra: dict, foods: list[str] | None
                ) -> tuple[pd.DataFrame, float, float]:
    """run_grid with the code of git ref `ref` (or of a source tree, if ref is a directory): this script, in a
    subprocess, against that tree (ACQLIB_BENCH_TREE and PYTHONPATH), with --no-before."""
    if extra:   # the ref runs with its defaults
        raise SystemExit("--before-ref runs that ref's defaults: it cannot be combined with --before")
    if Path(ref).is_dir():
        tree = Path(ref).resolve()
    else:
        tree = Path(tempfile.mkdtemp(prefix="acqlib-bench-ref-"))
        archive = subprocess.run(["git", "-C", str(REPO), "archive", ref], check=True, capture_output=True).stdout
        subprocess.run(["tar", "-x", "-C", str(tree)], input=archive, check=True)
    out = Path(tempfile.mkdtemp(prefix="acqlib-bench-ref-out-")) / "after.parquet"
    cmd = [sys.executable, str(Path(__file__).resolve()), "--no-before", "--trials", str(trials),
           "--workers", str(workers), "--save", str(out)] + (["--foods", ",".join(foods)] if foods else [])
    env = {**os.environ, "PYTHONPATH": str(tree), "ACQLIB_BENCH_TREE": str(tree)}
    res = subprocess.run(cmd, check=True, capture_output=True, text=True, env=env)
    m = re.search(r"wall ([0-9.]+) s, CPU ([0-9.]+) s", res.stdout)
    return pd.read_parquet(out), float(m.group(1)), float(m.group(2))


def profile(food: str) -> None:
    from stages.common.sim import executor, foods
    root = Path(tempfile.mkdtemp(prefix="acqlib-bench-actions-"))
    cfg = RunConfig(data=root / "data", raw=root / "raw", reports=root / "r", manifests=root / "m", workers=1,
                    schema_csv=SCHEMA)
    Runner(cfg, log=lambda *a: None).run(["actions"])
    acts = catalog.load("actions", cfg.data).to_dict("records")
    model = foods.load_foods()[food]
    prof = cProfile.Profile()
    prof.enable()
    executor.run_food(food, model, acts, 1, 0, executor.SimParams())
    prof.disable()
    pstats.Stats(prof).sort_stats("tottime").print_stats(15)


def differing_columns(before: pd.DataFrame, after: pd.DataFrame, key: list[str]) -> list[str]:
    """The columns in which two rollouts tables differ (rows matched by key; NaN equals NaN; list cells compared
    element by element); a column only one of them has counts as differing."""
    b, a = (t.sort_values(key).reset_index(drop=True) for t in (before, after))
    if len(b) != len(a) or not b[key].equals(a[key]):
        return ["(rows)"]
    out = sorted(set(b.columns) ^ set(a.columns))
    for c in [c for c in a.columns if c in b.columns]:
        if a[c].dtype == object and len(a) and not isinstance(a[c].iloc[0], str):
            same = all(np.array_equal(np.asarray(x, float), np.asarray(y, float), equal_nan=True)
                       for x, y in zip(b[c], a[c]))
        else:
            same = b[c].equals(a[c])
        if not same:
            out.append(c)
    return out


def _settings(text: str) -> dict:
    """KEY=V,... with V read as JSON (30, 0.001, true) or else kept as a string."""
    def value(v):
        try:
            return json.loads(v.lower() if v.lower() in ("true", "false") else v)
        except ValueError:
            return v
    return {k: value(v) for k, v in (kv.split("=", 1) for kv in text.split(",") if kv)}


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--workers", default="2")
    ap.add_argument("--no-before", action="store_true", help="skip the run with the speed work switched off")
    ap.add_argument("--rest-only", action="store_true",
                    help="also run with only the early end of the hold (sim_approach_skip=false)")
    ap.add_argument("--profile", default="")
    ap.add_argument("--before", default="", help="KEY=V,... rollouts settings of the 'before' run (default: "
                    "rest_stop=false,approach_skip=false)")
    ap.add_argument("--after", default="", help="KEY=V,... rollouts settings of the 'after' run (default: none)")
    ap.add_argument("--before-ref", default="", help="git ref (or source directory) whose code runs the 'before' grid (with its defaults)")
    ap.add_argument("--foods", default="", help="comma-separated subset of foods")
    ap.add_argument("--save", default="", help="write the 'after' rollouts table here (Parquet)")
    a = ap.parse_args(argv)
    if a.profile:
        return profile(a.profile)
    ws = [int(x) for x in a.workers.split(",")]
    before = SLOW
    if a.before or a.before_ref:
        before = _settings(a.before)
    after = _settings(a.after)
    foods = [f for f in a.foods.split(",") if f] or None
    res = {}
    for w in ws:
        configs = ((("before", before),) if not a.no_before else ()) + ((("rest", REST_ONLY),) if a.rest_only else ()) \
            + (("after", after),)
        for tag, extra in configs:
            at_ref = tag == "before" and a.before_ref
            rows, wall, cpu = (run_grid_at(a.before_ref, a.trials, w, extra, foods) if at_ref
                               else run_grid(a.trials, w, extra, tag, foods))
            res[(tag, w)] = rows
            n = len(rows)
            label = f"{tag} ({a.before_ref})" if at_ref else tag
            print(f"{label:6s} workers={w}: {n} rollouts, wall {wall:.1f} s, CPU {cpu:.1f} s "
                  f"({n / wall:.2f} rollouts/s), mean simulated time {rows['sim_duration'].mean():.2f} s per rollout; "
                  f"load {os.getloadavg()[0]:.1f}", flush=True)
    key = ["food", "action", "trial"]
    w0 = ws[0]
    after = res[("after", w0)]
    if a.save:
        after.to_parquet(a.save)
    for w in ws[1:]:
        print(f"after: rows identical with {w0} and {w} workers: {after.equals(res[('after', w)])}")
    for tag in ("before", "rest"):
        if (tag, w0) not in res:
            continue
        before = res[(tag, w0)]
        print(f"--- {tag} against after:")
        m = before[key + ["success", "failure", "mass_acquired_g"]].merge(
            after[key + ["success", "failure", "mass_acquired_g"]], on=key, suffixes=("_before", "_after"))
        flip = m["success_before"] != m["success_after"]
        cls = m["failure_before"] != m["failure_after"]
        print(f"outcome changed in {int(flip.sum())} of {len(m)} rollouts (failure class in {int(cls.sum())})")
        if flip.any():
            print(m[flip].to_string(index=False))
        diff = differing_columns(before, after, key)
        print(f"tables identical (every row, every column): {not diff}" + (f"; columns that differ: {diff}"
                                                                           if diff else ""))
        rb = before.groupby(["food"])["success"].mean()
        ra = after.groupby(["food"])["success"].mean()
        print("success rate per food, before -> after:")
        print(pd.concat([rb.rename("before"), ra.rename("after")], axis=1).round(3).to_string())
        pb = before.groupby(["action", "food"])["success"].mean()
        pa = after.groupby(["action", "food"])["success"].mean()
        print(f"(action, food) pairs whose rate changed: {int((pb != pa).sum())} of {len(pb)}; "
              f"largest change {float((pb - pa).abs().max()):.2f}")


if __name__ == "__main__":
    main()
