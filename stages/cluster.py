"""k-medoids at the chosen k: the library's actions are actual demonstrations (the medoids), in original units.

Same features, scaling and estimator as cluster_sweep. Action ids follow the medoids' row order in
schema_points, so they do not depend on scikit-learn-extra's cluster numbering.
"""
from __future__ import annotations

import warnings

import numpy as np
import pandas as pd

from stages.common.schema import CLUSTER_FEATURES, SCHEMA_COLUMNS

STAGE = {
    "name": "cluster",
    "inputs": ["schema_points", "elbow"],
    "outputs": ["medoids", "assignments"],
    "params": {
        "k": None,  # None = the elbow's chosen k
    },
    "shared": ["kmedoids_method", "kmedoids_init", "kmedoids_max_iter", "kmedoids_random_state"],
    "ranges": {"k": [1, None]},
    "versions": ["scikit-learn", "scikit-learn-extra"],
}

MEDOID_COLUMNS = (["action_id"] + SCHEMA_COLUMNS
                  + ["source_trial_id", "source_row", "size", "foods", "inertia", "total_inertia", "k", "method"])
ASSIGNMENT_COLUMNS = ["trial_id", "action_id", "distance"]


def run(tables, params):
    p = params
    points = tables["schema_points"].reset_index(drop=True)
    elbow = tables["elbow"]
    k = p["k"]
    if k is None:
        chosen = elbow[elbow["chosen"].astype(bool)]
        if chosen.empty:
            raise ValueError(f"the elbow table chooses no k ({len(elbow)} rows); --set cluster.k=N chooses one")
        k = int(chosen["k"].iloc[0])
    k = int(k)

    # Rows with non-finite features were dropped (and reported) by cluster_sweep; drop the same ones here.
    X = points.reindex(columns=CLUSTER_FEATURES).apply(pd.to_numeric, errors="coerce").to_numpy(float)
    rows = np.flatnonzero(np.isfinite(X).all(axis=1))
    if not 1 <= k < len(rows):   # an empty library must never replace a good one
        raise ValueError(f"k = {k} needs more than {k} clusterable schema points; there are {len(rows)}")
    from sklearn.preprocessing import StandardScaler  # imported here: every acqlib command imports every stage
    from sklearn_extra.cluster import KMedoids
    Xs = StandardScaler().fit_transform(X[rows])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)
        km = KMedoids(n_clusters=k, metric="euclidean", method=p["kmedoids_method"], init=p["kmedoids_init"],
                      max_iter=int(p["kmedoids_max_iter"]), random_state=int(p["kmedoids_random_state"])).fit(Xs)

    # Stable action ids: rank of each medoid's row in schema_points.
    order = np.argsort(rows[km.medoid_indices_], kind="stable")
    medoid_pos = km.medoid_indices_[order]            # positions within the clustered rows
    dist = np.linalg.norm(Xs[:, None, :] - Xs[medoid_pos][None, :, :], axis=2)
    action = dist.argmin(axis=1)
    distance = dist[np.arange(len(rows)), action]

    trial_ids = points["trial_id"].astype(str).to_numpy()
    foods = points["Food"].astype(str).to_numpy()[rows] if "Food" in points else np.full(len(rows), "")
    members = pd.DataFrame({"action_id": action, "food": foods, "distance": distance})
    sizes = np.bincount(action, minlength=k)
    inertia = np.bincount(action, weights=distance, minlength=k)
    counts = members.groupby(["action_id", "food"]).size()
    food_str = [",".join(f"{f}:{n}" for f, n in sorted(counts.loc[a].items())) if a in counts.index.get_level_values(0)
                else "" for a in range(k)]

    src = rows[medoid_pos]
    medoids = points.loc[src, SCHEMA_COLUMNS].astype(float).reset_index(drop=True)
    medoids.insert(0, "action_id", np.arange(k))
    medoids["source_trial_id"] = trial_ids[src]
    medoids["source_row"] = src.astype(int)
    medoids["size"] = sizes.astype(int)
    medoids["foods"] = food_str
    medoids["inertia"] = inertia            # within-cluster sum of distances (standardised units)
    medoids["total_inertia"] = float(distance.sum())
    medoids["k"] = k
    medoids["method"] = p["kmedoids_method"]

    assignments = pd.DataFrame({"trial_id": trial_ids[rows], "action_id": action.astype(int), "distance": distance})
    return {"medoids": medoids[MEDOID_COLUMNS], "assignments": assignments}
