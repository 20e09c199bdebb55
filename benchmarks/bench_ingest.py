"""Ingest benchmark: the paper-sized synthetic dataset (about 500 trials), CSV layout and MCAP, 1 and 2 workers.

    python3 benchmarks/bench_ingest.py [--dir /tmp/acqlib-bench] [--size paper|default]

Each figure is the wall time of the ingest stage through the runner (fresh artifact root each time), so it includes
reading, validation, Parquet writing and dask scheduling. Both layouts are timed in the same run, side by side.
"""
from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

from pipeline.runner import RunConfig, Runner
from stages.common.synth import synthesize


def dataset(base: Path, size: str, fmt: str) -> Path:
    raw = base / f"raw-{size}-{fmt}"
    if not (raw / ".complete").exists():
        shutil.rmtree(raw, ignore_errors=True)
        synthesize(raw, size=size, seed=0, fmt=fmt)
        (raw / ".complete").write_text("")
    return raw


def time_ingest(raw: Path, base: Path, workers: int) -> tuple[float, int]:
    data = base / f"data-{raw.name}-w{workers}"
    shutil.rmtree(data, ignore_errors=True)
    cfg = RunConfig(data=data, raw=raw, reports=base / "reports", manifests=base / "manifests", workers=workers)
    t0 = time.perf_counter()
    manifest = Runner(cfg, log=lambda *a: None).run(["ingest"])
    wall = time.perf_counter() - t0
    rec = next(s for s in manifest["stages"] if s["stage"] == "ingest")
    return wall, rec["outputs"]["trials"]["rows"] + rec["excluded"]["keys"].get("trial_id", 0)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--dir", default="/tmp/acqlib-bench")
    ap.add_argument("--size", default="paper", choices=["paper", "default"])
    ap.add_argument("--formats", default="csv,mcap")
    args = ap.parse_args()
    base = Path(args.dir)
    base.mkdir(parents=True, exist_ok=True)
    results = []
    for fmt in args.formats.split(","):
        raw = dataset(base, args.size, fmt)
        for workers in (1, 2):
            wall, n = time_ingest(raw, base, workers)
            results.append({"layout": fmt, "workers": workers, "trials": n, "wall_s": round(wall, 2),
                            "trials_per_s": round(n / wall, 1)})
            print(f"ingest {fmt:4s} workers={workers}: {n} trials in {wall:6.2f} s  ({n / wall:6.1f} trials/s)")
    print(json.dumps(results))


if __name__ == "__main__":
    main()
