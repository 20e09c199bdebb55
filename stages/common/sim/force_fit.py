"""Calibration on physics, not on outcomes: the demonstrations' own recorded forces fit the simulator's shared constants.

Every force threshold of a schema point is half of a recorded peak force (docs: extraction; the paper's Appendix B):
Grasp_Force_Threshold = 0.5 max |F| over [contact, extraction]. Replaying a demonstration on its own food in the
simulator, from the demonstrations' food frame (the footprint's centre on the plate, aim = "human") along its own
approach and in-food motion, with no threshold cutting it short (the person did not stop at half their peak), gives a
simulated peak over the same phase. A shared constant is fitted so that the simulated peaks match the recorded ones:
here the arm's compliance at the fork tip (sim_arm_stiffness, N/m), the one constant that sets how much force a
commanded travel into the food and plate builds. Nothing about any outcome is used.

The fit is a grid over candidate stiffnesses, the error the median |log(simulated / recorded)| over the replayed
demonstrations of the fit half of the foods; the other half is the check. The foods are those that have both human
demonstrations (the paper's schema points, names normalised) and a food model; the halves are fixed (alternate foods
in name order), the demonstrations per food the first `per_food` in the CSV's order, one seeded food instance each:
the same inputs give the same constant (benchmarks/bench_force_fit.py).
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd

from stages.common import schema

# demonstration food names (normalised by schema.normalise_food) -> the food model they were recorded on
HUMAN_TO_MODEL = {"broccoli": "broccoli", "fries": "fries", "noodles": "noodles", "sandwich": "sandwich",
                  "spinach": "spinach", "jello": "jello", "mashedpotatoes": "mashed_potatoes",
                  "donutholes": "donut_holes", "riceandbeans": "rice"}
RECORDED = "Grasp_Force_Threshold"   # half the recorded peak |F| over [contact, extraction]


def demonstrations(schema_points: pd.DataFrame, per_food: int) -> pd.DataFrame:
    """The replayable demonstrations: those on a modelled food, with a grasp, the first per_food of each food."""
    d = schema_points.copy()
    d["model"] = d["Food"].map(lambda f: HUMAN_TO_MODEL.get(schema.normalise_food(f)))
    d = d[d["model"].notna() & (pd.to_numeric(d["Grasp_Duration"], errors="coerce") > 0)
          & (pd.to_numeric(d[RECORDED], errors="coerce") > 0)]
    return d.groupby("model", sort=True, group_keys=False).head(per_food).reset_index(drop=True)


def halves(foods) -> tuple[list[str], list[str]]:
    """(fit, check): alternate foods in name order."""
    s = sorted(set(foods))
    return s[0::2], s[1::2]


def replay_action(row: dict) -> dict:
    """A schema point as the simulator runs it in a replay: its own motion and offset, no threshold."""
    a = {c: float(row[c]) for c in schema.SCHEMA_COLUMNS}
    for c in ("Pre_Grasp_Force_Threshold", "Grasp_Force_Threshold", "Grasp_Torque_Threshold"):
        a[c] = np.nan   # no threshold: the person's motion runs to its end
    a.update({"Pre_Grasp_Torque_Threshold": np.nan, "Extraction_Force_Threshold": np.nan,
              "Extraction_Torque_Threshold": np.nan, "action": f"demo{int(row['_i'])}", "kind": "demonstration",
              "utensil": "fork"})
    return a


def replay(demos: pd.DataFrame, models: dict, prm, seed: int = 0) -> pd.DataFrame:
    """One rollout per demonstration on its food (aim human, thresholds as_is): recorded and simulated grasp peaks."""
    from stages.common.sim import executor
    prm = dataclasses.replace(prm, aim="human", threshold_profile="as_is", hold_time=0.5)
    rows = []
    cid = executor._client()
    for i, r in enumerate(demos.to_dict("records")):
        model = models[r["model"]]
        settled = executor.settled_pile(r["model"], model, prm)
        out = executor.run_trial(cid, replay_action(r | {"_i": i}), r["model"], model,
                                 executor.trial_seed(seed, r["model"], i), prm, settled=settled)
        rows.append({"food": r["model"], "demo": i, "recorded_peak_n": 2.0 * float(r[RECORDED]),
                     "simulated_peak_n": out["peak_grasp_force"]})
    return pd.DataFrame(rows)


def error(t: pd.DataFrame) -> float:
    """The median |log(simulated / recorded)| (0: the peaks match; 0.69: off by a factor of 2)."""
    ratio = t["simulated_peak_n"].clip(lower=1e-3) / t["recorded_peak_n"]
    return float(np.median(np.abs(np.log(ratio))))


CANDIDATES = (1000.0, 1500.0, 2000.0, 3000.0, 4000.0)   # N/m, sim_arm_stiffness tried


def fit(schema_points: pd.DataFrame, prm, per_food: int = 3, candidates=CANDIDATES, workers: int = 2,
        seed: int = 0) -> tuple[pd.DataFrame, dict]:
    """Replay the demonstrations at every candidate arm stiffness (dask, one task per candidate; local processes
    when workers > 1). Returns (every replay with its candidate, the summary: the candidate with the smallest error
    on the fit half, and the errors of every candidate on both halves)."""
    import dask

    from stages.common.sim import foods
    demos = demonstrations(schema_points, per_food)
    models = foods.load_foods()
    tasks = [dask.delayed(replay)(demos, models, dataclasses.replace(prm, arm_stiffness=float(k)), seed)
             for k in candidates]
    done = dask.compute(*tasks, scheduler="processes" if workers > 1 else "synchronous", num_workers=workers)
    table = pd.concat([t.assign(arm_stiffness=float(k)) for k, t in zip(candidates, done)], ignore_index=True)
    fit_foods, check_foods = halves(table["food"])
    per_k = {float(k): {"fit": error(g[g["food"].isin(fit_foods)]), "check": error(g[g["food"].isin(check_foods)])}
             for k, g in table.groupby("arm_stiffness")}
    best = min(per_k, key=lambda k: (per_k[k]["fit"], k))
    return table, {"arm_stiffness": best, "fit_foods": fit_foods, "check_foods": check_foods, "errors": per_k,
                   "demonstrations": len(demos)}


def main(argv=None) -> int:
    """python3 -m stages.common.sim.force_fit [--per-food N] [--workers N]: fit and print the arm stiffness."""
    import argparse
    import time
    from stages import reference
    from stages.common.sim.settings import SimParams
    ap = argparse.ArgumentParser(prog="python3 -m stages.common.sim.force_fit", description=__doc__.split("\n")[0])
    ap.add_argument("--per-food", type=int, default=3, help="demonstrations replayed per food")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default="", help="write every replay here (Parquet)")
    a = ap.parse_args(argv)
    t = time.perf_counter()
    table, s = fit(pd.read_csv(reference.path("action_schema_data.csv")), SimParams(), a.per_food,
                   workers=a.workers)
    print(f"{s['demonstrations']} demonstrations replayed on their foods, {len(CANDIDATES)} candidates, "
          f"{time.perf_counter() - t:.0f} s; fit half: {', '.join(s['fit_foods'])}; check half: "
          f"{', '.join(s['check_foods'])}")
    print("arm_stiffness  error(fit)  error(check)   (median |log(simulated / recorded peak)|)")
    for k, e in s["errors"].items():
        print(f"{k:13.0f}  {e['fit']:10.3f}  {e['check']:12.3f}" + ("   <- fitted" if k == s["arm_stiffness"] else ""))
    ratio = table.assign(r=table["simulated_peak_n"] / table["recorded_peak_n"])
    print("\nmedian simulated / recorded peak per food at the fitted stiffness:")
    print(ratio[ratio["arm_stiffness"] == s["arm_stiffness"]].groupby("food")["r"].median().round(2).to_string())
    if a.out:
        table.to_parquet(a.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
