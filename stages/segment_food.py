"""Segment food: the food items of each trial's first image as reference frames in the world, and the target
(extraction.md, "Food frame").

The items come from the first_frame stage (`food_items`: colour or external-mask segmentation, ellipse or PCA
orientation, plane or mean-valid depth, all in the camera's optical frame; see stages/first_frame.py). Here, as the
reference's get_food_origin_frames: camera <- food = Rx(pi) Rz(-angle), translation (cam_x, cam_y, cam_z);
world <- food = world <- camera * camera <- food.
Target: the item whose origin is nearest the fork tip at contact (segments.pose_contact -> smoothed_poses.i; the
first sample after segments.t_contact when that column is missing). A trial without segments has no target
(is_target False everywhere). A trial without the world -> camera transform is excluded (no_camera_transform).
"""
from __future__ import annotations

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation

from stages.common import frames
from stages.common.exclusions import exclusion
from stages.common.tables import by_trial

STAGE = {
    "name": "segment_food",
    "inputs": ["food_items", "static_transforms", "segments", "smoothed_poses"],
    "outputs": ["food_frames"],
    "params": {},
    "fan_out_by": "trial_id",
    "partitioned": True,   # its tables grow with the trials: parts written by the workers
    "fan_out_from": "food_items",
    "shared": ["camera_frame", "world_frame"],
}

COLUMNS = ["trial_id", "item", "is_target", "u", "v", "angle", "x", "y", "z", "qx", "qy", "qz", "qw", "rx", "ry",
           "rz", "radius_major", "radius_minor", "height", "method"]


def world_frames(items: pd.DataFrame, T_wc: np.ndarray) -> dict[str, np.ndarray]:
    """food_frames columns (is_target all False) of one trial's items, given world <- camera."""
    angle = items["angle"].to_numpy(dtype=float)
    rot = Rotation.from_euler("x", np.pi) * Rotation.from_euler("z", -angle[:, None])
    cam = np.column_stack([items[c].to_numpy(dtype=float) for c in ("cam_x", "cam_y", "cam_z")])
    T_wf = T_wc[None] @ frames.make_transforms(cam, rot)
    R = Rotation.from_matrix(T_wf[:, :3, :3])
    q, e = R.as_quat(), frames.xyz_euler(R)
    cols = {c: items[c].to_numpy() for c in ("trial_id", "item", "u", "v", "angle", "radius_major", "radius_minor",
                                             "height", "method")}
    cols["is_target"] = np.zeros(len(items), bool)
    cols.update({c: T_wf[:, i, 3] for i, c in enumerate("xyz")})
    cols.update({c: q[:, i] for i, c in enumerate(("qx", "qy", "qz", "qw"))})
    cols.update({c: e[:, i] for i, c in enumerate(("rx", "ry", "rz"))})
    return cols


def _tip_at_contact(seg: pd.DataFrame, poses: pd.DataFrame):
    """Fork-tip position at contact, or None without segments or poses."""
    if seg.empty or poses.empty:
        return None
    s = {c: seg[c].to_numpy()[0] for c in ("pose_contact", "t_contact", "t_start", "contact") if c in seg}

    def tip(k):
        return np.array([poses[c].to_numpy(dtype=float)[k] for c in ("x", "y", "z")])

    if "i" in poses and pd.notna(s.get("pose_contact")) and int(s["pose_contact"]) >= 0:
        at = np.flatnonzero(poses["i"].to_numpy() == int(s["pose_contact"]))
        if len(at):
            return tip(at[0])
    t_contact = s["t_contact"] if "t_contact" in s else s["t_start"] + s["contact"]
    t = poses["t"].to_numpy(float)
    after = np.flatnonzero(t > t_contact)
    # the first sample after contact (stable: the first of equal times), else the last sample
    return tip(after[np.argmin(t[after])]) if len(after) else tip(len(t) - 1 - np.argmax(t[::-1]))


def run(tables: dict[str, pd.DataFrame], params: dict) -> dict[str, pd.DataFrame]:
    p = params
    items = tables["food_items"]
    names = ("static_transforms", "segments", "smoothed_poses")
    split = {n: by_trial(tables[n]) for n in names}
    per_trial = by_trial(items)
    parts, excl = [], []
    for tid in sorted(per_trial):
        its, t = per_trial[tid], {n: split[n].get(tid, tables[n].iloc[:0]) for n in names}
        T_wc = frames.static_poses(t["static_transforms"], p["world_frame"], [p["camera_frame"]])[0]
        if T_wc is None:
            excl.append(exclusion(tid, "no_camera_transform", f"no {p['world_frame']} -> {p['camera_frame']} transform"))
            continue
        if not (np.diff(its["item"].to_numpy()) > 0).all():
            its = its.sort_values("item", kind="stable")
        cols = world_frames(its, T_wc)
        tip = _tip_at_contact(t["segments"], t["smoothed_poses"])
        if tip is not None:
            origins = np.column_stack([cols["x"], cols["y"], cols["z"]])
            cols["is_target"][int(np.argmin(np.linalg.norm(origins - tip, axis=1)))] = True
        parts.append(cols)
    # the dict is in column order, so no columns= (reindexing by it costs more than the rest of this table)
    ff = pd.DataFrame({c: np.concatenate([cols[c] for cols in parts]) for c in COLUMNS} if parts else
                      {c: [] for c in COLUMNS})
    if ff.empty:
        ff = ff.astype({"item": int, "is_target": bool})
    out = {"food_frames": ff}
    if excl:
        out["exclusions"] = pd.DataFrame(excl)
    return out
