"""Fit schema: one trial's segments, smoothed poses, wrenches and food frame -> one schema point (Appendix B).

Numbers and rules are the released reference's (its schema-point rules):
- poses "at" a time are the first smoothed sample strictly after it (segments.pose_*; the end: the last sample if none);
- target offset: fork tip at contact in the food frame;
- initial utensil transform: d = unit(p(contact - 0.5 s) - p(contact)), position p(contact) + 0.1 m * d, orientation
  of the tip at contact, in the food frame (translation, XYZ Euler);
- pre-grasp force threshold: 0.5 * max |F| over wrenches with start <= t <= contact;
- approach frame: food frame rotated about +Z by atan2(-y, -x) of the initial translation;
- grasp twist: T(contact)^-1 T(extraction), translation in the approach frame, rotation as XYZ Euler, both / duration;
  force / torque thresholds 0.5 * max |F|, |tau| over contact <= t <= extraction;
- extraction twist: the same from extraction to end.
The food frame is the `food_frames` row flagged is_target (else the item whose origin is nearest the tip at contact).

Output `schema_points`: trial_id, then exactly stages.common.schema.PAPER_COLUMNS (the paper CSV's 45 columns).
"Save Timestamp" is the trial start (UNIX s), not the wall clock, so that reruns give identical rows. "Food" is the
normalised food name, "Trial" the trial number as a string (the paper CSV's trials are strings like "1_2021").
A row with NaN or inf in any time, food-frame or schema column becomes a `non_finite_schema` exclusion (the paper's
"Cleaning" step: zero phase durations and empty force windows end up here).
"""
from __future__ import annotations

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation

from stages.common import frames, schema
from stages.common.tables import frame, matrix, sort_order
from stages.common.exclusions import trial_exclusion

STAGE = {
    "name": "fit_schema",
    "inputs": ["accepted", "segments", "smoothed_poses", "wrenches", "food_frames", "trials"],
    "outputs": ["schema_points"],
    "params": {
        "initial_transform_distance": 0.1,   # m back from the contact position
        "pre_grasp_ft_proportion": 0.5,      # of the max |F| over [start, contact]
        "grasp_ft_proportion": 0.5,          # of the max |F|, |tau| over [contact, extraction]
        # the fork tip at contact at most this far below the food origin (the plate surface under the piece; the
        # paper's 407 schema points reach 4.6 cm): deeper is a tracking or food-frame error (contact_below_surface)
        "max_contact_depth_m": 0.06,
    },
    "nonempty": {"schema_points": "no schema point was fitted"},
    "fan_out_by": "trial_id",
    "partitioned": True,   # its tables grow with the trials: parts written by the workers
    "fan_out_from": "accepted",
    "versions": ["scipy"],
}

COLUMNS = ["trial_id"] + schema.PAPER_COLUMNS
CHECKED = schema.TIME_COLUMNS + schema.FOOD_FRAME_COLUMNS + schema.SCHEMA_COLUMNS


def _max_norm(values: np.ndarray, t: np.ndarray, lo: float, hi: float) -> float:
    """Largest row norm with lo <= t <= hi (NaN when the window holds no sample)."""
    inside = (t >= lo) & (t <= hi)
    return float(np.linalg.norm(values[inside], axis=1).max()) if inside.any() else float("nan")


def _target_food(food: pd.DataFrame, p_contact: np.ndarray) -> int:
    """Row of the target item: the first flagged is_target, else the item whose origin is nearest the tip."""
    flagged = np.flatnonzero(food["is_target"].to_numpy().astype(bool)) if "is_target" in food else []
    if len(flagged):
        return int(flagged[0])
    return int(np.argmin(np.linalg.norm(matrix(food, ["x", "y", "z"]) - p_contact, axis=1)))


POSE_KEYS = ("pose_contact", "pose_contact_window", "pose_extraction", "pose_end")


def fit_point(T: np.ndarray, seg: pd.Series, T_world_food: np.ndarray, wrench_t: np.ndarray, forces: np.ndarray,
              torques: np.ndarray, params: dict) -> dict:
    """Schema columns (and the approach frame) from the world <- utensil poses T (4, 4, 4) of the smoothed samples at
    the segment's POSE_KEYS, in that order."""
    Tc, Tw, Te, Tend = T
    T_food_world = frames.invert(T_world_food)
    offset = frames.apply(T_food_world, Tc[:3, 3][None])[0]

    d = Tw[:3, 3] - Tc[:3, 3]
    with np.errstate(invalid="ignore", divide="ignore"):
        d = d / np.linalg.norm(d)
    T_init = Tc.copy()
    T_init[:3, 3] = Tc[:3, 3] + params["initial_transform_distance"] * d
    T_food_init = T_food_world @ T_init
    init_t = T_food_init[:3, 3]
    init_r = frames.xyz_euler(frames.rotation_of(T_food_init))[0]

    angle = schema.approach_angle(init_t) if np.isfinite(init_t).all() else float("nan")
    R_food_approach = frames.z_rotation(angle)
    approach_r = frames.xyz_euler(R_food_approach)[0] + 0.0  # no -0.0 in the output
    R_world_approach = T_world_food[:3, :3] @ R_food_approach.as_matrix()

    t_s, t_c, t_e, t_end = (float(seg[k]) for k in ("t_action_start", "t_contact", "t_extraction", "t_action_end"))
    grasp_dur = float(seg["extraction"]) - float(seg["contact"])
    extraction_dur = float(seg["end"]) - float(seg["extraction"])
    g_lin, g_ang = frames.relative_twist(Tc, Te, R_world_approach.T @ Tc[:3, :3], grasp_dur)
    e_lin, e_ang = frames.relative_twist(Te, Tend, R_world_approach.T @ Te[:3, :3], extraction_dur)

    values = [*offset, *init_t, *init_r,
              params["pre_grasp_ft_proportion"] * _max_norm(forces, wrench_t, t_s, t_c), *approach_r,
              *g_lin[0], *g_ang[0],
              params["grasp_ft_proportion"] * _max_norm(forces, wrench_t, t_c, t_e),
              params["grasp_ft_proportion"] * _max_norm(torques, wrench_t, t_c, t_e), grasp_dur,
              *e_lin[0], *e_ang[0], extraction_dur]
    return dict(zip(schema.SCHEMA_COLUMNS, (float(v) for v in values)))


