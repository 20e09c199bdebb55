"""Stage online_summary: the online experiment's numbers, and Experiment 1 for templates against medoids and baselines.

Every interval here is across the runs (n = runs), which are replicates: each run replays its own bootstrap
resample of every food's pool instances (online.pool "bootstrap"), its own food order and its own policy
randomness. An interval is the 2.5th-97.5th percentile of the runs' values: the spread of one run's figure (as the
paper's single run would show), conservative as an interval for the mean, which all runs estimate from one pool.

- online_rounds: per (policy, round) the mean over runs of the round's success, the percentile interval across runs
  (`low`, `high`), `runs`, and the pooled trial counts (`n`, `successes`; not an interval: the trials of one run
  share its pool);
- online_policies: per policy: round-1 success, the run's first round reaching the benchmark (median run and its
  interval; "never" counts as later than any round), the first round reaching near_optimum x the optimum, the final
  round's success, the success over all rounds, each with its interval across runs; the first round of the mean
  curve reaching the benchmark; the optimum: the oracle's success, its arm chosen on the food's other instances
  (never on the one scored), with its interval, and the in-sample optimum (each food's best arm on the pool, scored
  on the same pool: optimistic) for comparison; `vs_linucb`: the success over all rounds minus LinUCB's (visual
  context) in the same run, mean and interval across runs, and the share of runs where it is lower;
- online_foods: per (policy, food) the convergence round: the first round from which every later choice for that food
  is a sufficiently good action (pool success >= min(benchmark, the food's best arm)); median over the runs that
  converged, and the share that did; `learnable` is False for a food no arm ever succeeds on;
- library_comparison: Experiment 1 by family (baselines VS/TV/TA, medoids, templates, medoids + baselines): per
  food the family's best action in hindsight with Wilson interval (n = the pool's trials of that action on that
  food: independent rollouts), and a row "(all)" pooling the best-per-food trials (the paper's 94.6% row). The
  family's best per food is chosen on the same trials it is scored on: coverage of the family, not a policy;
- context_separability: how well the visual features separate the foods: cross-validated accuracy of a logistic
  regression over every food's pool instances and training renders, for the 8 hand-made features, the policies'
  context and all features;
- classified_outcomes: per test food the classified template's predictions (share of instances given its own
  training food, where it has one; the most predicted training food) and its success with right and wrong
  predictions.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from stages.common import contexts, criteria

STAGE = {
    "name": "online_summary",
    "inputs": ["online_trials", "online_stops", "online_pool", "actions", "online_template_map", "visual_contexts",
               "context_training"],
    "outputs": ["online_rounds", "online_policies", "online_foods", "library_comparison", "context_separability",
                "classified_outcomes"],
    # benchmark: the benchmark rounds, online_foods' good arms, library_comparison; wilson_z: library_comparison's
    # intervals; near_optimum: near_optimum_round, the first round reaching this fraction of the optimum
    "shared": ["benchmark", "wilson_z", "near_optimum", "cv_folds"],
    "params": {
        "interval": 0.95,        # across runs: the central share of the runs' values
    },
}
FAMILIES = {"baselines": ("baseline",), "medoids": ("medoid",), "templates": ("template",),
            "medoids+baselines": ("medoid", "baseline")}


def _per_run(stops: pd.DataFrame) -> dict:
    """policy -> (runs x rounds) success per round, NaN after a run's last round."""
    out = {}
    for pol, g in stops.groupby("policy", sort=False):
        g = g.sort_values("run")
        width = max(len(v) for v in g["round_success"])
        m = np.full((len(g), width), np.nan)
        for i, v in enumerate(g["round_success"]):
            m[i, :len(v)] = np.asarray(v, dtype=float)
        out[pol] = m
    return out


def _median_positive(v) -> float:
    v = np.asarray(v, dtype=float)
    v = v[v > 0]
    return float(np.median(v)) if len(v) else np.nan


def _band(values, level: float) -> tuple[float, float]:
    v = np.asarray(values, dtype=float)
    v = v[~np.isnan(v)]
    if not len(v):
        return np.nan, np.nan
    q = (1 - level) / 2
    # inverted_cdf: actual run values, so that "never" (inf) stays inf instead of turning into nan
    return float(np.quantile(v, q, method="inverted_cdf")), float(np.quantile(v, 1 - q, method="inverted_cdf"))


