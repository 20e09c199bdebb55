"""Is the simulator's time step fine enough? The grid (the paper's medoids and the baselines on the 14 foods) at a step
and at half of it, through the runner, compared per food.

    python benchmarks/bench_convergence.py                       # 1/240 s against 1/480 s, 3 trials a pair
    python benchmarks/bench_convergence.py --steps 240,480,960   # each step against the next, one table each
    python benchmarks/bench_convergence.py --trials 2 --foods spinach,rice --set sim_arm_stiffness=0
    python benchmarks/bench_convergence.py --vary sim_solver_iterations=50,25   # another setting than the step
    python benchmarks/bench_convergence.py --variant sim_time_step=1/480,sim_substeps=2 \
        --variant sim_time_step=1/240,sim_substeps=4          # settings that change together (the control step)

Per food and pair of steps: the share of rollouts whose outcome (success) changes, and the median change of the forces
that decide them, each against what it is compared with: the largest filtered axial force on one tine against the
food's break-in force per tine (pierce_force / 4: what pierces), the distance the tines dragged across a leaf at its
wedge force against its wedge_travel (what catches it; sheets only), and the peak F/T force, relative to itself, over the rollouts
where it reaches 1 N (what the thresholds compare). The criterion of issue 29: halving the step changes at most 5% of
a food's outcomes and its deciding forces by at most 10%. The wall time of each grid is printed too (2 workers), and
the tables are saved under --out.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_rollouts import run_grid  # noqa: E402

# what decides an outcome: the axial force that pierces, the drag across a leaf (at its wedge force) that catches it
FORCES = {"peak_tine_axial": "axial (pierce)", "peak_drag_m": "leaf drag (wedge travel)", "peak_force": "F/T peak"}
KEY = ["food", "action", "trial"]


def _scales(food: str) -> dict:
    """What each deciding force is compared with for this food (None: not deciding here)."""
    from stages.common.sim import foods
    m = foods.load_foods().get(food, {})
    src = m["layers"][0] if m.get("form") == "layers" else m
    sheet = bool(m.get("sheet"))   # a sheet is caught by the drag across it, never pierced (executor._mechanisms)
    return {"peak_tine_axial": None if sheet else float(src.get("pierce_force", np.nan)) / 4.0,
            "peak_drag_m": float(m["wedge_travel"]) if sheet else None, "peak_force": "self"}


def compare(a: pd.DataFrame, b: pd.DataFrame, floor: float = 1.0) -> pd.DataFrame:
    """Per food: outcome changes between two grids (rows matched by food, action, trial) and force changes."""
    m = a.merge(b, on=KEY, suffixes=("_a", "_b"))
    rows = []
    for food, g in m.groupby("food", sort=True):
        row = {"food": food, "n": len(g), "changed": float((g["success_a"] != g["success_b"]).mean()),
               "rate_a": g["success_a"].mean(), "rate_b": g["success_b"].mean()}
        for col, scale in _scales(food).items():
            label = FORCES[col]
            if col + "_a" not in g or scale is None:
                row[label] = np.nan
                continue
            x, y = g[col + "_a"].to_numpy(float), g[col + "_b"].to_numpy(float)
            if scale == "self":
                keep = np.maximum(x, y) >= floor
                d = np.abs(y[keep] - x[keep]) / np.maximum(x[keep], y[keep])
            else:
                d = np.abs(y - x) / scale
            row[label] = float(np.median(d)) if len(d) else np.nan
        rows.append(row)
    t = pd.DataFrame(rows)
    worst = {"food": "(worst)", "n": int(t["n"].sum()), "changed": t["changed"].max(), "rate_a": np.nan,
             "rate_b": np.nan, **{lab: t[lab].max() for lab in FORCES.values()}}
    return pd.concat([t, pd.DataFrame([worst])], ignore_index=True)


def _settings(items: list[str]) -> dict:
    out = {}
    for it in items:
        k, v = it.split("=", 1)
        try:
            num, _, den = v.partition("/")
            out[k] = json.loads(num) / json.loads(den) if den else json.loads(
                v.lower() if v.lower() in ("true", "false") else v)
        except ValueError:
            out[k] = v
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", default="240,480", help="steps per second, each compared with the next")
    ap.add_argument("--trials", type=int, default=3)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--foods", default="", help="a subset of the foods (comma-separated)")
    ap.add_argument("--set", action="append", default=[], metavar="sim_NAME=V", help="another shared setting")
    ap.add_argument("--vary", default="", metavar="sim_NAME=V1,V2,...",
                    help="compare values of this setting instead of steps (each against the next)")
    ap.add_argument("--variant", action="append", default=[], metavar="sim_NAME=V,sim_NAME=V",
                    help="one variant given as several settings (repeat: each against the next; a/b is a fraction)")
    ap.add_argument("--out", default="/tmp/acqlib-bench-convergence")
    a = ap.parse_args(argv)
    extra = _settings(a.set)
    if a.variant:
        variants = [(v, _settings(v.split(","))) for v in a.variant]
    elif a.vary:
        name, values = a.vary.split("=", 1)
        variants = [(f"{name}={v}", _settings([f"{name}={v}"])) for v in values.split(",")]
    else:
        variants = [(f"1/{hz} s", {"sim_time_step": 1.0 / int(hz)}) for hz in a.steps.split(",")]
    foods = a.foods.split(",") if a.foods else None
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    grids = {}
    for k, (label, setting) in enumerate(variants):
        df, wall, cpu = run_grid(a.trials, a.workers, {**extra, **setting}, f"v{k}", foods)
        df.drop(columns=["contact_trace"]).to_parquet(out / f"rollouts_{k}.parquet")
        grids[label] = df
        print(f"{label}: {len(df)} rollouts, wall {wall:.1f} s, worker CPU {cpu:.1f} s, success "
              f"{df['success'].mean():.1%}", flush=True)
    labels = [label for label, _ in variants]
    for k, (lo, hi) in enumerate(zip(labels, labels[1:])):
        t = compare(grids[lo], grids[hi])
        t.to_csv(out / f"convergence_{k}_{k + 1}.csv", index=False)
        ok = (t["changed"] <= 0.05) & (t[list(FORCES.values())].fillna(0) <= 0.10).all(axis=1)
        print(f"\n{lo} against {hi} ({a.trials} trials a pair): outcomes changed, median relative force "
              f"change; ok = at most 5% and 10%")
        print(t.assign(ok=np.where(ok, "yes", "no")).to_string(index=False, float_format=lambda v: f"{v:.2f}"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
