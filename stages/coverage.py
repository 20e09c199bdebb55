"""Stage coverage: success rates with Wilson 95% intervals per action x food, and the paper's two hypotheses.

- coverage: per (action, food) n, successes, rate, Wilson interval, mean mass, failure counts, and how the
  rollouts went (n_pierced: a piece pierced; n_cut_approach / _grasp / _extraction: the phase ended on a threshold;
  grasp_done_median: the median share of the grasp's in-food motion that ran before its threshold ended it);
- coverage_foods: per food the best action, whether it reaches the benchmark, the best baseline next to the best
  library action; a last row "(all)" pools the best-per-food trials (the paper's 94.6%, n = 140);
- coverage_actions: per action its best rate and every food at that rate (best_foods), how many foods reach the
  benchmark / acceptable rate;
- coverage_by_k: best-per-food coverage as the library shrinks from all medoids to k_min. Medoids are kept by
  cluster size (largest first) when the actions table has a "cluster_size" (or "size") column, else in table
  order (A0 first);
  the rule used is in the "k_rule" column.
- validation_findings: the paper's nine Experiment 1 findings (Sec. 5.2) against the grid (stages.common.sim.paper);
  the paper's medoids carry its Cluster IDs (paper_action), the action numbers its text uses.
Ties for "best" go to the higher rate, then the higher Wilson lower bound, then the earlier action.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from stages.common import criteria
from stages.common.sim import paper

STAGE = {
    "name": "coverage",
    "inputs": ["rollouts", "actions", "food_models"],
    "outputs": ["coverage", "coverage_foods", "coverage_actions", "coverage_by_k", "validation_findings"],
    "shared": ["wilson_z", "benchmark", "acceptable", "k_min"],
    "params": {},
}
FAILURES = paper.FAILURE_CLASSES


def _best(group: pd.DataFrame) -> pd.Series:
    g = group.sort_values(["rate", "wilson_low", "_order"], ascending=[False, False, True])
    return g.iloc[0]


def run(tables, params):
    z = float(params["wilson_z"])
    r, acts = tables["rollouts"], tables["actions"]
    ids = paper.paper_ids(acts)
    cov = _cells(r, acts, ids, z)
    cf = _foods(cov, float(params["benchmark"]), z)
    ca = _actions(cov, cf, acts, ids, float(params["benchmark"]), float(params["acceptable"]))
    bk = _by_k(cov, acts, int(params["k_min"]), float(params["benchmark"]), z)
    # the optional outcome calibration makes the baselines' parts of the findings inputs, not predictions
    fm = tables.get("food_models")
    calibrated = fm is not None and any('"calibration"' in str(j) for j in fm["params_json"])
    fnd = paper.findings(cov, cf, bk, ids, float(params["benchmark"]), float(params["acceptable"]), calibrated)
    return {"coverage": cov.drop(columns="_order"), "coverage_foods": cf, "coverage_actions": ca,
            "coverage_by_k": bk, "validation_findings": fnd}


def _cells(r: pd.DataFrame, acts: pd.DataFrame, ids: dict, z: float) -> pd.DataFrame:
    """One row per (action, food): n, successes, rate, Wilson interval, mean mass, a count per failure mode; sorted
    by food, then action in the actions table's order (kept in "_order" for the tie-breaks of _best)."""
    order = {a: i for i, a in enumerate(acts["action"])}
    kind = dict(zip(acts["action"], acts["kind"]))
    cov = (r.groupby(["action", "food"], sort=False)
           .agg(n=("success", "size"), successes=("success", "sum"), mean_mass_g=("mass_acquired_g", "mean"))
           .reset_index())
    for f in FAILURES:
        counts = r[r["failure"] == f].groupby(["action", "food"]).size()
        cov["n_" + f.replace(" ", "_")] = [int(counts.get((a, fd), 0)) for a, fd in zip(cov["action"], cov["food"])]
    # how the rollouts went, for the findings' "why not": pieces pierced, phases ended on a force/torque threshold
    for col, hit in (("n_pierced", r["pierced"] > 0), ("n_cut_approach", r["cut_approach"]),
                     ("n_cut_grasp", r["cut_grasp"]), ("n_cut_extraction", r["cut_extraction"])):
        counts = hit.groupby([r["action"], r["food"]]).sum()
        cov[col] = [int(counts.get((a, fd), 0)) for a, fd in zip(cov["action"], cov["food"])]
    # the median share of the grasp's in-food motion that ran (NaN: the action has none)
    done = r.groupby(["action", "food"])["grasp_done"].median()
    cov["grasp_done_median"] = [float(done.get((a, fd), np.nan)) for a, fd in zip(cov["action"], cov["food"])]
    cov["successes"] = cov["successes"].astype(int)
    cov["rate"] = cov["successes"] / cov["n"]
    cov["wilson_low"], cov["wilson_high"] = criteria.wilson(cov["successes"], cov["n"], z)
    cov.insert(1, "kind", cov["action"].map(kind))
    cov.insert(2, "paper_action", cov["action"].map(ids).astype("Int64"))
    cov["_order"] = cov["action"].map(order)
    return cov.sort_values(["food", "_order"]).reset_index(drop=True)


