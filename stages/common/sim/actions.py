"""An `actions` table in the library stage's contract, for tests and benchmarks: baselines VS, TV, TA, then medoids.

Baselines follow ../shared/docs/action-library.md. Their pre_pos is a direction; it is scaled so the start lies
BASELINE_START_DISTANCE from the food origin, like the medoids (about 0.1 m). pre_force is the robot file's 20 N
for VS and TV (the paper's text says 15 N) and 15 N for TA. The target offset is 0 for every action: the target
is the food origin, the plate floor under the piece's centre, so a skewer goes through the piece until the force
threshold stops it (the robot's (0, 0, -0.03) offset was relative to a food origin on top of the food).
"""
from __future__ import annotations

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation

from stages.common import schema

BASELINE_START_DISTANCE = 0.1
EXTRA_THRESHOLDS = ["Pre_Grasp_Torque_Threshold", "Extraction_Force_Threshold", "Extraction_Torque_Threshold"]
ACTION_COLUMNS = ["action", "kind", "source_trial_id", "utensil"] + schema.SCHEMA_COLUMNS + EXTRA_THRESHOLDS

BASELINES = {  # pre_pos (direction), pre_quat (w, x, y, z), pre_force
    "VS": ([0.0, 0.0, 1.0], [0.0, 0.7071068, -0.7071068, 0.0], 20.0),
    "TV": ([0.0, 0.0, 1.0], [-0.174941, 0.6851245, 0.6851245, -0.174941], 20.0),
    "TA": ([-0.4949747, 0.0, 0.6363961], [0.1379497, 0.6935199, 0.6935199, 0.1379497], 15.0),
}


def baseline_rows(utensil: str = "fork") -> list[dict]:
    rows = []
    for name, (pos, quat, force) in BASELINES.items():
        pos = np.asarray(pos) / np.linalg.norm(pos) * BASELINE_START_DISTANCE
        rot = Rotation.from_quat([quat[1], quat[2], quat[3], quat[0]]).as_euler("XYZ")
        r = {c: 0.0 for c in schema.SCHEMA_COLUMNS}
        r.update(dict(zip(schema.INITIAL_TRANSLATION, pos)), **dict(zip(schema.INITIAL_ROTATION, rot)))
        r["Pre_Grasp_Force_Threshold"] = force
        r.update(dict(zip(schema.APPROACH_ROTATION, [0.0, 0.0, schema.approach_angle(pos)])))
        r["Extraction_Out_Of_Food_Twist_Linear_Z"] = 0.08
        r["Extraction_Duration"] = 1.0
        r["Grasp_Force_Threshold"] = np.nan
        r["Grasp_Torque_Threshold"] = np.nan
        rows.append({"action": name, "kind": "baseline", "source_trial_id": "", "utensil": utensil, **r,
                     **{c: np.nan for c in EXTRA_THRESHOLDS}})
    return rows


def actions_table(medoids: pd.DataFrame, utensil: str = "fork", sizes=None) -> pd.DataFrame:
    """Baselines plus one row per medoid (the paper's medoid file: no target offset, no approach rotation).

    sizes: optional cluster sizes per medoid, written as an extra "cluster_size" column (NaN for baselines).
    """
    rows = baseline_rows(utensil)
    for i, (_, m) in enumerate(medoids.reset_index(drop=True).iterrows()):
        r = {c: float(m[c]) if c in m.index else np.nan for c in schema.SCHEMA_COLUMNS}
        for c in schema.TARGET_OFFSET:
            r[c] = 0.0 if not np.isfinite(r[c]) else r[c]
        init = [r[c] for c in schema.INITIAL_TRANSLATION]
        r.update(dict(zip(schema.APPROACH_ROTATION, [0.0, 0.0, schema.approach_angle(init)])))
        rows.append({"action": f"A{i}", "kind": "medoid", "source_trial_id": str(m.get("trial_id", "")),
                     "utensil": utensil, **r, **{c: np.nan for c in EXTRA_THRESHOLDS}})
    df = pd.DataFrame(rows, columns=ACTION_COLUMNS)
    if sizes is not None:
        df["cluster_size"] = [np.nan] * len(BASELINES) + [float(s) for s in sizes]
    return df


def cluster_sizes(points: pd.DataFrame, medoids: pd.DataFrame) -> np.ndarray:
    """How many schema points are nearest to each medoid (standardised clustering features, Euclidean)."""
    X = points[schema.CLUSTER_FEATURES].to_numpy(float)
    mu, sd = X.mean(axis=0), X.std(axis=0)
    M = (medoids[schema.CLUSTER_FEATURES].to_numpy(float) - mu) / sd
    d = np.linalg.norm(((X - mu) / sd)[:, None, :] - M[None], axis=2)
    return np.bincount(d.argmin(axis=1), minlength=len(M))
