"""Benchmark the online experiment (Experiment 2) through the runner: the default setting and the full one.

    python benchmarks/bench_online.py --data DIR        # DIR: an artifact root whose pool is built (or is built now)
    python benchmarks/bench_online.py --data DIR --schema-csv stages/reference/corl23/action_schema_data.csv
    python benchmarks/bench_online.py --data DIR --schema-csv ... --trials 10   # the paper's 10 instances per food

1. builds what the online stages read if it is missing (Experiment 1 with templates, contexts: `online_pool`), and
   prints the wall time of every stage this issue added, from the run's manifest;
2. reruns online_runs .. report_online with the default parameters (--force online), then with the full setting
   (every policy, 50 runs, 20 rounds), through the runner with `--workers` local dask processes, and prints both
   wall times side by side, with the stages' own times from the manifests;
3. the learner apart from the simulator: LinUCB on the paper-shaped success matrix (stages.online.
   paper_shaped_matrix) with, as contexts, a food indicator (food-separating), no food information (noise), and this
   pool's own rendered visual features of each food (pool instances and training renders) in the "basic" encoding
   (8 z-scores) and the policies' "lab_texture_depth" one; and the cross-validated separability of the foods.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import pandas as pd  # noqa: E402

from pipeline.runner import RunConfig, Runner  # noqa: E402

import numpy as np  # noqa: E402

NEW = ["templates", "template_rollouts", "online_pool", "online_runs", "online", "online_summary", "report_online"]
FULL = {"online_runs": {"runs": 50}, "online": {"max_rounds": 20}}


def _run(cfg_kw, targets, overrides=None, force=()):
    cfg = RunConfig(**cfg_kw, overrides=overrides or {}, force=set(force))
    t = time.perf_counter()
    manifest = Runner(cfg, log=lambda *a: None).run(targets)
    wall = time.perf_counter() - t
    stages = {s["stage"]: s.get("wall_time_s") for s in manifest["stages"] if s.get("ran")}
    return wall, stages


def contexts_on_paper_matrix(data: Path, runs: int = 100, rounds: int = 15, n: int = 10) -> None:
    """How much the learner loses with this pool's visual contexts against a food indicator, same matrix."""
    from pipeline import catalog
    from stages import online
    from stages.common import contexts
    vis = catalog.load("visual_contexts", data)
    train = catalog.load("context_training", data)
    allv = pd.concat([vis, train], ignore_index=True)
    foods = online.PAPER_FOODS
    if not set(foods) <= set(allv["food"]):
        print("contexts: the pool lacks some of the 14 foods; skipped")
        return
    m = online.paper_shaped_matrix()
    opt = m.max(axis=1).mean()

    def real(cols):
        per = {f: allv.loc[allv["food"] == f, cols].to_numpy(float) for f in foods}
        return lambda rng, k: np.vstack([per[f][rng.integers(len(per[f]), size=k)] for f in foods])

    cases = [("food indicator (food-separating)", lambda rng, k: np.repeat(np.eye(14), k, axis=0), "minmax"),
             ("noise (no food information)", lambda rng, k: rng.normal(size=(14 * k, 8)), "minmax")]
    for name, (cols, enc) in contexts.CONTEXT_SETS.items():
        cases.append((f"this pool's '{name}' ({len(cols)} features, {enc})", real(cols), enc))
    cols, _ = contexts.CONTEXT_SETS["lab_texture_depth"]
    cases.append((f"this pool's 'lab_texture_depth' as z-scores", real(cols), "zscore"))
    print(f"\nLinUCB on the paper-shaped matrix (optimum {opt:.1%}), {runs} runs x {rounds} rounds, {n} instances "
          f"per food per run; mean over runs:")
    print(f"{'context':52s} {'round 1':>8s} {'round 10':>9s} {'first >=80%':>12s} {'r13-15/opt':>11s}")
    for name, fn, enc in cases:
        c = online.synthetic_curves(m, fn, enc, runs=runs, rounds=rounds, n=n).mean(axis=0)
        hit = np.flatnonzero(c >= 0.8)
        print(f"{name:52s} {c[0]:8.1%} {c[9]:9.1%} {str(hit[0] + 1) if len(hit) else 'never':>12s} "
              f"{c[12:15].mean() / opt:11.1%}")
    sep = catalog.load("context_separability", data)
    print("\nseparability of the 14 foods (cross-validated accuracy, online_summary):")
    for r in sep.to_dict("records"):
        print(f"  {r['features']:45s} {r['n_features']:3d} features  {r['accuracy']:.1%} ({r['samples']} samples, "
              f"{r['folds']} folds)")


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", required=True)
    ap.add_argument("--raw", default="")
    ap.add_argument("--schema-csv", default="")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--trials", type=int, default=0,
                    help="shared.sim_trials of the pool (0: the default); give the one the pool was built with")
    ap.add_argument("--contexts-only", action="store_true", help="only part 3 (needs a built pool)")
    a = ap.parse_args(argv)
    if a.contexts_only:
        contexts_on_paper_matrix(Path(a.data))
        return
    data = Path(a.data)
    kw = {"data": data, "raw": Path(a.raw) if a.raw else data / "raw", "reports": data / "reports",
          "manifests": data / "manifests", "workers": a.workers}
    if a.schema_csv:
        kw["schema_csv"] = Path(a.schema_csv)
    base = {"shared": {"sim_trials": a.trials}} if a.trials else {}
    wall, st = _run(kw, ["report_online"], overrides=json.loads(json.dumps(base)))
    print(f"build (whatever was stale): {wall:.1f} s")
    for s in NEW:
        if s in st:
            print(f"  {s:18s} {st[s]:7.1f} s")
    rows = []
    for label, ov in (("default", {}), ("full: 7 policies, 50 runs, 20 rounds", FULL)):
        wall, st = _run(kw, ["report_online"], overrides=json.loads(json.dumps({**base, **ov})),
                        force=["online_runs", "online", "online_summary", "report_online"])
        rows.append((label, wall, st))
    print(f"\nonline experiment through the runner, {a.workers} workers (machine shared: times are noisy)")
    print(f"{'setting':40s} {'wall s':>7s} {'online':>7s} {'summary':>8s} {'report':>7s}")
    for label, wall, st in rows:
        print(f"{label:40s} {wall:7.1f} {st.get('online', float('nan')):7.1f} "
              f"{st.get('online_summary', float('nan')):8.1f} {st.get('report_online', float('nan')):7.1f}")
    contexts_on_paper_matrix(data)


if __name__ == "__main__":
    main()
