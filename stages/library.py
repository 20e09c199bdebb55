"""The action library: three baseline skewers plus the medoids, as a table and as robot / paper files.

Outputs
- `actions`: one row per action (VS, TV, TA, then A0..A{k-1}) with all 26 schema columns in original units and the
  three thresholds the schema lacks (approach torque, extraction force / torque). This is what the simulator runs.
- library/action_library.csv: the medoid actions in the paper's medoid-file format (kmedoids_centers_k_11.csv).
- library/acquisition_library.yaml: ada_feeding's acquisition_library.yaml (AcquisitionSchema fields, quaternions
  scalar first [w, x, y, z]), baselines first.

Profiles: "robot" (the default, what a robot should load) applies the authors' adjustments before their robot runs
(in-food rotations <= 3 deg zeroed, grasp torque 1.0, other torques 4.0, extraction force 50 N, optionally a fixed
pre_offset), so every field is a finite number; the paper's medoid grasp torques (0.004-0.019 N*m) would trip on F/T
sensor noise. "paper" exports the medoids unchanged and leaves the thresholds the schema does not define as .nan (no
threshold). The adjustments touch the medoids only: the baselines already are robot actions. Every number in the YAML
is written with YAML_DIGITS significant digits.
"""
from __future__ import annotations

import io
import math

import numpy as np
import pandas as pd
import yaml
from scipy.spatial.transform import Rotation

from stages.common.schema import (
    APPROACH_ROTATION, CLUSTER_FEATURES, EXTRACTION_ANGULAR, EXTRACTION_LINEAR, GRASP_ANGULAR, GRASP_LINEAR,
    INITIAL_ROTATION, INITIAL_TRANSLATION, SCHEMA_COLUMNS, TARGET_OFFSET, approach_angle,
)

CSV_PATH = "library/action_library.csv"
YAML_PATH = "library/acquisition_library.yaml"

STAGE = {
    "name": "library",
    "inputs": ["medoids"],
    "outputs": ["actions"],
    "files": [CSV_PATH, YAML_PATH],
    "params": {
        "profile": "robot",                    # "robot" | "paper"
        "utensil": "fork",
        # The robot file's baseline approach force for VS and TV; the paper's text says 15 N.
        "baseline_vertical_pre_force": 20.0,
        "baseline_tilted_pre_force": 15.0,     # TA, the same in the robot file and the paper
        # Robot-profile adjustments (the authors' changes before running the medoids on the robot).
        "robot_pre_offset": None,              # e.g. [0, 0, -0.03] as in their first robot library; None = keep
    },
    "per_trial": False,
    "choices": {"profile": ["robot", "paper"], "utensil": ["fork", "spoon"]},
    "shared": ["robot_min_rotation_deg", "robot_grasp_torque", "robot_torque", "robot_ext_force"],
    "versions": ["scipy", "pyyaml"],
}
YAML_DIGITS = 7  # significant digits, the robot file's own precision (its quaternions: 0.7071068)

EXTRA_THRESHOLDS = ["Pre_Grasp_Torque_Threshold", "Extraction_Force_Threshold", "Extraction_Torque_Threshold"]
# cluster_size: how many demonstrations the medoid stands for (NaN for baselines); coverage_by_k drops small ones first.
ACTION_COLUMNS = ["action", "kind", "source_trial_id", "utensil", "cluster_size"] + SCHEMA_COLUMNS + EXTRA_THRESHOLDS

# The three baseline skewers as in ada_feeding's acquisition_library.yaml (quaternions w, x, y, z).
# Their thresholds (grasp force 15 N, grasp torque 4, approach / extraction torque 4, extraction force 50) are the
# robot file's.
BASELINES = [
    {"action": "VS", "name": "vertical skewer", "pre_pos": [0.0, 0.0, 1.0],
     "pre_quat": [0.0, 0.7071068, -0.7071068, 0.0], "vertical": True},
    {"action": "TV", "name": "tines vertical", "pre_pos": [0.0, 0.0, 1.0],
     "pre_quat": [-0.174941, 0.6851245, 0.6851245, -0.174941], "vertical": True},
    {"action": "TA", "name": "tilted angle", "pre_pos": [-0.4949747468305832, 0.0, 0.6363961030678928],
     "pre_quat": [0.1379497, 0.6935199, 0.6935199, 0.1379497], "vertical": False},
]
BASELINE_GRASP_FORCE = 15.0
BASELINE_GRASP_TORQUE = 4.0
BASELINE_EXT_LINEAR = [0.0, 0.0, 0.08]
BASELINE_EXT_DURATION = 1.0
ROBOT_FILE_PRE_TORQUE = 4.0
ROBOT_FILE_EXT_FORCE = 50.0
ROBOT_FILE_EXT_TORQUE = 4.0

