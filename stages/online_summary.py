"""Stage online_summary: the online experiment's numbers, and Experiment 1 for templates against medoids and baselines.

- online_rounds: per (policy, round) the success over every run's trials of that round, with its Wilson 95% interval
  (n = runs still playing x foods; the paper's Fig. 3 right has n = 14, one run), and the interval one run of n = foods
  would have at that rate (`one_run_low`, `one_run_high`);
- online_policies: per policy the first round whose pooled success reaches the benchmark (0 = never), the median over
  runs of each run's first such round and of its stop round (first round above stop_success), the share of runs that
  got there, the first round reaching near_optimum x the oracle's success (near_optimum_round), the final round's
  success with interval, and the oracle's (the optimum) for reference;
- online_foods: per (policy, food) the convergence round: the first round from which every later choice for that food
  is a sufficiently good action (pool success >= min(benchmark, the food's best arm)); median over the runs that
  converged, and the share that did; `learnable` is False for a food no arm ever succeeds on (it "converges" in
  round 1 trivially);
- library_comparison: Experiment 1 by family (baselines VS/TV/TA, medoids, templates, and medoids + baselines): per
  food the family's best action with Wilson interval, and a row "(all)" pooling the best-per-food trials (the
  paper's 94.6% row), with how many foods reach the benchmark (coverage).
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from stages.common import contexts

STAGE = {
    "name": "online_summary",
    "inputs": ["online_trials", "online_stops", "online_pool", "actions"],
    "outputs": ["online_rounds", "online_policies", "online_foods", "library_comparison"],
    "params": {"benchmark": 0.8, "z": 1.959963984540054,
               "near_optimum": 0.9},   # near_optimum_round: first round reaching this fraction of the oracle's success
}
FAMILIES = {"baselines": ("baseline",), "medoids": ("medoid",), "templates": ("template",),
            "medoids+baselines": ("medoid", "baseline")}


def _rounds(tr: pd.DataFrame, z: float) -> pd.DataFrame:
    g = tr.groupby(["policy", "round"], sort=False).agg(n=("success", "size"), successes=("success", "sum"),
                                                        runs=("run", "nunique"), foods=("food", "nunique"))
    g = g.reset_index()
    g["successes"] = g["successes"].astype(int)
    g["rate"] = g["successes"] / g["n"]
    g["wilson_low"], g["wilson_high"] = contexts.wilson(g["successes"], g["n"], z)
    g["one_run_low"], g["one_run_high"] = contexts.wilson(np.round(g["rate"] * g["foods"]), g["foods"], z)
    return g


def _median_positive(v) -> float:
    v = np.asarray(v, dtype=float)
    v = v[v > 0]
    return float(np.median(v)) if len(v) else np.nan


def _policies(rounds: pd.DataFrame, stops: pd.DataFrame, bench: float, order: list[str], near: float) -> pd.DataFrame:
    rows = []
    oracle = rounds[rounds["policy"] == "oracle"]
    opt = float(oracle["successes"].sum() / oracle["n"].sum()) if len(oracle) else np.nan
    for pol in order:
        r = rounds[rounds["policy"] == pol].sort_values("round")
        s = stops[stops["policy"] == pol]
        hit = r.loc[r["rate"] >= bench, "round"]
        close = r.loc[r["rate"] >= near * opt, "round"] if np.isfinite(opt) else r["round"].iloc[:0]
        last = r.iloc[-1]
        rows.append({"policy": pol, "rounds": int(r["round"].max()), "runs": int(s["run"].nunique()),
                     "first_round_rate": float(r.iloc[0]["rate"]), "first_round_low": float(r.iloc[0]["wilson_low"]),
                     "first_round_high": float(r.iloc[0]["wilson_high"]),
                     "benchmark_round": int(hit.iloc[0]) if len(hit) else 0,
                     "near_optimum_round": int(close.iloc[0]) if len(close) else 0,
                     "median_run_benchmark_round": _median_positive(s["first_benchmark_round"]),
                     "runs_reaching_benchmark": float((s["first_benchmark_round"] > 0).mean()) if len(s) else np.nan,
                     "median_stop_round": _median_positive(s["stop_round"]),
                     "runs_stopping": float((s["stop_round"] > 0).mean()) if len(s) else np.nan,
                     "final_rate": float(last["rate"]), "final_low": float(last["wilson_low"]),
                     "final_high": float(last["wilson_high"]), "final_n": int(last["n"]),
                     "overall_rate": float(r["successes"].sum() / r["n"].sum()), "optimum": opt})
    return pd.DataFrame(rows)


def _foods(tr: pd.DataFrame, pool: pd.DataFrame, arms: list[str], bench: float) -> pd.DataFrame:
    rate = pool.groupby(["food", "action"])["success"].mean()
    best = pool[pool["action"].isin(arms)].groupby(["food", "action"])["success"].mean().groupby("food").max()
    good_level = np.minimum(bench, best)
    rows = []
    rounds = int(tr["round"].max()) if len(tr) else 0
    for (pol, food), g in tr.groupby(["policy", "food"], sort=True):
        ok = np.array([rate.get((food, a), 0.0) for a in g["action"]]) >= good_level.get(food, bench) - 1e-12
        g = g.assign(ok=ok)
        conv = []
        for _, gr in g.groupby("run", sort=True):
            okr = gr.sort_values("round")["ok"].to_numpy()
            bad = np.flatnonzero(~okr)
            conv.append(1 if not len(bad) else (int(bad[-1]) + 2 if bad[-1] + 1 < len(okr) else 0))
        conv = np.array(conv)
        rows.append({"policy": pol, "food": food, "good_level": float(good_level.get(food, bench)),
                     "best_rate": float(best.get(food, np.nan)), "learnable": bool(best.get(food, 0.0) > 0),
                     "success": float(g["success"].mean()),
                     "converged_share": float((conv > 0).mean()), "convergence_round": _median_positive(conv),
                     "rounds": rounds})
    return pd.DataFrame(rows)


def _comparison(pool: pd.DataFrame, acts: pd.DataFrame, bench: float, z: float) -> pd.DataFrame:
    order = {a: i for i, a in enumerate(acts["action"])}
    cell = (pool.groupby(["kind", "action", "food"]).agg(n=("success", "size"), successes=("success", "sum"))
            .reset_index())
    cell["rate"] = cell["successes"] / cell["n"]
    cell["_o"] = cell["action"].map(order).fillna(len(order))
    rows = []
    for fam, kinds in FAMILIES.items():
        sub = cell[cell["kind"].isin(kinds)]
        if not len(sub):
            continue
        best = (sub.sort_values(["food", "rate", "_o", "action"], ascending=[True, False, True, True])
                .groupby("food", sort=True).head(1))
        for b in best.to_dict("records"):
            rows.append({"family": fam, "food": b["food"], "actions": int(sub["action"].nunique()),
                         "best_action": b["action"], "n": int(b["n"]), "successes": int(b["successes"]),
                         "rate": float(b["rate"]), "reaches_benchmark": bool(b["rate"] >= bench)})
        k, n = int(best["successes"].sum()), int(best["n"].sum())
        rows.append({"family": fam, "food": "(all)", "actions": int(sub["action"].nunique()), "best_action": "",
                     "n": n, "successes": k, "rate": k / n if n else np.nan,
                     "reaches_benchmark": bool((best["rate"] >= bench).all()),
                     "foods_covered": int((best["rate"] >= bench).sum()), "foods": int(len(best))})
    df = pd.DataFrame(rows)
    if len(df):
        df["wilson_low"], df["wilson_high"] = contexts.wilson(df["successes"], df["n"], z)
    return df


def run(tables, params):
    bench, z = float(params["benchmark"]), float(params["z"])
    tr, stops, pool, acts = tables["online_trials"], tables["online_stops"], tables["online_pool"], tables["actions"]
    order = list(dict.fromkeys(tr["policy"])) if len(tr) else []
    rounds = _rounds(tr, z) if len(tr) else pd.DataFrame()
    arms = sorted(set(tr.loc[tr["policy"] == "linucb", "action"]) | set(acts.loc[acts["kind"] == "medoid", "action"]))
    return {"online_rounds": rounds,
            "online_policies": (_policies(rounds, stops, bench, order, float(params["near_optimum"])) if len(tr)
                                else pd.DataFrame()),
            "online_foods": _foods(tr, pool, arms, bench) if len(tr) else pd.DataFrame(),
            "library_comparison": _comparison(pool, acts, bench, z)}
