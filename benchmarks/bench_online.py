"""Benchmark the online experiment (Experiment 2) through the runner: the default setting and the full one.

    python benchmarks/bench_online.py --data DIR        # DIR: an artifact root whose pool is built (or is built now)
    python benchmarks/bench_online.py --data DIR --schema-csv stages/reference/corl23/action_schema_data.csv

1. builds what the online stages read if it is missing (Experiment 1 with templates, contexts: `online_pool`), and
   prints the wall time of every stage this issue added, from the run's manifest;
2. reruns online_runs .. report_online with the default parameters (--force online), then with the full setting
   (every policy, 50 runs, 20 rounds), through the runner with `--workers` local dask processes, and prints both
   wall times side by side, with the stages' own times from the manifests.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline.runner import RunConfig, Runner  # noqa: E402

NEW = ["templates", "template_rollouts", "online_pool", "online_runs", "online", "online_summary", "report_online"]
FULL = {"online_runs": {"runs": 50}, "online": {"max_rounds": 20}}


def _run(cfg_kw, targets, overrides=None, force=()):
    cfg = RunConfig(**cfg_kw, overrides=overrides or {}, force=set(force))
    t = time.perf_counter()
    manifest = Runner(cfg, log=lambda *a: None).run(targets)
    wall = time.perf_counter() - t
    stages = {s["stage"]: s.get("wall_time_s") for s in manifest["stages"] if s.get("ran")}
    return wall, stages


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", required=True)
    ap.add_argument("--raw", default="")
    ap.add_argument("--schema-csv", default="")
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args(argv)
    data = Path(a.data)
    kw = {"data": data, "raw": Path(a.raw) if a.raw else data / "raw", "reports": data / "reports",
          "manifests": data / "manifests", "workers": a.workers}
    if a.schema_csv:
        kw["schema_csv"] = Path(a.schema_csv)
    wall, st = _run(kw, ["report_online"])
    print(f"build (whatever was stale): {wall:.1f} s")
    for s in NEW:
        if s in st:
            print(f"  {s:18s} {st[s]:7.1f} s")
    rows = []
    for label, ov in (("default", {}), ("full: 7 policies, 50 runs, 20 rounds", FULL)):
        wall, st = _run(kw, ["report_online"], overrides=json.loads(json.dumps(ov)),
                        force=["online_runs", "online", "online_summary", "report_online"])
        rows.append((label, wall, st))
    print(f"\nonline experiment through the runner, {a.workers} workers (machine shared: times are noisy)")
    print(f"{'setting':40s} {'wall s':>7s} {'online':>7s} {'summary':>8s} {'report':>7s}")
    for label, wall, st in rows:
        print(f"{label:40s} {wall:7.1f} {st.get('online', float('nan')):7.1f} "
              f"{st.get('online_summary', float('nan')):8.1f} {st.get('report_online', float('nan')):7.1f}")


if __name__ == "__main__":
    main()
