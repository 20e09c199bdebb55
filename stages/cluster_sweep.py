"""Elbow sweep: k-medoids inertia for k = k_min..k_max on the standardised schema points, knee by kneed.

Follows the paper's clustering (the paper's released clustering script): the 23 CLUSTER_FEATURES, StandardScaler,
scikit-learn-extra KMedoids (alternate / heuristic), knee by KneeLocator(convex, decreasing, interp1d, S=1).
With compare_pam the sweep is repeated with method "pam" for comparison; the chosen k is always taken
from the rows of `method` (the paper-faithful alternate by default).
"""
from __future__ import annotations

import warnings

import numpy as np
import pandas as pd

from stages.common.schema import CLUSTER_FEATURES

STAGE = {
    "name": "cluster_sweep",
    "inputs": ["schema_points"],
    "outputs": ["elbow"],
    "params": {
        "k_max": 60,            # largest k swept (at most the number of schema points - 1)
        "compare_pam": False,   # also sweep with method "pam", for comparison (the k is still the main method's)
        "knee_S": 1.0,          # kneedle's sensitivity S (larger: a more pronounced knee is needed)
    },
    "shared": ["kmedoids_method", "kmedoids_init", "kmedoids_max_iter", "kmedoids_random_state", "k_min"],
    "versions": ["scipy", "scikit-learn", "scikit-learn-extra", "kneed"],
}

ELBOW_COLUMNS = ["k", "inertia", "method", "chosen", "chosen_by"]


def feature_matrix(points: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    """(finite-row mask, raw feature matrix); the paper's script drops rows with NaN/inf the same way."""
    X = points.reindex(columns=CLUSTER_FEATURES).apply(pd.to_numeric, errors="coerce").to_numpy(float)
    return np.isfinite(X).all(axis=1), X


def sweep(Xs: np.ndarray, ks, method: str, init: str, max_iter: int, random_state: int) -> list[float]:
    from sklearn_extra.cluster import KMedoids
    out = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)  # sklearn deprecation noise from inside sklearn_extra
        for k in ks:
            km = KMedoids(n_clusters=int(k), metric="euclidean", method=method, init=init,
                          max_iter=int(max_iter), random_state=int(random_state)).fit(Xs)
            out.append(float(km.inertia_))
    return out


def run(tables, params):
    p = params
    points = tables["schema_points"]
    finite, X = feature_matrix(points)
    ids = points["trial_id"].astype(str).to_numpy() if "trial_id" in points else np.arange(len(points)).astype(str)
    bad_cols = [[c for c, ok in zip(CLUSTER_FEATURES, np.isfinite(row)) if not ok] for row in X[~finite]]
    exclusions = pd.DataFrame({
        "trial_id": ids[~finite], "stage": "", "rule": "non_finite_features", "file": "",
        "value": [",".join(c) for c in bad_cols], "threshold": "",
        "reason": "clustering feature is NaN or infinite (dropped, as the paper's clustering script does)",
    })
    X = X[finite]

    # k-medoids needs more points than clusters: fewer than k_min + 1 points can give no library worth the name, and
    # one built from them must not replace a good one, so the stage fails (nothing downstream is rebuilt).
    ks = list(range(int(p["k_min"]), min(int(p["k_max"]), len(X) - 1) + 1))
    if len(ks) == 0:
        raise ValueError(f"the elbow sweep (k = {int(p['k_min'])}..{int(p['k_max'])}) needs at least "
                         f"{int(p['k_min']) + 1} clusterable schema points; there are {len(X)} "
                         f"(of {len(points)} schema points); record or accept more trials, or lower "
                         f"cluster_sweep.k_min")
    from sklearn.preprocessing import StandardScaler  # imported here: every acqlib command imports every stage
    Xs = StandardScaler().fit_transform(X)

    methods = [p["kmedoids_method"]] + (["pam"] if p["compare_pam"] and p["kmedoids_method"] != "pam" else [])
    frames = []
    for m in methods:
        inertia = sweep(Xs, ks, m, p["kmedoids_init"], p["kmedoids_max_iter"], p["kmedoids_random_state"])
        frames.append(pd.DataFrame({"k": ks, "inertia": inertia,
                                    "method": m}))
    elbow = pd.concat(frames, ignore_index=True)

    main = elbow[elbow["method"] == p["kmedoids_method"]]
    knee = None
    if len(main) >= 3:
        from kneed import KneeLocator
        knee = KneeLocator(main["k"].to_numpy(), main["inertia"].to_numpy(), curve="convex", direction="decreasing",
                           interp_method="interp1d", S=float(p["knee_S"])).knee
    # Without a detectable knee (flat or too short a curve) fall back to the smallest k, and say so.
    chosen_k, chosen_by = (int(knee), "kneedle") if knee is not None else (int(main["k"].iloc[0]), "fallback_k_min")
    elbow["chosen"] = (elbow["method"] == p["kmedoids_method"]) & (elbow["k"] == chosen_k)
    elbow["chosen_by"] = np.where(elbow["chosen"], chosen_by, "")
    elbow["k"] = elbow["k"].astype(int)
    return {"elbow": elbow[ELBOW_COLUMNS], "exclusions": exclusions}