def _first_round(m: np.ndarray, level: float) -> np.ndarray:
    """Per run the first round at or above level (inf: never)."""
    hit = np.nan_to_num(m, nan=-1.0) >= level - 1e-12
    return np.where(hit.any(axis=1), hit.argmax(axis=1) + 1.0, np.inf)


def _rounds(tr: pd.DataFrame, per_run: dict, level: float) -> pd.DataFrame:
    g = tr.groupby(["policy", "round"], sort=False).agg(n=("success", "size"), successes=("success", "sum"),
                                                        foods=("food", "nunique")).reset_index()
    g["successes"] = g["successes"].astype(int)
    rows = []
    for r in g.to_dict("records"):
        col = per_run[r["policy"]][:, int(r["round"]) - 1]
        lo, hi = _band(col, level)
        rows.append({**r, "runs": int((~np.isnan(col)).sum()), "rate": float(np.nanmean(col)),
                     "sd": float(np.nanstd(col, ddof=1)) if (~np.isnan(col)).sum() > 1 else np.nan,
                     "low": lo, "high": hi})
    return pd.DataFrame(rows)


def _in_sample_optimum(pool: pd.DataFrame, arms: list[str]) -> float:
    rate = pool[pool["action"].isin(arms)].groupby(["food", "action"])["success"].mean()
    return float(rate.groupby("food").max().mean()) if len(rate) else np.nan


def _policies(per_run: dict, stops: pd.DataFrame, prm: dict, order: list[str], in_sample: float) -> pd.DataFrame:
    bench, near, level = float(prm["benchmark"]), float(prm["near_optimum"]), float(prm["interval"])
    orc = per_run.get("oracle")
    opt_runs = np.nanmean(orc, axis=1) if orc is not None else np.array([])
    opt = float(opt_runs.mean()) if len(opt_runs) else np.nan
    opt_lo, opt_hi = _band(opt_runs, level)
    rows = []
    for pol in order:
        m = per_run[pol]
        s = stops[stops["policy"] == pol]
        mean_curve = np.nanmean(m, axis=0)
        hit = np.flatnonzero(mean_curve >= bench - 1e-12)
        b = _first_round(m, bench)
        nr = _first_round(m, near * opt) if np.isfinite(opt) else np.full(len(m), np.inf)
        stop = np.where(s.sort_values("run")["stop_round"].to_numpy() > 0,
                        s.sort_values("run")["stop_round"].to_numpy(), np.inf)
        last = np.array([row[~np.isnan(row)][-1] for row in m])
        overall = np.nanmean(m, axis=1)
        row = {"policy": pol, "rounds": int(m.shape[1]), "runs": int(len(m)),
               "first_round_rate": float(np.nanmean(m[:, 0])), "benchmark_round": float(np.median(b)),
               "runs_reaching_benchmark": float(np.isfinite(b).mean()),
               "mean_curve_benchmark_round": int(hit[0] + 1) if len(hit) else 0,
               "near_optimum_round": float(np.median(nr)), "runs_near_optimum": float(np.isfinite(nr).mean()),
               "stop_round": float(np.median(stop)), "runs_stopping": float(np.isfinite(stop).mean()),
               "final_rate": float(last.mean()), "overall_rate": float(overall.mean()),
               "optimum": opt, "optimum_low": opt_lo, "optimum_high": opt_hi, "in_sample_optimum": in_sample}
        # paired with LinUCB on the visual context: the same runs, food orders and instances
        base = per_run.get("linucb")
        diff = overall - np.nanmean(base, axis=1) if base is not None and len(base) == len(m) else np.full(len(m),
                                                                                                           np.nan)
        row["vs_linucb"] = float(np.mean(diff))
        row["worse_than_linucb"] = float(np.mean(diff < 0)) if np.isfinite(diff).all() else np.nan
        for key, v in (("first_round", m[:, 0]), ("benchmark_round", b), ("near_optimum_round", nr),
                       ("final", last), ("overall", overall), ("vs_linucb", diff)):
            row[f"{key}_low"], row[f"{key}_high"] = _band(v, level)
        rows.append(row)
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
        df["wilson_low"], df["wilson_high"] = criteria.wilson(df["successes"], df["n"], z)
    return df


