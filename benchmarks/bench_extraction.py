"""Extraction benchmark: the paper-sized synthetic dataset (about 500 trials) through the runner to schema_points
with 1 and 2 workers, and the per-trial cost of the non-image part (smooth, segment_time, exclude, fit_schema).

    python3 benchmarks/bench_extraction.py [--dir /tmp/acqlib-bench] [--size paper|default] [--workers 1,2]

Runner figures are wall times of `acqlib run schema_points --workers N` on a fresh artifact root (ingest and the image
stages included), with each stage's own wall time from the run manifest. The per-trial figure calls the four
non-image stages' run() in this process, one trial at a time, on the tables the 1-worker run wrote (no scheduler),
and reports the median and the total over all trials.
"""
from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline import catalog
from pipeline.runner import RunConfig, Runner
from pipeline.stage import Stage
from bench_ingest import dataset  # noqa: E402 - benchmarks/ is the script's own directory
from stages import exclude, fit_schema, segment_time, smooth


def run_extraction(raw: Path, base: Path, workers: int) -> tuple[float, dict, Path]:
    data = base / f"data-extraction-{raw.name}-w{workers}"
    shutil.rmtree(data, ignore_errors=True)
    cfg = RunConfig(data=data, raw=raw, reports=base / "reports", manifests=base / "manifests", workers=workers)
    t0 = time.perf_counter()
    manifest = Runner(cfg, log=lambda *a: None).run(["schema_points"])
    wall = time.perf_counter() - t0
    stages = {s["stage"]: s.get("wall_time_s") for s in manifest["stages"] if s.get("ran")}
    return wall, stages, data


def _slice(tables: dict, tid: str, groups: dict) -> dict:
    return {n: (df.iloc[groups[n][tid]] if tid in groups[n] else df.iloc[0:0]) if groups[n] is not None else df
            for n, df in tables.items()}


def non_image_cost(data: Path) -> dict:
    """Per-trial seconds of smooth + segment_time + exclude + fit_schema, called directly (one process)."""
    names = ["trials", "poses", "wrenches", "static_transforms", "camera", "surfaces", "food_frames"]
    tables = {n: catalog.load(n, root=data) for n in names}
    tables["manual_exclusions"] = pd.DataFrame(columns=["participant", "food", "trial", "reason"])
    groups = {n: (df.groupby("trial_id").indices if "trial_id" in df else None) for n, df in tables.items()}
    # each stage's full parameters (its own and the shared values), as the runner passes them
    p = {m: Stage.from_module(m.__name__).full_params() for m in (smooth, segment_time, exclude, fit_schema)}
    costs = []
    for tid in sorted(tables["trials"]["trial_id"]):
        t = _slice(tables, tid, groups)
        t0 = time.perf_counter()
        t["smoothed_poses"] = smooth.run(t, p[smooth])["smoothed_poses"]
        t["segments"] = segment_time.run(t, p[segment_time])["segments"]
        t["accepted"] = exclude.run(t, p[exclude])["accepted"]
        if len(t["accepted"]):
            fit_schema.run(t, p[fit_schema])
        costs.append(time.perf_counter() - t0)
    c = np.array(costs)
    return {"trials": len(c), "median_ms": round(1e3 * float(np.median(c)), 2),
            "p90_ms": round(1e3 * float(np.percentile(c, 90)), 2), "total_s": round(float(c.sum()), 2)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--dir", default="/tmp/acqlib-bench")
    ap.add_argument("--size", default="paper", choices=["paper", "default"])
    ap.add_argument("--workers", default="1,2")
    args = ap.parse_args()
    base = Path(args.dir)
    base.mkdir(parents=True, exist_ok=True)
    raw = dataset(base, args.size, "csv")  # the same cached dataset as bench_ingest
    results = {"runner": []}
    first_data = None
    for workers in [int(w) for w in args.workers.split(",")]:
        wall, stages, data = run_extraction(raw, base, workers)
        first_data = first_data or data
        n = len(catalog.load("trials", root=data))
        pts = len(catalog.load("schema_points", root=data))
        results["runner"].append({"workers": workers, "trials": n, "schema_points": pts, "wall_s": round(wall, 2),
                                  "stage_wall_s": stages})
        print(f"schema_points workers={workers}: {n} trials -> {pts} points in {wall:7.2f} s; stages: "
              + ", ".join(f"{k} {v:.1f}" for k, v in stages.items() if v is not None))
    results["non_image_per_trial"] = non_image_cost(first_data)
    r = results["non_image_per_trial"]
    print(f"non-image part per trial: median {r['median_ms']} ms, p90 {r['p90_ms']} ms, "
          f"total {r['total_s']} s over {r['trials']} trials")
    print(json.dumps(results))


if __name__ == "__main__":
    main()