def _foods(cov: pd.DataFrame, benchmark: float, z: float) -> pd.DataFrame:
    """Per food the best action overall, the best library action and the best baseline; then the "(all)" row."""
    foods = []
    for food, g in cov.groupby("food", sort=True):
        b = _best(g)
        row = {"food": food, "best_action": b["action"], "best_kind": b["kind"], "best_rate": b["rate"],
               "best_low": b["wilson_low"], "best_high": b["wilson_high"],
               "reaches_benchmark": bool(b["rate"] >= benchmark)}
        for tag, sub in (("library", g[g["kind"] != "baseline"]), ("baseline", g[g["kind"] == "baseline"])):
            row.update(_best_of(tag, sub))
        row["library_reaches_benchmark"] = bool(row["library_rate"] >= benchmark)
        row["library_at_least_baseline"] = bool(row["library_rate"] >= np.nan_to_num(row["baseline_rate"]))
        foods.append(row)
    cf = pd.DataFrame(foods)
    if len(cf):
        cf = pd.concat([cf, pd.DataFrame([_pooled_row(cf, z)])], ignore_index=True)
    return cf


def _best_of(tag: str, sub: pd.DataFrame) -> dict:
    """The {tag}_* columns of a food's row: its best action among `sub` (empty action and NaN rate if none)."""
    if not len(sub):
        return {f"{tag}_action": "", f"{tag}_rate": np.nan, f"{tag}_low": np.nan,
                f"{tag}_high": np.nan, f"{tag}_n": 0, f"{tag}_successes": 0}
    s = _best(sub)
    return {f"{tag}_action": s["action"], f"{tag}_rate": s["rate"], f"{tag}_low": s["wilson_low"],
            f"{tag}_high": s["wilson_high"], f"{tag}_n": int(s["n"]), f"{tag}_successes": int(s["successes"])}


def _pooled_row(cf: pd.DataFrame, z: float) -> dict:
    """The "(all)" row: the best-per-food trials pooled (the paper's 94.6%, n = 140); the flags hold for every food."""
    total = {"food": "(all)", "best_action": "", "best_kind": ""}
    for tag in ("library", "baseline"):
        k, n = cf[f"{tag}_successes"].sum(), cf[f"{tag}_n"].sum()
        lo, hi = criteria.wilson([k], [n], z)
        total.update({f"{tag}_action": "", f"{tag}_rate": k / n if n else np.nan, f"{tag}_low": lo[0],
                      f"{tag}_high": hi[0], f"{tag}_n": int(n), f"{tag}_successes": int(k)})
    total["reaches_benchmark"] = bool(cf["reaches_benchmark"].all())
    total["library_reaches_benchmark"] = bool(cf["library_reaches_benchmark"].all())
    total["library_at_least_baseline"] = bool(cf["library_at_least_baseline"].all())
    return total