YAML_FIELDS = ["pre_pos", "pre_quat", "pre_offset", "pre_force", "pre_torque", "grasp_linear", "grasp_angular",
               "grasp_duration", "grasp_force", "grasp_torque", "ext_linear", "ext_angular", "ext_duration",
               "ext_force", "ext_torque"]


def quat_wxyz(euler_xyz) -> np.ndarray:
    """(N, 4) scalar-first quaternions of schema (intrinsic XYZ Euler) rotations, canonical sign (w >= 0)."""
    q = Rotation.from_euler("XYZ", np.atleast_2d(euler_xyz)).as_quat(canonical=True)  # x, y, z, w
    return q[:, [3, 0, 1, 2]]


def euler_from_wxyz(q_wxyz) -> np.ndarray:
    q = np.atleast_2d(np.asarray(q_wxyz, dtype=float))
    return Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_euler("XYZ")


def baseline_rows(p) -> pd.DataFrame:
    rows = []
    for b in BASELINES:
        r = dict.fromkeys(SCHEMA_COLUMNS, 0.0)
        r.update(zip(INITIAL_TRANSLATION, b["pre_pos"]))
        r.update(zip(INITIAL_ROTATION, euler_from_wxyz(b["pre_quat"])[0]))
        r[APPROACH_ROTATION[2]] = approach_angle(b["pre_pos"])
        r["Pre_Grasp_Force_Threshold"] = float(p["baseline_vertical_pre_force"] if b["vertical"]
                                               else p["baseline_tilted_pre_force"])
        r["Grasp_Force_Threshold"] = BASELINE_GRASP_FORCE
        r["Grasp_Torque_Threshold"] = BASELINE_GRASP_TORQUE
        r.update(zip(EXTRACTION_LINEAR, BASELINE_EXT_LINEAR))
        r["Extraction_Duration"] = BASELINE_EXT_DURATION
        rows.append({"action": b["action"], "kind": "baseline", "source_trial_id": "", **r})
    return pd.DataFrame(rows)


def medoid_rows(medoids: pd.DataFrame) -> pd.DataFrame:
    m = medoids.sort_values("action_id", kind="stable").reset_index(drop=True)
    out = m[SCHEMA_COLUMNS].astype(float).copy()
    out.insert(0, "action", [f"A{int(a)}" for a in m["action_id"]])
    out.insert(1, "kind", "medoid")
    out.insert(2, "source_trial_id", m["source_trial_id"].astype(str) if "source_trial_id" in m else "")
    out["cluster_size"] = m["size"].astype(float) if "size" in m else np.nan
    return out


def apply_profile(actions: pd.DataFrame, p) -> pd.DataFrame:
    a = actions.copy()
    if p["profile"] == "paper":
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
    if p["robot_pre_offset"] is not None:
        a.loc[med, TARGET_OFFSET] = np.asarray(p["robot_pre_offset"], dtype=float)[None, :].repeat(med.sum(), 0)
    return a


def _num(x: float) -> float:
    x = float(x)
    return float(f"{x:.{YAML_DIGITS}g}") + 0.0 if math.isfinite(x) else float("nan")  # + 0.0: no -0.0


def yaml_action(r) -> dict:
    vec = lambda cols: [_num(r[c]) for c in cols]  # noqa: E731
    # Baselines keep the robot file's quaternion verbatim (sign and digits); medoids get theirs from the Euler angles.
    file_quat = {b["action"]: b["pre_quat"] for b in BASELINES}.get(r["action"]) if r["kind"] == "baseline" else None
    return {
        "pre_pos": vec(INITIAL_TRANSLATION),
        "pre_quat": list(file_quat) if file_quat else [_num(v) for v in quat_wxyz(vec(INITIAL_ROTATION))[0]],
        "pre_offset": vec(TARGET_OFFSET),
        "pre_force": _num(r["Pre_Grasp_Force_Threshold"]),
        "pre_torque": _num(r["Pre_Grasp_Torque_Threshold"]),
        "grasp_linear": vec(GRASP_LINEAR),
        "grasp_angular": vec(GRASP_ANGULAR),
        "grasp_duration": _num(r["Grasp_Duration"]),
        "grasp_force": _num(r["Grasp_Force_Threshold"]),
        "grasp_torque": _num(r["Grasp_Torque_Threshold"]),
        "ext_linear": vec(EXTRACTION_LINEAR),
        "ext_angular": vec(EXTRACTION_ANGULAR),
        "ext_duration": _num(r["Extraction_Duration"]),
        "ext_force": _num(r["Extraction_Force_Threshold"]),
        "ext_torque": _num(r["Extraction_Torque_Threshold"]),
    }


