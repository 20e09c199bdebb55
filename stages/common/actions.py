"""Actions as the library exports them: the action-table columns, the baseline skewers, the authors' robot profile and
the ada_feeding YAML fields. Shared by every stage that builds or exports actions (library, templates).
"""
from __future__ import annotations

import math

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation

from stages.common.schema import (
    EXTRACTION_ANGULAR, EXTRACTION_LINEAR, GRASP_ANGULAR, GRASP_LINEAR, INITIAL_ROTATION, INITIAL_TRANSLATION,
    SCHEMA_COLUMNS, TARGET_OFFSET, TWISTS, retimed,
)
from stages.common.sim.settings import ROBOT_FIELDS

# The authors' robot adjustments, as shared values (stages/__init__.py SHARED) a stage lists in STAGE["shared"];
# declared with the simulator's settings, which apply the same profile.
ROBOT_SHARED = list(ROBOT_FIELDS)

YAML_DIGITS = 7  # significant digits, the robot file's own precision (its quaternions: 0.7071068)

EXTRA_THRESHOLDS = ["Pre_Grasp_Torque_Threshold", "Extraction_Force_Threshold", "Extraction_Torque_Threshold"]
# cluster_size: how many demonstrations the medoid stands for (NaN for baselines); coverage_by_k drops small ones first.
ACTION_COLUMNS = ["action", "kind", "source_trial_id", "utensil", "cluster_size"] + SCHEMA_COLUMNS + EXTRA_THRESHOLDS

# The three baseline skewers as in ada_feeding's acquisition_library.yaml (quaternions w, x, y, z), with its
# pre_offsets (the target below the food frame's origin, which the robot puts at the mask's mean depth).
# Their thresholds (grasp force 15 N, grasp torque 4, approach / extraction torque 4, extraction force 50) are the
# robot file's.
BASELINES = [
    {"action": "VS", "name": "vertical skewer", "pre_pos": [0.0, 0.0, 1.0],
     "pre_quat": [0.0, 0.7071068, -0.7071068, 0.0], "pre_offset": [0.0, 0.0, -0.025], "vertical": True},
    {"action": "TV", "name": "tines vertical", "pre_pos": [0.0, 0.0, 1.0],
     "pre_quat": [-0.174941, 0.6851245, 0.6851245, -0.174941], "pre_offset": [0.0, 0.0, -0.04], "vertical": True},
    {"action": "TA", "name": "tilted angle", "pre_pos": [-0.4949747468305832, 0.0, 0.6363961030678928],
     "pre_quat": [0.1379497, 0.6935199, 0.6935199, 0.1379497], "pre_offset": [-0.01, 0.0, -0.025],
     "vertical": False},
]
BASELINE_GRASP_FORCE = 15.0
BASELINE_GRASP_TORQUE = 4.0
BASELINE_EXT_LINEAR = [0.0, 0.0, 0.08]
BASELINE_EXT_DURATION = 1.0
ROBOT_FILE_PRE_TORQUE = 4.0
ROBOT_FILE_EXT_FORCE = 50.0
ROBOT_FILE_EXT_TORQUE = 4.0



def quat_wxyz(euler_xyz) -> np.ndarray:
    """(N, 4) scalar-first quaternions of schema (intrinsic XYZ Euler) rotations, canonical sign (w >= 0)."""
    q = Rotation.from_euler("XYZ", np.atleast_2d(euler_xyz)).as_quat(canonical=True)  # x, y, z, w
    return q[:, [3, 0, 1, 2]]


def euler_from_wxyz(q_wxyz) -> np.ndarray:
    q = np.atleast_2d(np.asarray(q_wxyz, dtype=float))
    return Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_euler("XYZ")


