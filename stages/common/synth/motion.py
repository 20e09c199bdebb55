"""Human-like execution of one schema point: ready hold, move, approach, grasp, extraction, carry to the mouth.

All times are absolute (UNIX s); the path is a function of time evaluated at the mocap sample times (vectorised per
phase). The approach, grasp and extraction phases are exactly the schema's forward model (stages.common.schema).
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from stages.common import frames, schema

DT_POSE = 0.02      # 50 Hz motion capture (the clean scene's rate; the realistic scene records at ~110 Hz)
DT_WRENCH = 0.01    # 100 Hz F/T sensor
# At the contact sample the tines are this far below the food's top surface, so the documented contact rule (first
# sample with fork-to-surface distance <= 0) fires on that sample despite ~1 mm of noise, not somewhere during the
# slow grasp that follows.
PENETRATION = 0.0015


def _vec(row, cols):
    return np.array([float(row[c]) for c in cols])


def _set(row, cols, values):
    for c, v in zip(cols, values):
        row[c] = float(v)


def intent_schema(proto: dict, rng: np.random.Generator, T_world_food: np.ndarray, piece, plate_top_y: float,
                  dt_pose: float = DT_POSE) -> dict:
    """A schema point near a prototype, made executable on this piece: the target on the piece's top face, the
    approach from above, a grasp that stays above the plate, an extraction that lifts ~7 cm."""
    row = {c: float(proto[c]) for c in schema.SCHEMA_COLUMNS}
    R_wf = T_world_food[:3, :3]
    O = T_world_food[:3, 3]
    # Target: prototype offset (x, y), kept in the inner part of the top face; z on the top surface.
    x, y = _vec(row, schema.TARGET_OFFSET)[:2] + rng.normal(0, 0.003, 2)
    r = np.hypot(x / (0.5 * piece.a), y / (0.5 * piece.b))
    if r > 1:
        x, y = x / r, y / r
    z = (piece.top_y - PENETRATION - O[1] - R_wf[1, 0] * x - R_wf[1, 1] * y) / R_wf[1, 2]
    target = np.array([x, y, z])
    _set(row, schema.TARGET_OFFSET, target)
    # Initial transform: prototype direction (perturbed), at least 25 deg above the horizontal, 0.1 m away.
    d = _vec(row, schema.INITIAL_TRANSLATION) - _vec(proto, schema.TARGET_OFFSET)
    d = Rotation.from_rotvec(rng.normal(0, np.radians(6), 3)).apply(d / np.linalg.norm(d))
    s_min = np.sin(np.radians(25))
    if d[2] < s_min:
        hor = d[:2] if np.linalg.norm(d[:2]) > 1e-6 else np.array([1.0, 0.0])
        hor = hor / np.linalg.norm(hor) * np.sqrt(1 - s_min ** 2)
        d = np.array([hor[0], hor[1], s_min])
    _set(row, schema.INITIAL_TRANSLATION, target + 0.1 * d)
    R_init = Rotation.from_rotvec(rng.normal(0, np.radians(4), 3)) * frames.from_xyz_euler(_vec(row, schema.INITIAL_ROTATION))
    _set(row, schema.INITIAL_ROTATION, frames.xyz_euler(R_init)[0])
    ang = schema.approach_angle(_vec(row, schema.INITIAL_TRANSLATION))
    _set(row, schema.APPROACH_ROTATION, [0.0, 0.0, ang])
    R_wa = (T_world_food @ frames.make_transforms(np.zeros(3), frames.z_rotation(ang))[0])[:3, :3]

    # Grasp: moderate variation; net move <= 3 cm, ends lower than contact but >= 3 mm above the plate.
    gd = float(np.clip(row["Grasp_Duration"] * rng.uniform(0.85, 1.15), 0.4, 2.5))
    lin = _vec(row, schema.GRASP_LINEAR) * rng.uniform(0.85, 1.15, 3)
    if np.linalg.norm(lin) * gd > 0.03:
        lin *= 0.03 / (np.linalg.norm(lin) * gd)
    top_h = piece.top_y - plate_top_y
    want_dy = float(np.clip((R_wa @ lin)[1] * gd, -(top_h - 0.003), -0.003))
    lin[2] += (want_dy / gd - (R_wa @ lin)[1]) / R_wa[1, 2]
    angv = _vec(row, schema.GRASP_ANGULAR) * rng.uniform(0.85, 1.15, 3)
    angv = np.clip(angv * gd, [-0.8, -0.5, -0.8], [0.8, 0.5, 0.8]) / gd
    _set(row, schema.GRASP_LINEAR, lin)
    _set(row, schema.GRASP_ANGULAR, angv)
    row["Grasp_Duration"] = gd

    # Extraction: lifts just under the documented 7 cm band so the end is where the carry takes over.
    ed = float(np.clip(row["Extraction_Duration"] * rng.uniform(0.85, 1.15), 0.2, 0.9))
    lin = _vec(row, schema.EXTRACTION_LINEAR) * rng.uniform(0.85, 1.15, 3)
    hor = lin[:2] * ed
    if np.linalg.norm(hor) > 0.04:
        lin[:2] *= 0.04 / np.linalg.norm(hor)
    rise = 0.07 / (1 + 0.6 * dt_pose / ed) - 0.0005
    lin[2] += (rise / ed - (R_wa @ lin)[1]) / R_wa[1, 2]
    angv = _vec(row, schema.EXTRACTION_ANGULAR) * rng.uniform(0.85, 1.15, 3)
    angv = np.clip(angv * ed, [-1.2, -0.7, -1.2], [1.2, 0.7, 1.2]) / ed
    _set(row, schema.EXTRACTION_LINEAR, lin)
    _set(row, schema.EXTRACTION_ANGULAR, angv)
    row["Extraction_Duration"] = ed
    return row


def _hermite(p0, v0, p1, v1, T, s):
    """Cubic Hermite positions at normalised times s in [0, 1] (velocities in m/s, duration T)."""
    s = s[:, None]
    h00 = 2 * s ** 3 - 3 * s ** 2 + 1
    h10 = s ** 3 - 2 * s ** 2 + s
    h01 = -2 * s ** 3 + 3 * s ** 2
    h11 = s ** 3 - s ** 2
    return h00 * p0 + h10 * T * v0 + h01 * p1 + h11 * T * v1


def _smoothstep(s):
    return s * s * (3 - 2 * s)


def mouth_rotation(p_from: np.ndarray, mouth: np.ndarray) -> Rotation:
    """Fork at the mouth: tines (+Z of the utensil frame) toward the mouth, slightly raised, X horizontal."""
    z = mouth - p_from
    z[1] = 0.25 * np.linalg.norm(z)
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return Rotation.from_matrix(np.column_stack([x, y, z]))


def build_path(row: dict, T_world_food: np.ndarray, mouth: np.ndarray, t_pose: np.ndarray, t_first: float,
               rng: np.random.Generator, slow: bool = False) -> dict:
    """Noise-free fork-tip path (robot utensil convention) at the sample times t_pose, plus the intended phase times.

    Phase layout: [t_first, t_move) ready hold; move to the initial transform; straight approach ending exactly on
    the sample t_contact; grasp twist; extraction twist; carry to the mouth; short hold; move back.
    """
    T_fu = frames.make_transforms(_vec(row, schema.INITIAL_TRANSLATION), frames.from_xyz_euler(_vec(row, schema.INITIAL_ROTATION)))[0]
    T_init = T_world_food @ T_fu
    p_init = T_init[:3, 3]
    R_init = frames.rotation_of(T_init)
    p_target = frames.apply(T_world_food, _vec(row, schema.TARGET_OFFSET)[None])[0]
    ang = schema.approach_angle(_vec(row, schema.INITIAL_TRANSLATION))
    T_wa = T_world_food @ frames.make_transforms(np.zeros(3), frames.z_rotation(ang))[0]

    hold = rng.uniform(1.5, 3.2)
    t_move = t_first + hold
    # slow: a longer move and approach, leaving room for a long tracking gap between the start and the contact.
    T_m = rng.uniform(0.7, 0.9) if slow else rng.uniform(0.45, 0.6)
    T_a = rng.uniform(1.0, 1.3) if slow else rng.uniform(0.65, 1.0)
    # Contact exactly on a sample time.
    k_c = int(np.searchsorted(t_pose, t_move + T_m + T_a))
    t_c = float(t_pose[k_c])
    t_a0 = t_c - T_a
    t_m0 = t_a0 - T_m
    t_x = t_c + row["Grasp_Duration"]
    t_e = t_x + row["Extraction_Duration"]
    T_carry = rng.uniform(1.0, 1.5)
    t_mouth = t_e + T_carry
    t_back = t_mouth + rng.uniform(0.35, 0.6)

    # Ready pose: 9-12 cm above the initial transform and 6-10 cm further from the mouth, rising slowly (1.2-1.8 cm/s),
    # so its end is the highest point before contact; then a brisk reach (starting at 0.3 m/s). The documented start
    # rule takes the end of the highest stationary window: with a distinct peak, and a reach fast enough that a
    # window reaching ~0.4 s into it is no longer stationary (5 cm), that end lands on the same sample with or
    # without noise.
    up = np.array([0.0, 1.0, 0.0])
    away = p_init - mouth
    away[1] = 0.0
    away /= np.linalg.norm(away)
    side = np.cross(up, away)
    p_ready_end = (p_init + up * rng.uniform(0.09, 0.12) + away * rng.uniform(0.06, 0.10)
                   + side * rng.uniform(-0.04, 0.04))
    v_drift = np.array([rng.uniform(-0.002, 0.002), rng.uniform(0.012, 0.018), rng.uniform(-0.002, 0.002)])
    v_drift *= min(1.0, 0.035 / (np.linalg.norm(v_drift) * (t_m0 - t_first)))   # the whole hold within ~3.5 cm
    R_ready = Rotation.from_rotvec(rng.normal(0, np.radians(10), 3)) * R_init
    v_app = (p_target - p_init) / T_a
    v_go = 0.3 * (p_init - p_ready_end) / np.linalg.norm(p_init - p_ready_end)
    s_chk = np.linspace(0, 1, 101)
    for _ in range(4):      # keep the move's height monotone (no hump, no dip below the initial transform)
        if (np.diff(_hermite(p_ready_end, v_go, p_init, v_app, T_m, s_chk)[:, 1]) <= 0).all():
            break
        v_go = v_go * 0.6

    pos = np.zeros((len(t_pose), 3))
    phase = np.full(len(t_pose), -1)

    def sel(a, b):
        return np.flatnonzero((t_pose >= a) & (t_pose < b))

    R_list = []
    idx_list = []

    # 0 ready hold
    k = sel(-np.inf, t_m0)
    s = t_pose[k] - t_m0
    sway = 0.002 * np.sin(2 * np.pi * 0.7 * (t_pose[k] - t_first))[:, None] * np.array([1.0, 0.0, 0.6])
    pos[k] = p_ready_end + s[:, None] * v_drift[None] + sway
    wob = Rotation.from_rotvec(np.radians(1.0) * np.sin(2 * np.pi * 0.5 * (t_pose[k] - t_first))[:, None] * np.array([0.3, 1.0, 0.5]))
    R_list.append(wob * R_ready); idx_list.append(k); phase[k] = 0
    # 1 reach to the initial transform (Hermite from the brisk start to the approach velocity)
    k = sel(t_m0, t_a0)
    s = (t_pose[k] - t_m0) / T_m
    pos[k] = _hermite(p_ready_end, v_go, p_init, v_app, T_m, s)
    R_list.append(Slerp([0, 1], Rotation.concatenate([R_ready, R_init]))(_smoothstep(s))); idx_list.append(k); phase[k] = 1
    # 2 approach: straight line at constant orientation (forward model)
    k = sel(t_a0, t_c + 1e-9)
    s = (t_pose[k] - t_a0) / T_a
    pos[k] = (1 - s)[:, None] * p_init + s[:, None] * p_target
    R_list.append(Rotation.concatenate([R_init] * len(k)) if len(k) else None); idx_list.append(k); phase[k] = 2
    T_contact = frames.make_transforms(p_target, R_init)[0]
    # 3 grasp twist
    k = sel(t_c + 1e-9, t_x)
    Tg = schema.apply_twist(T_contact, T_wa, _vec(row, schema.GRASP_LINEAR), _vec(row, schema.GRASP_ANGULAR),
                            row["Grasp_Duration"], (t_pose[k] - t_c) / row["Grasp_Duration"])
    pos[k] = Tg[:, :3, 3]
    R_list.append(frames.rotation_of(Tg) if len(k) else None); idx_list.append(k); phase[k] = 3
    T_x = schema.apply_twist(T_contact, T_wa, _vec(row, schema.GRASP_LINEAR), _vec(row, schema.GRASP_ANGULAR),
                             row["Grasp_Duration"], np.array([1.0]))[0]
    # 4 extraction twist
    k = sel(t_x, t_e)
    Te = schema.apply_twist(T_x, T_wa, _vec(row, schema.EXTRACTION_LINEAR), _vec(row, schema.EXTRACTION_ANGULAR),
                            row["Extraction_Duration"], (t_pose[k] - t_x) / row["Extraction_Duration"])
    pos[k] = Te[:, :3, 3]
    R_list.append(frames.rotation_of(Te) if len(k) else None); idx_list.append(k); phase[k] = 4
    T_e = schema.apply_twist(T_x, T_wa, _vec(row, schema.EXTRACTION_LINEAR), _vec(row, schema.EXTRACTION_ANGULAR),
                             row["Extraction_Duration"], np.array([1.0]))[0]
    v_ext = T_wa[:3, :3] @ _vec(row, schema.EXTRACTION_LINEAR)
    # 5 carry to the mouth: keeps the extraction's velocity at first, so it leaves the 7 cm band at once
    p_e = T_e[:3, 3]
    p_m = mouth + 0.03 * (p_e - mouth) / np.linalg.norm(p_e - mouth)
    R_mouth = mouth_rotation(p_m, mouth)
    k = sel(t_e, t_mouth)
    s = (t_pose[k] - t_e) / T_carry
    pos[k] = _hermite(p_e, v_ext, p_m, np.zeros(3), T_carry, s)
    R_list.append(Slerp([0, 1], Rotation.concatenate([frames.rotation_of(T_e), R_mouth]))(_smoothstep(s)) if len(k) else None)
    idx_list.append(k); phase[k] = 5
    # 6 at the mouth, then 7 back away from it
    k = sel(t_mouth, t_back)
    pos[k] = p_m
    R_list.append(Rotation.concatenate([R_mouth] * len(k)) if len(k) else None); idx_list.append(k); phase[k] = 6
    k = sel(t_back, np.inf)
    s = np.clip((t_pose[k] - t_back) / 0.5, 0, 1)
    back = (p_e - p_m) / np.linalg.norm(p_e - p_m) * 0.06
    pos[k] = p_m + _smoothstep(s)[:, None] * back
    R_list.append(Rotation.concatenate([R_mouth] * len(k)) if len(k) else None); idx_list.append(k); phase[k] = 7

    quat = np.zeros((len(t_pose), 4))
    for Rk, k in zip(R_list, idx_list):
        if len(k):
            quat[k] = Rk.as_quat()
    assert (phase >= 0).all()
    return {
        "pos": pos, "rot": Rotation.from_quat(quat), "phase": phase,
        "times": {"move": t_m0, "approach": t_a0, "contact": t_c, "extraction": t_x, "end": t_e,
                  "mouth": t_mouth},
        "contact_index": k_c, "mouth_point": p_m,
    }


def wrench_signal(t_w: np.ndarray, times: dict, row: dict, proto: dict, rng: np.random.Generator):
    """F/T readings: bias + noise before contact, a smooth food-dependent rise after contact (quadratic start, so a
    sample's shift of the contact hardly changes the pre-grasp maximum), a drop at extraction to the food's weight."""
    t_c, t_x = times["contact"], times["extraction"]
    gd = t_x - t_c
    f_peak = 2.0 * float(proto["Grasp_Force_Threshold"]) * rng.uniform(0.85, 1.15)
    tq_peak = 2.0 * float(proto["Grasp_Torque_Threshold"]) * rng.uniform(0.85, 1.15)
    tau_p = rng.uniform(0.45, 0.8)
    tau = (t_w - t_c) / gd
    rise = np.clip(tau / tau_p, 0, 1)
    bump = np.where(tau <= tau_p, rise ** 2 * (3 - 2 * rise),
                    1.0 - 0.35 * _smoothstep(np.clip((tau - tau_p) / (1 - tau_p), 0, 1)))
    bump = np.where(tau < 0, 0.0, bump)
    after = t_w > t_x
    weight = rng.uniform(0.05, 0.3)
    decay = np.exp(-(t_w - t_x) / 0.05)
    level = np.where(after, 0.65 * decay, bump)
    f_dir = np.array([rng.normal(0, 0.3), rng.normal(0, 0.3), -1.0])
    f_dir /= np.linalg.norm(f_dir)
    t_dir = rng.normal(0, 1, 3)
    t_dir /= np.linalg.norm(t_dir)
    n = len(t_w)
    # Sensor bias and noise sized so 0.5 * max |F| before contact is ~1-2 N, like the paper's pre-grasp thresholds.
    F = (level * f_peak)[:, None] * f_dir[None] + rng.normal(0, 0.7, 3)[None] + rng.normal(0, 0.55, (n, 3))
    F[after, 1] += -weight * (1 - decay[after])
    Tq = (level * tq_peak)[:, None] * t_dir[None] + rng.normal(0, 0.0008, 3)[None] + rng.normal(0, 0.0007, (n, 3))
    return F, Tq