def yaml_text(actions: pd.DataFrame, medoids: pd.DataFrame, p) -> str:
    k = len(medoids)
    method = str(medoids["method"].iloc[0]) if k and "method" in medoids else "?"
    names = {b["action"]: b["name"] for b in BASELINES}
    header = [
        "# acqlib action library for ada_feeding (AcquisitionSchema fields)",
        f"# profile: {p['profile']}",
        f"# source: {k} k-medoids medoids (method {method}, k={k}) of the schema points, after 3 baseline skewers",
        f"# medoid trials: {', '.join(str(s) for s in medoids.get('source_trial_id', [])) or '-'}",
        "# units: pre_pos m (utensil start in the food frame), pre_quat unit quaternion W, X, Y, Z (scalar first, "
        "matching Eigen; food frame), pre_offset m (target offset from the food origin),",
        "#   pre_force / grasp_force / ext_force N, pre_torque / grasp_torque / ext_torque N*m (F/T thresholds that "
        "end the phase), grasp_linear / ext_linear m/s (approach frame),",
        "#   grasp_angular / ext_angular rad/s (utensil frame), grasp_duration / ext_duration s",
        f"# numbers: {YAML_DIGITS} significant digits",
        f"# VS/TV pre_force: {float(p['baseline_vertical_pre_force']):g} N (ada_feeding robot file: 20 N; "
        f"paper text: 15 N); TA pre_force: {float(p['baseline_tilted_pre_force']):g} N",
    ]
    if p["profile"] == "paper":
        header.append("# Medoids unchanged; .nan = threshold the schema does not define (pre_torque, ext_force, "
                      "ext_torque): no threshold")
    else:
        off = "kept" if p["robot_pre_offset"] is None else f"fixed to {list(map(float, p['robot_pre_offset']))}"
        header.append(
            f"# Robot adjustments on the medoids: in-food rotations <= {float(p['robot_min_rotation_deg']):g} deg "
            f"zeroed, grasp_torque {float(p['robot_grasp_torque']):g}, pre/ext_torque {float(p['robot_torque']):g}, "
            f"ext_force {float(p['robot_ext_force']):g} N, pre_offset {off}")
    lines = header + ["actions:"]
    for _, r in actions.iterrows():
        what = (f"baseline {names[r['action']]}" if r["kind"] == "baseline"
                else f"medoid of {r['source_trial_id']}")
        lines.append(f"  # {r['action']}: {what}")
        body = yaml.safe_dump(yaml_action(r), sort_keys=False, default_flow_style=None, width=10_000).splitlines()
        lines += [("  - " if i == 0 else "    ") + s for i, s in enumerate(body)]
    return "\n".join(lines) + "\n"


def csv_text(actions: pd.DataFrame) -> str:
    """The paper's medoid file layout: unnamed index, float Cluster ID, the 23 features."""
    med = actions[actions["kind"] == "medoid"].reset_index(drop=True)
    out = pd.DataFrame({"Cluster ID": np.arange(len(med), dtype=float)})
    out[CLUSTER_FEATURES] = med[CLUSTER_FEATURES].to_numpy(float)
    buf = io.StringIO()
    out.to_csv(buf, lineterminator="\n")
    return buf.getvalue()


def run(tables, params):
    p = params
    if p["profile"] not in ("paper", "robot"):
        raise ValueError(f"unknown library profile {p['profile']!r} (use 'paper' or 'robot')")
    medoids = tables["medoids"]
    actions = pd.concat([baseline_rows(p), medoid_rows(medoids)], ignore_index=True)
    actions["utensil"] = p["utensil"]
    actions = apply_profile(actions, p)[ACTION_COLUMNS]
    files = {CSV_PATH: csv_text(actions).encode(), YAML_PATH: yaml_text(actions, medoids, p).encode()}
    return {"actions": actions, "files": files}