def _actions(cov: pd.DataFrame, cf: pd.DataFrame, acts: pd.DataFrame, ids: dict, benchmark: float,
             acceptable: float) -> pd.DataFrame:
    """Per action its best rate, the foods at that rate, how many foods reach the benchmark / acceptable rate, and
    the foods it is the best library action for; in the actions table's order."""
    order = {a: i for i, a in enumerate(acts["action"])}
    kind = dict(zip(acts["action"], acts["kind"]))
    acts_rows = []
    for a, g in cov.groupby("action", sort=False):
        b = _best(g)
        best_for = (cf[(cf["food"] != "(all)") & (cf["library_action"] == a) & (cf["library_rate"] > 0)]["food"]
                    .tolist() if len(cf) else [])
        at_best = g.loc[g["rate"] == b["rate"], "food"].sort_values().tolist()
        acts_rows.append({"action": a, "kind": kind.get(a, ""), "paper_action": ids.get(a),
                          "best_rate": b["rate"], "best_foods": ",".join(at_best),
                          "n_foods_benchmark": int((g["rate"] >= benchmark).sum()),
                          "n_foods_acceptable": int((g["rate"] >= acceptable).sum()),
                          "reaches_benchmark": bool((g["rate"] >= benchmark).any()),
                          "reaches_acceptable": bool((g["rate"] >= acceptable).any()),
                          "best_library_action_for": ",".join(best_for)})
    ca = pd.DataFrame(acts_rows)
    if len(ca):
        ca = ca.assign(_o=ca["action"].map(order)).sort_values("_o").drop(columns="_o").reset_index(drop=True)
        ca["paper_action"] = ca["paper_action"].astype("Int64")
    return ca


def _by_k(cov: pd.DataFrame, acts: pd.DataFrame, k_min: int, benchmark: float, z: float) -> pd.DataFrame:
    """Best-per-food coverage as the library shrinks from all medoids to k_min (see _ranked_medoids for which stay)."""
    ranked, rule = _ranked_medoids(acts)
    lib_cov = cov[cov["kind"] != "baseline"]
    by_k = []
    for k in range(len(ranked), min(k_min, len(ranked)) - 1, -1):
        keep = ranked[:k]
        sub = lib_cov[lib_cov["action"].isin(keep)]
        if not len(sub):
            continue
        best = sub.groupby("food", sort=True).apply(_best, include_groups=False)
        kk, nn = best["successes"].sum(), best["n"].sum()
        lo, hi = criteria.wilson([kk], [nn], z)
        low_foods = best.index[best["rate"] < benchmark].tolist()
        by_k.append({"k": k, "k_rule": rule, "actions": ",".join(keep), "foods": int(len(best)),
                     "foods_covered": int((best["rate"] >= benchmark).sum()),
                     "coverage": bool(not low_foods), "foods_below_benchmark": ",".join(low_foods),
                     "best_rate_pooled": kk / nn, "pooled_low": lo[0], "pooled_high": hi[0]})
    return pd.DataFrame(by_k)


def _ranked_medoids(acts: pd.DataFrame) -> tuple[list, str]:
    """The library's actions in the order they are kept as it shrinks, and the rule: by cluster size (largest
    first, ties in table order) when the actions table has a complete "cluster_size" (or "size") column, else in
    table order."""
    med = acts[acts["kind"] != "baseline"].reset_index(drop=True)
    size_col = next((c for c in ("cluster_size", "size") if c in med.columns and med[c].notna().all()), None)
    if size_col:
        med = med.assign(_o=range(len(med))).sort_values([size_col, "_o"], ascending=[False, True])
        return med["action"].tolist(), "largest clusters kept"
    return med["action"].tolist(), "table order kept"
