"""Ground truth by the documented rules (the released extraction script's rules), applied to the noise-free recording.

The generator executes an intended schema point; where the documented timestamp rules could place a boundary a sample
or two away from the intent (a median-filtered minimum, the end of a 0.5 s window), the truth is what the rules give on
the noise-free path sampled at the recorded times. The schema point is then computed from that path at those times,
so a perfect extractor recovers it exactly in the noise-free limit. The intent is recorded next to it.
"""
from __future__ import annotations

import numpy as np
from scipy.ndimage import median_filter
from scipy.spatial.transform import Rotation

from stages.common import frames, schema

# The documented defaults (extraction.md); kept here only to compute the truth.
WINDOW = 16
STATIONARY_S = 0.5
HEIGHT_ABOVE_MIN = 0.05
MOUTH_DISTANCE = 0.35
STATIONARY_RADIUS = 0.05
END_BAND = 0.07
EXTRACTION_LOOKBACK_S = 2.0
EXTRACTION_EPS = 0.01
INITIAL_WINDOW_S = 0.5
INITIAL_DISTANCE = 0.1
FT_PROPORTION = 0.5


def food_frame_from_ellipse(ellipse, T_world_cam: np.ndarray, cam, table_depth_at) -> tuple[np.ndarray, float]:
    """world <- food from a fitted ellipse, by the documented rule: origin at the table-plane depth under the ellipse
    centre, camera -> food = Rx(pi) Rz(-angle), angle = major-axis angle with the pi symmetry broken toward the
    top of the image. Returns (T_world_food, angle)."""
    (u, v), (w, h), ang = ellipse
    rot = np.radians(ang) if w > h else np.radians(ang) + np.pi / 2
    if rot < np.pi:
        rot += np.pi
    z = table_depth_at(u, v)
    p_cam = np.array([(u - cam.cx) * z / cam.fx, (v - cam.cy) * z / cam.fy, z])
    R_cf = Rotation.from_euler("x", np.pi) * Rotation.from_euler("z", -rot)
    T_cam_food = frames.make_transforms(p_cam, R_cf)[0]
    return T_world_cam @ T_cam_food, float(rot)


def smooth(t, pos, rot_robot: Rotation, window: int = WINDOW):
    """Median filter of x, y, z and of the XYZ Euler angles (roll and yaw made continuous), as the reference does."""
    eul = frames.xyz_euler(rot_robot).copy()
    eul[:, 0] = frames.unwrap_jumps(eul[:, 0])
    eul[:, 2] = frames.unwrap_jumps(eul[:, 2])
    p = np.column_stack([median_filter(pos[:, i], size=window) for i in range(3)])
    e = np.column_stack([median_filter(eul[:, i], size=window) for i in range(3)])
    return p, frames.from_xyz_euler(e)


def surface_distance(pos, T_world_cam, cam, surface_depth, plate_circle, window: int = WINDOW):
    """Indices of samples over the plate with a depth reading, and their median-filtered fork-to-surface distance."""
    pc = frames.apply(frames.invert(T_world_cam), pos)
    z = pc[:, 2]
    u = cam.fx * pc[:, 0] / z + cam.cx
    v = cam.fy * pc[:, 1] / z + cam.cy
    inb = (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height) & (z > 0)
    pu, pv, pr = plate_circle
    inside = inb & (np.hypot(u - pu, v - pv) <= pr)
    ui = np.clip(u.astype(int), 0, cam.width - 1)
    vi = np.clip(v.astype(int), 0, cam.height - 1)
    sd = np.where(inside, surface_depth[vi, ui], 0.0)
    keep = np.flatnonzero(inside & (sd > 0))
    dist = median_filter(sd[keep] - z[keep], size=window) if len(keep) else np.zeros(0)
    return keep, dist