def _separability(vis: pd.DataFrame, training: pd.DataFrame, folds: int) -> pd.DataFrame:
    """Cross-validated accuracy of the food from the visual features, per feature set (the online stage's classifier,
    stratified k-fold, seeded)."""
    from sklearn.model_selection import StratifiedKFold, cross_val_score
    from stages.online import food_classifier
    data = pd.concat([vis.assign(source="pool"), training.assign(source="training")], ignore_index=True)
    y = data["food"].to_numpy(str)
    counts = pd.Series(y).value_counts()
    k = int(min(folds, counts.min())) if len(counts) else 0
    sets = [("basic: the 8 hand-made features", contexts.BASIC_VISUAL)]
    sets += [(f"policy context '{n}'", cols) for n, (cols, _) in contexts.CONTEXT_SETS.items() if n != "basic"]
    sets += [("all visual features", contexts.VISUAL_FEATURES)]
    rows = []
    for name, cols in sets:
        acc = np.nan
        if k >= 2 and len(counts) >= 2:
            cv = StratifiedKFold(k, shuffle=True, random_state=0)
            acc = float(cross_val_score(food_classifier(), data[cols].to_numpy(float), y, cv=cv).mean())
        rows.append({"features": name, "n_features": len(cols), "foods": int(len(counts)), "samples": int(len(y)),
                     "folds": k, "accuracy": acc, "chance": 1.0 / len(counts) if len(counts) else np.nan})
    return pd.DataFrame(rows)


def _classified(tr: pd.DataFrame, tm: pd.DataFrame, pool: pd.DataFrame) -> pd.DataFrame:
    ct = tr[tr["policy"] == "classified_template"].merge(tm[["food", "instance", "predicted", "correct"]],
                                                          on=["food", "instance"], how="left")
    rate = pool.groupby(["food", "action"])["success"].mean()
    rows = []
    for f, g in tm.groupby("food", sort=True):
        twin = str(g["training_food"].iloc[0])
        c = ct[ct["food"] == f]
        top = g["predicted"].value_counts()
        tmpl = g.loc[g["predicted"] == twin, "template"]
        rows.append({"food": f, "training_food": twin, "instances": int(len(g)),
                     "classified_as_own": float(g["correct"].mean()) if twin else np.nan,
                     "most_predicted": str(top.index[0]) if len(top) else "",
                     "most_predicted_share": float(top.iloc[0] / len(g)) if len(top) else np.nan,
                     "trials": int(len(c)), "success": float(c["success"].mean()) if len(c) else np.nan,
                     "success_right": float(c.loc[c["correct"] == True, "success"].mean())  # noqa: E712
                     if (c["correct"] == True).any() else np.nan,  # noqa: E712
                     "success_wrong": float(c.loc[c["correct"] == False, "success"].mean())  # noqa: E712
                     if twin and (c["correct"] == False).any() else np.nan,  # noqa: E712
                     "own_template_rate": float(rate.get((f, tmpl.iloc[0]), np.nan)) if len(tmpl) else np.nan})
    return pd.DataFrame(rows)


def run(tables, params):
    prm = dict(params)   # complete: defaults and shared values (pipeline.invoke, the runner)
    bench, z = float(prm["benchmark"]), float(prm["wilson_z"])
    tr, stops, pool, acts = tables["online_trials"], tables["online_stops"], tables["online_pool"], tables["actions"]
    tm, vis = tables["online_template_map"], tables["visual_contexts"]
    training = tables["context_training"]
    order = list(dict.fromkeys(tr["policy"])) if len(tr) else []
    arms = sorted(set(tr.loc[tr["policy"] == "linucb", "action"]) | set(acts.loc[acts["kind"] == "medoid", "action"]))
    per_run = _per_run(stops) if len(stops) else {}
    return {"online_rounds": _rounds(tr, per_run, float(prm["interval"])) if len(tr) else pd.DataFrame(),
            "online_policies": (_policies(per_run, stops, prm, order, _in_sample_optimum(pool, arms)) if len(tr)
                                else pd.DataFrame()),
            "online_foods": _foods(tr, pool, arms, bench) if len(tr) else pd.DataFrame(),
            "library_comparison": _comparison(pool, acts, bench, z),
            "context_separability": (_separability(vis, training, int(prm["cv_folds"])) if len(vis)
                                     else pd.DataFrame()),
            "classified_outcomes": _classified(tr, tm, pool) if len(tr) and len(tm) else pd.DataFrame()}