def apply_profile(actions: pd.DataFrame, p) -> pd.DataFrame:
    a = actions.copy()
    if p["export_profile"] == "paper":
        for c in EXTRA_THRESHOLDS:
            a[c] = np.nan
        return a
    med = (a["kind"] == "medoid").to_numpy()
    # The robot file's thresholds for every action; the baselines keep their own grasp torque (4.0).
    a["Pre_Grasp_Torque_Threshold"] = ROBOT_FILE_PRE_TORQUE
    a["Extraction_Force_Threshold"] = ROBOT_FILE_EXT_FORCE
    a["Extraction_Torque_Threshold"] = ROBOT_FILE_EXT_TORQUE
    a.loc[med, "Pre_Grasp_Torque_Threshold"] = float(p["robot_torque"])
    a.loc[med, "Extraction_Torque_Threshold"] = float(p["robot_torque"])
    a.loc[med, "Extraction_Force_Threshold"] = float(p["robot_ext_force"])
    a.loc[med, "Grasp_Torque_Threshold"] = float(p["robot_grasp_torque"])
    # Tiny in-food rotations cost the robot planning time for negligible motion (paper Sec. 4.2.3).
    w = a.loc[med, GRASP_ANGULAR].to_numpy(float)
    total_deg = np.degrees(np.abs(w) * a.loc[med, "Grasp_Duration"].to_numpy(float)[:, None])
    a.loc[med, GRASP_ANGULAR] = np.where(total_deg <= float(p["robot_min_rotation_deg"]), 0.0, w)
    # every rotating twist at the robot's angular speed, the same motion (the authors' robot library)
    for lin, ang, dur in TWISTS:
        L, W, D = retimed(a.loc[med, lin].to_numpy(float), a.loc[med, ang].to_numpy(float),
                          a.loc[med, dur].to_numpy(float), float(p["robot_angular_speed"]))
        a.loc[med, lin], a.loc[med, ang], a.loc[med, dur] = L, W, D
    # the robot library's pre_offset for every medoid (a demonstration's offset is relative to its own frame on the
    # plate; the robot's frame sits at the mask's mean depth): z below the frame, and horizontally `back` toward the
    # side the approach starts from (along pre_pos's horizontal direction); None keeps the demonstrated offsets
    if p.get("robot_pre_offset_z") is not None:
        d = a.loc[med, INITIAL_TRANSLATION[:2]].to_numpy(float)
        n = np.linalg.norm(d, axis=1, keepdims=True)
        unit = np.divide(d, n, out=np.zeros_like(d), where=n > 0)
        a.loc[med, TARGET_OFFSET[:2]] = unit * float(p["robot_pre_offset_back"])
        a.loc[med, TARGET_OFFSET[2]] = float(p["robot_pre_offset_z"])
    return a


def num(x: float) -> float:
    x = float(x)
    return float(f"{x:.{YAML_DIGITS}g}") + 0.0 if math.isfinite(x) else float("nan")  # + 0.0: no -0.0


def yaml_action(r) -> dict:
    vec = lambda cols: [num(r[c]) for c in cols]  # noqa: E731
    # Baselines keep the robot file's quaternion verbatim (sign and digits); medoids get theirs from the Euler angles.
    file_quat = {b["action"]: b["pre_quat"] for b in BASELINES}.get(r["action"]) if r["kind"] == "baseline" else None
    return {
        "pre_pos": vec(INITIAL_TRANSLATION),
        "pre_quat": list(file_quat) if file_quat else [num(v) for v in quat_wxyz(vec(INITIAL_ROTATION))[0]],
        "pre_offset": vec(TARGET_OFFSET),
        "pre_force": num(r["Pre_Grasp_Force_Threshold"]),
        "pre_torque": num(r["Pre_Grasp_Torque_Threshold"]),
        "grasp_linear": vec(GRASP_LINEAR),
        "grasp_angular": vec(GRASP_ANGULAR),
        "grasp_duration": num(r["Grasp_Duration"]),
        "grasp_force": num(r["Grasp_Force_Threshold"]),
        "grasp_torque": num(r["Grasp_Torque_Threshold"]),
        "ext_linear": vec(EXTRACTION_LINEAR),
        "ext_angular": vec(EXTRACTION_ANGULAR),
        "ext_duration": num(r["Extraction_Duration"]),
        "ext_force": num(r["Extraction_Force_Threshold"]),
        "ext_torque": num(r["Extraction_Torque_Threshold"]),
    }
