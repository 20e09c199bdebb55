"""The action library: three baseline skewers plus the medoids, as a table and as robot / paper files.

Outputs
- `actions`: one row per action (VS, TV, TA, then A0..A{k-1}) with all 26 schema columns in original units and the
  three thresholds the schema lacks (approach torque, extraction force / torque). This is what the simulator runs.
- library/action_library.csv: the medoid actions in the paper's medoid-file format (kmedoids_centers_k_11.csv).
- library/acquisition_library.yaml: ada_feeding's acquisition_library.yaml (AcquisitionSchema fields, quaternions
  scalar first [w, x, y, z]), baselines first.

Profiles: "robot" (the default, what a robot should load) applies the authors' adjustments before their robot runs
(in-food rotations <= 3 deg zeroed, grasp torque 1.0, other torques 4.0, extraction force 50 N, pre_offset
(0, 0, -0.03): their first robot library, ada_feeding's full_acquisition_library.yaml.orig; their modified library's
0.3 rad/s twists and offsets are the settings robot_angular_speed, robot_pre_offset_z and robot_pre_offset_back), so every field is a finite number; the paper's medoid grasp torques (0.004-0.019 N*m) would trip on F/T
sensor noise. "paper" exports the medoids unchanged and leaves the thresholds the schema does not define as .nan (no
threshold). The adjustments touch the medoids only: the baselines already are robot actions. Every number in the YAML
is written with YAML_DIGITS significant digits.
"""
from __future__ import annotations

import io

import numpy as np
import pandas as pd
import yaml

from stages.common.actions import (  # noqa: F401 - also library.ACTION_COLUMNS, .quat_wxyz & co. for its users
    ACTION_COLUMNS, BASELINE_EXT_DURATION, BASELINE_EXT_LINEAR, BASELINE_GRASP_FORCE, BASELINE_GRASP_TORQUE, BASELINES,
    EXTRA_THRESHOLDS, ROBOT_SHARED, YAML_DIGITS, apply_profile, euler_from_wxyz, num, quat_wxyz, yaml_action,
)
from stages.common.schema import (
    APPROACH_ROTATION, CLUSTER_FEATURES, EXTRACTION_LINEAR, INITIAL_ROTATION, INITIAL_TRANSLATION, SCHEMA_COLUMNS,
    TARGET_OFFSET, approach_angle,
)

CSV_PATH = "library/action_library.csv"
YAML_PATH = "library/acquisition_library.yaml"

STAGE = {
    "name": "library",
    "inputs": ["medoids"],
    "outputs": ["actions"],
    "files": [CSV_PATH, YAML_PATH],
    "params": {
        # The robot file's baseline approach force for VS and TV; the paper's text says 15 N.
        "baseline_vertical_pre_force": 20.0,
        "baseline_tilted_pre_force": 15.0,     # TA, the same in the robot file and the paper
        # Robot-profile adjustment: every medoid's pre_offset as in the authors' robot library, z below the food
        # frame's origin (the robot's frame sits at the mask's mean depth, a demonstration's on the plate) and,
        # horizontally, `robot_pre_offset_back` toward the side the approach starts from. Their first library
        # (ada_feeding_action_select/config/full_acquisition_library.yaml.orig, the paper's medoids unchanged): z -0.03,
        # back 0; their modified one (the same file without .orig): z -0.02, back 0.01 (with
        # shared.robot_angular_speed=0.3). None keeps the demonstrated offsets.
        "robot_pre_offset_z": -0.03,
        # m of the medoids' pre_offset horizontally toward the side the approach starts from (0.01 in the later file)
        "robot_pre_offset_back": 0.0,
    },
    "shared": ROBOT_SHARED + ["export_profile", "utensil"],
    "versions": ["scipy", "pyyaml"],
}


def _twists(speed: float) -> str:
    return f"twists run at {speed:g} rad/s (the same motion)" if speed > 0 else "twists as demonstrated"


def baseline_rows(p) -> pd.DataFrame:
    rows = []
    for b in BASELINES:
        r = dict.fromkeys(SCHEMA_COLUMNS, 0.0)
        r.update(zip(INITIAL_TRANSLATION, b["pre_pos"]))
        r.update(zip(INITIAL_ROTATION, euler_from_wxyz(b["pre_quat"])[0]))
        r.update(zip(TARGET_OFFSET, b["pre_offset"]))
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


def yaml_text(actions: pd.DataFrame, medoids: pd.DataFrame, p) -> str:
    k = len(medoids)
    method = str(medoids["method"].iloc[0]) if k and "method" in medoids else "?"
    names = {b["action"]: b["name"] for b in BASELINES}
    header = [
        "# acqlib action library for ada_feeding (AcquisitionSchema fields)",
        f"# profile: {p['export_profile']}",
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
    if p["export_profile"] == "paper":
        header.append("# Medoids unchanged; .nan = threshold the schema does not define (pre_torque, ext_force, "
                      "ext_torque): no threshold")
    else:
        z = p["robot_pre_offset_z"]
        off = "kept" if z is None else (f"z {float(z):g} m, {float(p['robot_pre_offset_back']):g} m toward the "
                                        "approach's start")
        header.append(
            f"# Robot adjustments on the medoids: in-food rotations <= {float(p['robot_min_rotation_deg']):g} deg "
            f"zeroed, {_twists(float(p['robot_angular_speed']))}, grasp_torque "
            f"{float(p['robot_grasp_torque']):g}, pre/ext_torque {float(p['robot_torque']):g}, "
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
    if p["export_profile"] not in ("paper", "robot"):
        raise ValueError(f"unknown library profile {p['export_profile']!r} (use 'paper' or 'robot')")
    medoids = tables["medoids"]
    if medoids.empty:   # a baselines-only "robot-ready" file must never be written (over a good one or at all)
        raise ValueError("no medoids to build the library from (0 clusters); the library needs at least one")
    actions = pd.concat([baseline_rows(p), medoid_rows(medoids)], ignore_index=True)
    actions["utensil"] = p["utensil"]
    actions = apply_profile(actions, p)[ACTION_COLUMNS]
    files = {CSV_PATH: csv_text(actions).encode(), YAML_PATH: yaml_text(actions, medoids, p).encode()}
    return {"actions": actions, "files": files}