def _none() -> pd.DataFrame:
    return pd.DataFrame(columns=COLUMNS)  # built only when needed: an empty frame costs more than a row


def run(tables: dict[str, pd.DataFrame], params: dict) -> dict[str, pd.DataFrame]:
    trial = tables["trials"].iloc[0]
    seg_t, sp, food = tables["segments"], tables["smoothed_poses"], tables["food_frames"]
    if seg_t.empty or sp.empty:
        return {"schema_points": _none(), "exclusions": trial_exclusion(trial, "not_segmented", "", "",
                                                                "accepted but without segments or poses")}
    seg = seg_t.iloc[0]
    for col, what in (("pose_contact", "contact"), ("pose_extraction", "extraction")):
        if int(seg[col]) < 0:
            return {"schema_points": _none(), "exclusions": trial_exclusion(
                trial, "no_pose_after", what, "", f"no fork-tip sample after the {what} time")}
    if food.empty:
        return {"schema_points": _none(), "exclusions": trial_exclusion(trial, "no_food_frame", "0 items", "",
                                                                "no food frame (not even the plate fallback)")}

    order = sort_order(sp["i"].to_numpy())  # sample order, nearly always already so
    # Only the four samples the schema reads become transforms (each row's rotation is its own: the same numbers as
    # converting every sample); an index of -1 is the last sample, as when indexing all of them.
    rows = np.arange(len(sp))[order][[int(seg[k]) for k in POSE_KEYS]]
    rot = frames.from_xyz_euler(matrix(sp, ["rx", "ry", "rz"], order=rows))
    T = frames.make_transforms(matrix(sp, ["x", "y", "z"], order=rows), rot)
    k = _target_food(food, T[0, :3, 3])
    food_rot = Rotation.from_quat(matrix(food, ["qx", "qy", "qz", "qw"])[k:k + 1])
    food_xyz = matrix(food, ["x", "y", "z"])[k]
    T_world_food = frames.make_transforms(food_xyz[None], food_rot)[0]

    w = tables["wrenches"]
    w_t = w["t"].to_numpy(dtype=float)
    order = sort_order(w_t)  # time order (stable), nearly always already so
    point = fit_point(T, seg, T_world_food, w_t[order], matrix(w, ["fx", "fy", "fz"], order=order),
                      matrix(w, ["tx", "ty", "tz"], order=order), params)
    t0 = float(trial["t_start"])
    row = {
        "trial_id": trial["trial_id"], "Save Timestamp": t0, "Participant": int(trial["participant"]),
        "Food": schema.normalise_food(trial.get("food_raw", trial["food"])), "Trial": str(int(trial["trial"])),
        "Trial_Start_Time": t0, "Action_Start_Time": float(seg["start"]), "Action_Contact_Time": float(seg["contact"]),
        "Action_Extraction_Time": float(seg["extraction"]), "Action_End_Time": float(seg["end"]),
        "Trial_Duration": float(trial["duration"]),
        **dict(zip(schema.FOOD_FRAME_COLUMNS, [*food_xyz, *frames.xyz_euler(food_rot)[0]])),
        **point,
    }
    bad = [c for c in CHECKED if not np.isfinite(row[c])]
    if bad:
        return {"schema_points": _none(), "exclusions": trial_exclusion(
            trial, "non_finite_schema", ",".join(bad), "finite", f"NaN or inf in {len(bad)} schema column(s)")}
    depth = -row[schema.TARGET_OFFSET[2]]
    if depth > params["max_contact_depth_m"]:
        return {"schema_points": _none(), "exclusions": trial_exclusion(
            trial, "contact_below_surface", f"{depth * 100:.1f} cm below", f"{params['max_contact_depth_m'] * 100:g} cm",
            f"the fork tip at contact is {depth * 100:.1f} cm below the food origin (the plate surface under the "
            f"piece), beyond max_contact_depth_m; a tracking or food-frame error")}
    return {"schema_points": frame([row], COLUMNS)}
