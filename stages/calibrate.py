"""Calibration: fit the food parameters no datasheet gives to observed robot outcomes, within physical bounds.

An on-demand stage (STAGE["on_demand"]): a run without targets leaves it out. Its result is the `calibration`
artifact under the data root, which food_models reads when it exists (so the lock sees it) and applies only with
outcome_calibration=true: by default no outcome enters the food models, and the findings stay predictions. No
calibration is shipped: without a run of this stage, food_models keeps the hand-set values. Run it by name, one task
per observed food:

    acqlib run calibrate                              # the paper's baseline outcomes (Sec. 5.2) on your library
    acqlib run calibrate --observed MY.csv            # your own robot trials (same columns)
    acqlib run --set food_models.outcome_calibration=true   # then simulate with the fitted factors
    python3 -m stages.calibrate [--foods a,b] [--out F]   # the paper's baselines on the paper's library, in a
                                                      # scratch workspace

What is fitted, per food with an observation: two dimensionless factors on the hand-set values of foods.toml,
  hold   - the grip of a pierced piece: hold_per_cm and lateral_per_cm (every layer of a layered food; a particle
           food's cohesion too, the same stickiness);
  pierce - the force that breaks into it: pierce_force (every layer), and a sheet's wedge_force;
each within [1/bound, bound] of the hand-set value (params "bound"; the hand-set values are order-of-magnitude
estimates, so a factor of 3 either way keeps them physical). Sizes, masses, friction and stiffness are measured
quantities and stay as they are. Food geometry, the simulator and every action are the same as in the rollouts stage.

To what: each row of the observed table (food, actions, aggregate "best", n, success_low..success_high, source) is
compared with the same aggregate of seeded simulated rollouts of those actions (n trials each, the rollouts stage's
seeds), and the residual is how far the simulated rate lies outside the observed range (0 inside it). The shipped
table holds only the three baselines (VS, TV, TA): everything about the human-informed actions stays a prediction.

How: the loss is residual^2 + prior * (log hold^2 + log pierce^2), so that among equally good fits the one nearest
the hand-set values wins. Where the hand-set values already give a rate inside the observed range (loss 0, the
minimum) they are kept; otherwise scipy.optimize.brute searches a log-spaced grid (params "grid" points over the
bounds) for hold, then for pierce at the best hold. The search is deterministic over seeded rollouts, so the same
inputs and seed give the same parameters (benchmarks/bench_calibrate.py).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

from stages.common.sim import executor, observed_outcomes_file
from stages.common.sim import foods as sim_foods
from stages.common.sim.settings import SIM_SHARED

OBSERVED_CSV = observed_outcomes_file()
OBSERVED_COLUMNS = ["food", "actions", "aggregate", "n", "success_low", "success_high", "source"]
STAGE = {
    "name": "calibrate",
    "inputs": ["actions", "observed_outcomes"],
    "outputs": ["calibration"],
    "fan_out_by": "food",
    "fan_out_from": "observed_outcomes",
    "params": {
        "bound": 3.0,    # the hold and pierce factors are searched within [1/bound, bound] of the hand-set values
        "grid": 5,       # points of the brute-force grid over [1/bound, bound] (log-spaced), per factor
        "prior": 0.01,   # loss = residual^2 + prior * (ln(hold)^2 + ln(pierce)^2): the pull to the hand-set values
    },
    "shared": SIM_SHARED,   # the rollouts' simulator settings and seeds
    "on_demand": True,      # minutes of rollouts; an option, never part of the default run
}
COLUMNS = ["food", "actions", "aggregate", "n", "observed_low", "observed_high", "source", "hold", "pierce",
           "hold_bounds", "pierce_bounds", "rate_prior", "residual_prior", "rate_fitted", "residual_fitted",
           "evaluations", "rollouts", "grid_json"]


def read_observed(path: Path | str = OBSERVED_CSV) -> pd.DataFrame:
    """The observed-outcomes table, checked: a clear error naming the file and what is wrong."""
    try:
        return observed_table(pd.read_csv(path, comment="#"))
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None


def observed_table(df: pd.DataFrame) -> pd.DataFrame:
    """An observed-outcomes frame, checked and typed (the observed_outcomes source's conversion); a ValueError says
    what is wrong."""
    missing = [c for c in OBSERVED_COLUMNS if c not in df.columns]
    if missing:
        raise ValueError(f"lacks column(s) {', '.join(missing)} (needs {', '.join(OBSERVED_COLUMNS)})")
    bad = df[~df["aggregate"].isin(["best", "each"]) | ~(df["success_low"].between(0, 1))
             | ~(df["success_high"].between(0, 1)) | (df["success_low"] > df["success_high"]) | (df["n"] < 1)]
    if len(bad):
        raise ValueError(f"rows {', '.join(map(str, bad.index.tolist()))} need aggregate best/each, "
                         f"n >= 1 and 0 <= success_low <= success_high <= 1")
    if df["food"].duplicated().any():
        raise ValueError(f"one row per food (duplicated: {', '.join(df.loc[df['food'].duplicated(), 'food'])})")
    df = df[OBSERVED_COLUMNS].reset_index(drop=True)
    return df.astype({"food": str, "actions": str, "aggregate": str, "n": int, "success_low": float,
                      "success_high": float, "source": str})


def scaled(model: dict, hold: float, pierce: float) -> dict:
    """The food model with its hold strength and break-in force scaled (sim.foods.apply_factors)."""
    return sim_foods.apply_factors(model, hold, pierce)


def residual(rate: float, lo: float, hi: float) -> float:
    return max(lo - rate, 0.0, rate - hi)


def _rate(food, model, acts, n, seed, prm, aggregate) -> float:
    rows = executor.run_food(food, model, acts, n, seed, prm)
    per = pd.DataFrame(rows).groupby("action")["success"].mean()
    return float(per.max() if aggregate == "best" else per.mean())


def _evaluated(x) -> tuple[float, float]:
    """The log-factors a rollout is run at (rounded, so that the brute-force grid's points are cache keys)."""
    return tuple(round(float(v), 9) for v in x)


def fit_food(food: str, model: dict, acts: list[dict], obs: dict, params: dict) -> dict:
    """Fit (hold, pierce) of one food to one observation row."""
    prm = executor.params_from(params)
    n, lo, hi = int(obs["n"]), float(obs["success_low"]), float(obs["success_high"])
    b = math.log(float(params["bound"]))
    cache: dict = {}

    def rate(x):
        key = _evaluated(x)
        if key not in cache:
            cache[key] = _rate(food, scaled(model, math.exp(key[0]), math.exp(key[1])), acts, n, int(params["sim_seed"]),
                               prm, obs["aggregate"])
        return cache[key]

    def loss(x):
        return residual(rate(x), lo, hi) ** 2 + float(params["prior"]) * float(x[0] ** 2 + x[1] ** 2)

    g = int(params["grid"])
    x = np.zeros(2)
    if loss(x) > 0:   # the hand-set values already inside the observed range are the minimum (loss 0): kept
        for axis in (0, 1):   # one brute-force pass per parameter (hold, then pierce at the best hold)
            def along(v, axis=axis):
                y = x.copy()
                y[axis] = v[0]
                return loss(y)
            from scipy import optimize
            x[axis] = float(np.atleast_1d(optimize.brute(along, ((-b, b),), Ns=g, finish=None, workers=1))[0])
    # the factors as evaluated: the shipped values are the simulated ones
    prior_rate = rate((0.0, 0.0))
    fitted_rate = rate(x)
    grid = [{"hold": math.exp(k[0]), "pierce": math.exp(k[1]), "rate": v} for k, v in sorted(cache.items())]
    return {"food": food, "actions": obs["actions"], "aggregate": obs["aggregate"], "n": n, "observed_low": lo,
            "observed_high": hi, "source": obs["source"], "hold": math.exp(_evaluated(x)[0]),
            "pierce": math.exp(_evaluated(x)[1]), "hold_bounds": f"[{math.exp(-b):.3g}, {math.exp(b):.3g}]",
            "pierce_bounds": f"[{math.exp(-b):.3g}, {math.exp(b):.3g}]", "rate_prior": prior_rate,
            "residual_prior": residual(prior_rate, lo, hi), "rate_fitted": fitted_rate,
            "residual_fitted": residual(fitted_rate, lo, hi), "evaluations": len(cache),
            "rollouts": len(cache) * n * len(acts),
            "grid_json": json.dumps(grid)}


def run(tables, params):
    """Pure stage function: one calibration row per observed food (foods without a model or actions are excluded)."""
    acts_all, excl = executor.valid_actions(tables["actions"])
    by_name = {a["action"]: a for a in acts_all}
    models = sim_foods.load_foods()   # fitted from the hand-set values (food_models applies the result)
    rows = []
    for obs in tables["observed_outcomes"].to_dict("records"):
        names = [s.strip() for s in str(obs["actions"]).split("|") if s.strip()]
        missing = [a for a in names if a not in by_name]
        if obs["food"] not in models or missing or not names:
            why = f"no food model {obs['food']!r}" if obs["food"] not in models else \
                f"unknown action(s) {', '.join(missing) or '(none)'}"
            excl.append({"key": str(obs["food"]), "rule": "observed_outcome", "file": "", "value": np.nan,
                         "threshold": np.nan, "reason": why})
            continue
        rows.append(fit_food(obs["food"], models[obs["food"]], [by_name[a] for a in names], obs, params))
    out = {"calibration": pd.DataFrame(rows, columns=COLUMNS)}
    if excl:
        out["exclusions"] = pd.DataFrame(excl)
    return out


def calibrate_all(observed: Path | str = OBSERVED_CSV, foods_subset: list[str] | None = None, workers: int = 2,
                  grid: int = STAGE["params"]["grid"], seed: int = 0) -> tuple[pd.DataFrame, float]:
    """Fit every observed food from the hand-set values, as `acqlib run calibrate` does, in a scratch workspace on the
    paper's library (its baselines as the library stage writes them); (calibration table, wall seconds)."""
    import tempfile
    from pipeline import catalog
    from pipeline.runner import RunConfig, Runner
    from stages import reference

    root = Path(tempfile.mkdtemp(prefix="acqlib-calibrate-"))
    obs = read_observed(observed)
    if foods_subset:
        obs = obs[obs["food"].isin(foods_subset)]
    obs.to_csv(root / "observed.csv", index=False)
    cfg = RunConfig(data=root / "data", raw=root / "raw", reports=root / "r", manifests=root / "m", workers=workers,
                    schema_csv=reference.path("action_schema_data.csv"), observed_outcomes=root / "observed.csv",
                    overrides={"calibrate": {"grid": grid}, "shared": {"sim_seed": seed}})
    Runner(cfg, log=lambda *x: None).run(["actions"])
    t = time.perf_counter()
    Runner(cfg, log=lambda *x: None).run(["calibrate"])
    return catalog.load("calibration", cfg.data), time.perf_counter() - t


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python3 -m stages.calibrate", description=__doc__.split("\n")[0])
    ap.add_argument("--observed", default=str(OBSERVED_CSV), help="observed-outcomes CSV (default: the paper's baselines)")
    ap.add_argument("--workers", type=int, default=2, help="processes (one observed food per task)")
    ap.add_argument("--grid", type=int, default=STAGE["params"]["grid"], help="grid points per parameter")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--foods", default="", help="comma-separated subset of the observed foods")
    ap.add_argument("--out", default="", help="write the calibration table here (Parquet)")
    a = ap.parse_args(argv)
    cal, wall = calibrate_all(a.observed, a.foods.split(",") if a.foods else None, a.workers, a.grid, a.seed)
    with pd.option_context("display.width", 200):
        print(cal[["food", "hold", "pierce", "rate_prior", "rate_fitted", "observed_low", "observed_high",
                   "residual_fitted", "evaluations", "rollouts"]].to_string(index=False))
    print(f"calibration: {len(cal)} foods, {int(cal['rollouts'].sum())} rollouts, wall {wall:.1f} s "
          f"on {a.workers} workers")
    if a.out:
        cal.to_parquet(a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