def segment_times(t, pos_s, pos_raw, mouth, T_world_cam, cam, surface_depth, plate_circle) -> dict:
    """The four boundaries (absolute s) and their sample indices, by the documented rules."""
    keep, dist = surface_distance(pos_s, T_world_cam, cam, surface_depth, plate_circle)
    if len(keep) == 0:
        return {}
    hit = np.flatnonzero(dist <= 0)
    ci = int(keep[hit[0]]) if len(hit) else int(keep[np.argmin(dist)])
    t_contact = t[ci]

    d_mouth = np.linalg.norm(pos_raw - mouth[None], axis=1)
    n = int(np.argmin(d_mouth)) + 1          # crop at the sample closest to the mouth
    tc, y, P, dm = t[:n], pos_s[:n, 1], pos_s[:n], d_mouth[:n]
    min_h = y.min()

    # Start: windows longer than 0.5 s (> 2 samples) of samples high enough and far from the mouth, before contact.
    ok = (y >= min_h + HEIGHT_ABOVE_MIN) & (dm > MOUTH_DISTANCE) & (tc < t_contact)
    i = np.arange(n)
    j = np.maximum(np.searchsorted(tc, tc + STATIONARY_S, side="right"), i + 3)
    bad = np.concatenate([[0], np.cumsum(~ok)])
    jj = np.minimum(j, n - 1)
    success = ok & (j < n) & ((bad[jj + 1] - bad[i]) == 0)
    start_t, start_i = None, None
    if success.any():
        si = i[success]
        L = int((j[success] - si).max())
        idx = si[:, None] + np.arange(L)[None, :]
        m = idx < j[success][:, None]
        pts = P[np.minimum(idx, n - 1)]
        mean = (pts * m[..., None]).sum(1) / m.sum(1)[:, None]
        dmax = np.where(m, np.linalg.norm(pts - mean[:, None], axis=2), 0).max(1)
        ymax = np.where(m, pts[..., 1], -np.inf).max(1)
        qual = dmax <= STATIONARY_RADIUS
        if qual.any():
            best = np.flatnonzero(qual & (ymax >= ymax[qual].max()))[-1]   # ties: the later window (reference's >=)
        else:
            best = int(np.argmin(dmax))
        start_i = int(j[success][best])
        start_t = tc[start_i]
    if start_t is None:
        start_i, start_t = 0, tc[0]

    close = (y <= min_h + END_BAND) & (tc > t_contact)
    if not close.any():
        return {}
    end_i = int(np.flatnonzero(close)[-1])
    cand = close & (tc >= tc[end_i] - EXTRACTION_LOOKBACK_S)
    ym = np.where(cand, y, np.inf)
    low = ym.min()
    ext_i = int(np.flatnonzero(cand & (ym <= low + EXTRACTION_EPS))[-1])
    return {"start": start_t, "contact": t_contact, "extraction": tc[ext_i], "end": tc[end_i],
            "start_i": start_i, "contact_i": ci, "extraction_i": ext_i, "end_i": end_i, "crop_n": n}


def schema_point(t, pos_s, rot_s: Rotation, wrench_t, forces, torques, T_world_food, times: dict,
                 pose_after: bool = True) -> dict:
    """The 26 schema values from the (smoothed) path at the given boundaries, by the documented definitions.

    pose_after: the pose "at" a boundary is the first sample strictly after it, as the released reference (and the
    project's fit_schema stage) take it; False takes the boundary's own sample.
    """
    ci, xi, ei = times["contact_i"], times["extraction_i"], times["end_i"]
    if pose_after:
        last = times.get("crop_n", len(t)) - 1      # the reference's pose list is cropped at the mouth
        ci, xi, ei = min(ci + 1, last), min(xi + 1, last), min(ei + 1, last)
    T_all = frames.make_transforms(pos_s, rot_s)
    T_fw = frames.invert(T_world_food)
    out = {}
    out.update(zip(schema.TARGET_OFFSET, frames.apply(T_fw, pos_s[ci][None])[0]))
    bi = int(np.flatnonzero(t > times["contact"] - INITIAL_WINDOW_S)[0])
    d = pos_s[bi] - pos_s[ci]
    d = d / np.linalg.norm(d)
    T_init = T_all[ci].copy()
    T_init[:3, 3] = pos_s[ci] + INITIAL_DISTANCE * d
    T_fi = T_fw @ T_init
    out.update(zip(schema.INITIAL_TRANSLATION, T_fi[:3, 3]))
    out.update(zip(schema.INITIAL_ROTATION, frames.xyz_euler(frames.rotation_of(T_fi))[0]))
    fmag = np.linalg.norm(forces, axis=1)
    tmag = np.linalg.norm(torques, axis=1)
    pre = (wrench_t >= times["start"]) & (wrench_t <= times["contact"])
    out["Pre_Grasp_Force_Threshold"] = FT_PROPORTION * float(fmag[pre].max()) if pre.any() else np.nan
    ang = schema.approach_angle(T_fi[:3, 3])
    out.update(zip(schema.APPROACH_ROTATION, [0.0, 0.0, ang]))
    T_wa = T_world_food @ frames.make_transforms(np.zeros(3), frames.z_rotation(ang))[0]

    def twist(a, b, dur):
        rel = frames.invert(T_all[a]) @ T_all[b]
        R_au = T_wa[:3, :3].T @ T_all[a][:3, :3]
        return R_au @ rel[:3, 3] / dur, frames.xyz_euler(frames.rotation_of(rel))[0] / dur, dur

    dur = times["extraction"] - times["contact"]
    lin, angv, _ = twist(ci, xi, dur)
    out.update(zip(schema.GRASP_LINEAR, lin))
    out.update(zip(schema.GRASP_ANGULAR, angv))
    g = (wrench_t >= times["contact"]) & (wrench_t <= times["extraction"])
    out["Grasp_Force_Threshold"] = FT_PROPORTION * float(fmag[g].max()) if g.any() else np.nan
    out["Grasp_Torque_Threshold"] = FT_PROPORTION * float(tmag[g].max()) if g.any() else np.nan
    out["Grasp_Duration"] = dur
    dur = times["end"] - times["extraction"]
    lin, angv, _ = twist(xi, ei, dur)
    out.update(zip(schema.EXTRACTION_LINEAR, lin))
    out.update(zip(schema.EXTRACTION_ANGULAR, angv))
    out["Extraction_Duration"] = dur
    return {c: float(out[c]) for c in schema.SCHEMA_COLUMNS}
