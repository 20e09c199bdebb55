"""Synthetic recordings in the published dataset layout, with ground truth.

Each trial executes a ground-truth schema point sampled near one of the paper's 407 schema points of the same food
(stages/reference/corl23/action_schema_data.csv) as a human-like motion (motion.py) over a rendered plate scene
(scene.py), with motion-capture noise, tracking dropouts and an F/T signal; the truth is what the documented rules give
on the noise-free recording (truth.py). Everything is seeded per trial: same seed -> byte-identical files.

Scenes (scene.SceneConfig): "realistic" (default) renders what a published first frame shows - depth holes over the
plate around the food (the food keeps its depth), a hand on the rim, the marker fork and its cable on the table, tape
strips, a dark mat, far background at the top edge, a napkin, irregular crusted chunks some of which nearly touch - and
records poses at 110 Hz (measured ~110 Hz; wrenches 100 Hz); "clean" is the earlier scene at 50 Hz, byte-identical to
what earlier versions wrote. synthesize(scene=..., pose_hz=...) chooses.

Sizes: "default" = 6 participants x 5 foods x 2 trials (60; two folder spellings are aliases: chicken, mashedpotato),
"small" = its first 3 participants (30, the default before; the tests use it);
"paper" = 9 participants x 13 foods with each participant's own folder spellings from the paper CSV and one trial more
per (participant, food) than the paper kept (524). A seeded ~7% of trials get one tracking gap of 0.82-0.9 s inside the
action window (the 0.5 s tracking-loss rule must exclude them); the others only have gaps <= 0.2 s.

Written next to the data, out_dir/ground_truth/ (times in s since the trial start unless noted):
- schema_points.csv  trial_id + the paper CSV's 45 columns (Food normalised, Save Timestamp = trial start): the rules of
                     extraction.md on the noise-free path at the recorded sample times; poses "at" a boundary are the
                     first sample strictly after it (as the reference and stages/fit_schema.py take them).
- segments.csv       trial_id, start, contact, extraction, end (the rules), trial_start (UNIX s), intent_* (the
                     executed motion: move start, contact, grasp end, extraction end); the start rule's window end
                     lies ~0.3-0.5 s after the intended move start by construction, the others within ~3 samples.
- foods.csv          trial_id, item, is_target, x, y, z (world origin of the food frame: table plane under the fitted
                     ellipse centre), yaw (XYZ Euler Z of world <- food, as Food_Reference_Frame_Rotation_Z),
                     image_angle (major-axis angle in the image after the pi rule, rad), u, v (ellipse centre, px),
                     major_radius, minor_radius, height (m), rect_area_px (min-area rectangle of the silhouette).
- trials.csv         trial_id, max_gap_in_action_s (largest gap between recorded poses ending in [start, end]),
                     has_long_dropout (>= 0.5 s), food (folder), participant, trial, food_normalised,
                     long_dropout_planned, n_gaps, n_poses, n_wrenches, stamp_unit (image stems: ns), plate_u, plate_v,
                     plate_r (px), prototype_index (row of the paper CSV), mouth_x, mouth_y, mouth_z.
- schema_intent.csv  trial_id + the 26 schema columns as executed (force thresholds from the written signal over the
                     intended phases) + the intended times.
"""
from __future__ import annotations

import os
import time as _time
import zlib
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation

from stages.common.synth import motion, scene, truth
from stages.common.synth.model import Camera, SynthTrial
from stages import reference
from stages.common import frames, schema

STAMP_UNIT = 1e-9               # image file stems are integer nanoseconds (as the dataset's export script writes)
BASE_TIME_MS = 1637700000000    # Nov 2021, like the study
LONG_DROPOUT_FRACTION = 0.07
DEFAULT_FOODS = ["broccoli", "fries", "jello", "chicken", "mashedpotato"]   # two folder spellings are aliases
# The embedded default: enough demonstrations that the elbow sweep finds a real knee (kneedle, not the k_min fallback
# that 30 trials gave), few enough that the whole default run stays within 3 minutes on 2 cores. "small" is the
# first half of it (participants 1-3: the former default, which the tests use).
DEFAULT_PARTICIPANTS = [1, 2, 3, 4, 5, 6]
SMALL_PARTICIPANTS = [1, 2, 3]
DEFAULT_TRIALS = 2
MOUTH_OFFSET = (0.40, 0.42)     # horizontal distance toward the participant, height above the table (m)


def load_reference(path: Path | None = None) -> pd.DataFrame:
    path = Path(path) if path else reference.path("action_schema_data.csv")
    df = pd.read_csv(path)
    df["food_norm"] = df["Food"].map(schema.normalise_food)
    return df


def trial_plan(size: str, ref: pd.DataFrame, rng: np.random.Generator) -> list[tuple[int, str, int]]:
    """(participant, food folder spelling, trial number) for every trial of a size."""
    if size in ("default", "small"):
        people = DEFAULT_PARTICIPANTS if size == "default" else SMALL_PARTICIPANTS
        return [(p, f, k) for p in people for f in DEFAULT_FOODS for k in range(1, DEFAULT_TRIALS + 1)]
    if size != "paper":
        raise ValueError(f"unknown size {size!r} (default | small | paper)")
    plan = []
    for p in range(1, 10):
        rows = ref[ref["Participant"] == p]
        for food in sorted(ref["food_norm"].unique()):
            r = rows[rows["food_norm"] == food]
            # The participant's own folder spelling; one trial more than the paper kept (it dropped ~18%).
            folder = r["Food"].mode().iloc[0] if len(r) else food
            n = max(len(r), 1) + 1
            plan.extend((p, folder, k) for k in range(1, n + 1))
    return plan


def _trial_rng(seed: int, participant: int, food: str, trial: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, participant, zlib.crc32(food.encode()), trial]))


def _prototypes(ref: pd.DataFrame, food_norm: str) -> pd.DataFrame:
    r = ref[ref["food_norm"] == food_norm]
    ok = r[(r["Grasp_Duration"] <= 3.0) & (r["Extraction_Duration"] <= 1.2)
           & (r["Pre_Grasp_Initial_Utensil_Transform_Translation_Z"] > 0.0)]
    return ok if len(ok) >= 3 else r


def _euler_rows(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return T[:3, 3], frames.file_euler_from_rotation(frames.rotation_of(T))[0]


class _Rig:
    """Camera and per-pixel rays, shared by all trials (the camera was fixed in the study)."""

    def __init__(self):
        self.cam = scene.default_camera()
        self.T_world_cam = scene.camera_pose(self.cam)
        R = self.T_world_cam[:3, :3]
        top = R @ np.array([0.0, -1.0, 0.0])          # image top, toward the participant
        top[1] = 0.0
        self.toward_participant = top / np.linalg.norm(top)

    def table_depth_at(self, u: float, v: float) -> float:
        d = self.T_world_cam[:3, :3] @ np.array([(u - self.cam.cx) / self.cam.fx, (v - self.cam.cy) / self.cam.fy, 1.0])
        return float((scene.TABLE_Y - self.T_world_cam[1, 3]) / d[1])


def build_trial(rig: _Rig, protos_by_food: dict, participant: int, food: str, trial_no: int, seed: int,
                long_dropout: bool, t0_ms: int, cfg: scene.SceneConfig = scene.SCENES["clean"]) -> SynthTrial:
    """One trial from its key. Every random draw comes from the trial's own generator, in a fixed order (scene,
    first frame, mouth, intent, clocks, path, dropouts, wrenches, pose noise, second frame): reordering the steps
    below changes every byte written."""
    rng = _trial_rng(seed, participant, food, trial_no)
    dt = 1.0 / cfg.pose_hz
    k_rate = cfg.pose_hz / 50.0       # sample counts below were set at 50 Hz
    food_norm = schema.normalise_food(food)
    t0 = t0_ms / 1000.0

    protos = protos_by_food[food_norm]
    proto = protos.iloc[int(rng.integers(len(protos)))]
    sc = _build_scene(rig, rng, food_norm, proto, cfg)
    bgr1, d16_1, depth_nf, labels = scene.render(sc, rng)
    food_frames = [truth.food_frame_from_ellipse(p.fit["ellipse"], rig.T_world_cam, rig.cam, rig.table_depth_at)
                   for p in sc.pieces]
    T_wf = food_frames[0][0]
    mouth = _mouth_position(rig, sc.plate_centre, rng)

    row = motion.intent_schema(proto, rng, T_wf, sc.pieces[0], float(sc.plate_centre[1]), dt)
    t_first = t0 + 0.004
    t_grid = _jittered_clock(t_first, int(round(1000 * k_rate)), dt, 0.0004, 0.001, rng)
    path = motion.build_path(row, T_wf, mouth, t_grid, t_first, rng, slow=long_dropout)
    t_stop = path["times"]["mouth"] + rng.uniform(1.0, 1.4)     # the recording stops soon after the bite
    n = int(np.searchsorted(t_grid, t_stop))
    t_all, pos_nf, rot_nf = t_grid[:n], path["pos"][:n], path["rot"][:n]

    # Tracking dropouts: short gaps anywhere; for the seeded few, one long gap inside the action.
    drop = _short_gaps(t_all, path["times"], k_rate, rng)
    if long_dropout:
        drop[_long_gap(t_all, pos_nf, rot_nf, mouth, rig, depth_nf, sc.plate_circle, k_rate, rng)] = True
    keep = ~drop
    keep[0] = True
    t_rec, pos_k, rot_k = t_all[keep], pos_nf[keep], rot_nf[keep]

    # Wrenches at 100 Hz from the trial start (which is also the first image's stamp).
    n_w = int((t_all[-1] - t0) / motion.DT_WRENCH) + 1
    t_w = _jittered_clock(t0, n_w, motion.DT_WRENCH, 0.0003, 0.0008, rng)
    F, Tq = motion.wrench_signal(t_w, path["times"], row, proto, rng)

    times, sp, max_gap = _recorded_truth(t_rec, pos_k, rot_k, t_w, F, Tq, T_wf, mouth, rig, depth_nf, sc.plate_circle)
    poses = _recorded_poses(t_rec, pos_k, rot_k, rng)
    wrenches = pd.DataFrame({"t": t_w, "fx": F[:, 0], "fy": F[:, 1], "fz": F[:, 2],
                             "tx": Tq[:, 0], "ty": Tq[:, 1], "tz": Tq[:, 2]})
    static = _static_transforms(rig, mouth)

    # Second image pair near the end, the target gone.
    bgr2, d16_2, _, _ = scene.render(sc, np.random.default_rng(rng.integers(2 ** 63)), skip_target=True)
    stamp1 = t0_ms * 1_000_000
    stamp2 = stamp1 + int(round((t_rec[-1] - 0.1 - t0) * 1000)) * 1_000_000
    images = [(stamp1, bgr1, d16_1), (stamp2, bgr2, d16_2)]

    tid = schema.trial_id(participant, food, trial_no)
    trial_end = max(t_w[-1], t_rec[-1], stamp2 * STAMP_UNIT)
    rel = {k: float(times[k] - t0) for k in ("start", "contact", "extraction", "end")}
    pt = path["times"]
    intent_rel = {"start": pt["move"] - t0, "contact": pt["contact"] - t0,
                  "extraction": pt["extraction"] - t0, "end": pt["end"] - t0}
    info = {"trial_id": tid, "max_gap_in_action_s": max_gap, "has_long_dropout": bool(max_gap >= 0.5),
            "food": food, "participant": participant, "trial": trial_no, "food_normalised": food_norm,
            "long_dropout_planned": bool(long_dropout), "n_gaps": int(np.sum(np.diff(t_rec) > 1.5 * dt)),
            "n_poses": len(t_rec), "n_wrenches": n_w, "stamp_unit": STAMP_UNIT,
            "plate_u": sc.plate_circle[0], "plate_v": sc.plate_circle[1], "plate_r": sc.plate_circle[2],
            "prototype_index": int(proto.name), "mouth_x": mouth[0], "mouth_y": mouth[1], "mouth_z": mouth[2]}
    truth_tables = {
        "schema_point": _paper_row(participant, food_norm, trial_no, t0, trial_end, rel, T_wf, sp),
        "intent": _intent_row(tid, row, t_w, F, Tq, pt, intent_rel),
        "segments": {"trial_id": tid, **rel, "trial_start": t0, **{f"intent_{k}": v for k, v in intent_rel.items()}},
        "foods": _food_rows(tid, sc.pieces, food_frames),
        "trial": info,
        "noise_free": {"t": t_rec, "pos": pos_k, "rot": rot_k, "T_world_food": T_wf, "mouth": mouth,
                       "phase": path["phase"][:n][keep]}}
    return SynthTrial(participant=participant, food=food, trial=trial_no, poses=poses, wrenches=wrenches,
                      static=static, images=images, stamp_unit=STAMP_UNIT, truth=truth_tables)


def _build_scene(rig: _Rig, rng: np.random.Generator, food_norm: str, proto: pd.Series,
                 cfg: scene.SceneConfig) -> scene.Scene:
    """The plate (jittered), the pieces with the target's axis from the prototype, glare spots, and (realistic
    scene) the clutter: everything the two first frames of a trial share."""
    cam, T_wc = rig.cam, rig.T_world_cam
    plate_centre = scene.PLATE_CENTRE + np.array([rng.uniform(-0.01, 0.01), 0.0, rng.uniform(-0.01, 0.01)])
    axis = _target_axis(proto, rng)
    if cfg.clean:
        pieces = scene.place_pieces(rng, food_norm, plate_centre, axis)
    else:
        pieces = scene.place_pieces_realistic(rng, food_norm, plate_centre, axis, cfg,
                                              lambda pts: scene.project(cam, T_wc, pts)[:, :2])
    u_p, v_p, _ = scene.project(cam, T_wc, plate_centre[None])[0]
    glare = [(u_p + rng.uniform(-70, 70), v_p + rng.uniform(-70, 70), rng.uniform(3, 7), rng.uniform(2, 5),
              rng.uniform(0, 180)) for _ in range(int(rng.integers(1, 3)))]
    sc = scene.Scene(cam=cam, T_world_cam=T_wc, plate_centre=plate_centre, pieces=pieces, glare=glare,
                     cfg=None if cfg.clean else cfg)
    if not cfg.clean:
        sc.clutter = scene.place_clutter(np.random.default_rng(rng.integers(2 ** 63)), sc, cfg)
    return sc


def _target_axis(proto: pd.Series, rng: np.random.Generator) -> np.ndarray:
    """Unit horizontal world direction of the target's major axis: the prototype's food yaw (perturbed), kept away
    from the pi-symmetry boundary of the image-angle rule so the truth's yaw is unambiguous."""
    theta = float(proto["Food_Reference_Frame_Rotation_Z"]) + rng.normal(0, 0.15)
    r = float(np.clip(np.mod(scene.CAMERA_YAW - theta, 2 * np.pi), np.pi + 0.25, 2 * np.pi - 0.25))
    R_wf_design = scene.camera_rotation() * Rotation.from_euler("x", np.pi) * Rotation.from_euler("z", -r)
    axis = R_wf_design.apply([1.0, 0.0, 0.0])
    axis[1] = 0.0
    return axis / np.linalg.norm(axis)


def _mouth_position(rig: _Rig, plate_centre: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """World position of the participant's mouth: MOUTH_OFFSET from the plate toward the participant, jittered."""
    mouth = plate_centre.copy()
    mouth[1] = scene.TABLE_Y
    mouth += rig.toward_participant * MOUTH_OFFSET[0] + np.array([0.0, MOUTH_OFFSET[1], 0.0])
    mouth += np.array([rng.uniform(-0.03, 0.03), rng.uniform(-0.02, 0.02), rng.uniform(-0.02, 0.02)])
    return mouth


def _jittered_clock(t_first: float, n: int, dt: float, sd: float, clip: float, rng: np.random.Generator) -> np.ndarray:
    """n sample times from t_first every dt, each after the first jittered by N(0, sd) clipped to +-clip (a sensor
    clock), rounded to the microsecond as the files store them."""
    jitter = np.concatenate([[0.0], np.clip(rng.normal(0, sd, n - 1), -clip, clip)])
    return np.round(t_first + np.arange(n) * dt + jitter, 6)


def _short_gaps(t_all: np.ndarray, pt: dict, k_rate: float, rng: np.random.Generator) -> np.ndarray:
    """Which samples a brief tracking loss drops: up to three gaps (<= 0.2 s) anywhere but on the start peak and the
    other phase boundaries, where a missing sample would move a documented boundary by the length of the gap."""
    n = len(t_all)
    drop = np.zeros(n, bool)
    quiet = ((t_all > pt["move"] - 0.4) & (t_all < pt["move"] + 0.9))
    for k in ("contact", "extraction", "end"):
        quiet |= np.abs(t_all - pt[k]) < 0.12
    for _ in range(int(rng.integers(0, 4))):
        a, m = int(rng.integers(5, n - 15)), int(rng.integers(1, int(round(9 * k_rate))))
        g2 = int(round(2 * k_rate))
        span, near = slice(a, a + m), slice(max(a - g2, 0), a + m + g2)
        if not quiet[span].any() and not drop[near].any():      # separate gaps stay separate (<= 0.2 s)
            drop[span] = True
    return drop


def _long_gap(t_all, pos_nf, rot_nf, mouth, rig: _Rig, depth_nf, plate_circle, k_rate: float,
              rng: np.random.Generator) -> slice:
    """The seeded few's long tracking loss: 0.82-0.98 s of missing samples, before contact if it fits, else in the
    grasp/extraction, so the contact itself stays observable; the 0.5 s tracking-loss rule must exclude the trial
    either way. Placed against the rules' boundaries on the full noise-free path."""
    s_full, _ = truth.smooth(t_all, pos_nf, rot_nf)
    ft = truth.segment_times(t_all, s_full, pos_nf, mouth, rig.T_world_cam, rig.cam, depth_nf, plate_circle)
    L = int(rng.integers(int(round(40 * k_rate)), int(round(45 * k_rate))))
    c2, c3, c6 = (int(round(c * k_rate)) for c in (2, 3, 6))
    spans = [(ft["start_i"] + c2, ft["contact_i"] - c6 - L), (ft["contact_i"] + c3, ft["end_i"] - c2 - L)]
    fits = [(lo, hi) for lo, hi in spans if hi >= lo]
    lo, hi = fits[0] if fits else (ft["start_i"] + c2, max(ft["start_i"] + c2, ft["end_i"] - c2 - L))
    a = int(rng.integers(lo, hi + 1))
    return slice(a, a + L)


def _recorded_truth(t_rec, pos_k, rot_k, t_w, F, Tq, T_wf, mouth, rig: _Rig, depth_nf, plate_circle):
    """The documented rules on the noise-free path at the recorded times: (segment times, schema point, largest gap
    between recorded poses inside the action)."""
    pos_s, rot_s = truth.smooth(t_rec, pos_k, rot_k)
    times = truth.segment_times(t_rec, pos_s, pos_k, mouth, rig.T_world_cam, rig.cam, depth_nf, plate_circle)
    sp = truth.schema_point(t_rec, pos_s, rot_s, t_w, F, Tq, T_wf, times)
    in_action = (t_rec >= times["start"]) & (t_rec <= times["end"])
    gaps = np.diff(t_rec)[in_action[1:]]
    return times, sp, float(gaps.max()) if len(gaps) else float("nan")


def _recorded_poses(t_rec, pos_k, rot_k, rng: np.random.Generator) -> pd.DataFrame:
    """The poses table as the mocap wrote it: ~1 mm, ~0.5 deg noise; dataset fork-tip convention, file Euler angles."""
    pos_noisy = pos_k + rng.normal(0, 0.001, pos_k.shape)
    rot_noisy = rot_k * Rotation.from_rotvec(rng.normal(0, np.radians(0.5), (len(t_rec), 3)))
    eul = frames.file_euler_from_rotation(frames.dataset_fork_rotation(rot_noisy))
    return pd.DataFrame({"t": t_rec, "x": pos_noisy[:, 0], "y": pos_noisy[:, 1], "z": pos_noisy[:, 2],
                         "roll": eul[:, 0], "pitch": eul[:, 1], "yaw": eul[:, 2]})


def _static_transforms(rig: _Rig, mouth: np.ndarray) -> pd.DataFrame:
    """The trial's static frames: the camera, the F/T sensor on the fork tip, and the mouth facing the plate."""
    toward = rig.toward_participant
    T_mouth = frames.make_transforms(mouth, Rotation.from_euler("y", np.arctan2(toward[0], toward[2]) + np.pi))[0]
    statics = []
    for parent, child, T in [("world", "camera_color_optical_frame", rig.T_world_cam),
                             ("fork_tip", "ft_sensor", frames.make_transforms([0.003, 0.0013, -0.065], Rotation.identity())[0]),
                             ("world", "MouthBody", T_mouth)]:
        tr, e = _euler_rows(T)
        statics.append({"parent": parent, "child": child, "x": tr[0], "y": tr[1], "z": tr[2],
                        "roll": e[0], "pitch": e[1], "yaw": e[2]})
    return pd.DataFrame(statics)


def _paper_row(participant: int, food_norm: str, trial_no: int, trial_start: float, trial_end: float, rel: dict,
               T_wf: np.ndarray, sp: dict) -> dict:
    """The truth in the paper CSV's columns, as the project's schema_points: Save Timestamp = trial start (no wall
    clock), Food normalised."""
    food_t = T_wf[:3, 3]
    food_r = frames.xyz_euler(frames.rotation_of(T_wf))[0]
    row = {"Save Timestamp": trial_start, "Participant": participant, "Food": food_norm,
           "Trial": trial_no, "Trial_Start_Time": trial_start,
           "Action_Start_Time": rel["start"], "Action_Contact_Time": rel["contact"],
           "Action_Extraction_Time": rel["extraction"], "Action_End_Time": rel["end"],
           "Trial_Duration": trial_end - trial_start}
    row.update(zip(schema.FOOD_FRAME_COLUMNS, list(food_t) + list(food_r)))
    row.update(sp)
    return row


def _intent_row(tid: str, row: dict, t_w, F, Tq, pt: dict, intent_rel: dict) -> dict:
    """The executed schema point. Its thresholds are the prototype's; restate them from the written signal over the
    intended phases (half the peak, as the rules define them)."""
    fmag, tmag = np.linalg.norm(F, axis=1), np.linalg.norm(Tq, axis=1)
    pre = (t_w >= pt["move"]) & (t_w <= pt["contact"])
    g = (t_w >= pt["contact"]) & (t_w <= pt["extraction"])
    return {"trial_id": tid, **{c: row[c] for c in schema.SCHEMA_COLUMNS},
            "Pre_Grasp_Force_Threshold": 0.5 * fmag[pre].max(), "Grasp_Force_Threshold": 0.5 * fmag[g].max(),
            "Grasp_Torque_Threshold": 0.5 * tmag[g].max(),
            **{f"{k}_time": v for k, v in intent_rel.items()}}


def _food_rows(tid: str, pieces: list, food_frames: list) -> list[dict]:
    """One foods.csv row per piece: its food frame, image ellipse and size."""
    foods = []
    for k, (p, (T, ang)) in enumerate(zip(pieces, food_frames)):
        (eu, ev), (ew, eh), _ = p.fit["ellipse"]
        foods.append({"trial_id": tid, "item": k, "is_target": bool(p.is_target),
                      "x": T[0, 3], "y": T[1, 3], "z": T[2, 3],
                      "yaw": float(frames.xyz_euler(frames.rotation_of(T))[0][2]), "image_angle": ang,
                      "u": eu, "v": ev, "major_radius": p.a, "minor_radius": p.b, "height": p.h,
                      "rect_area_px": float(p.fit["rect"][1][0] * p.fit["rect"][1][1])})
    return foods


def scene_config(scene_name="realistic", pose_hz: float | None = None) -> scene.SceneConfig:
    """The named scene (realistic | clean, or a SceneConfig), with its pose rate overridden when pose_hz is given."""
    import dataclasses
    cfg = scene.SceneConfig.named(scene_name)
    if pose_hz is not None:
        if not (np.isfinite(pose_hz) and 10 <= pose_hz <= 1000):
            raise ValueError(f"pose_hz must be in [10, 1000] Hz, got {pose_hz!r}")
        cfg = dataclasses.replace(cfg, pose_hz=float(pose_hz))
    return cfg


def _trial_keys(size: str, seed: int, reference_csv: Path | None, limit: int | None, cfg):
    """(rig, prototypes by food, [(participant, food, trial, long dropout, start ms)]) of a size: what build_trial
    needs besides the seed and the scene, one key a trial."""
    ref = load_reference(reference_csv)
    rig = _Rig()
    master = np.random.default_rng(np.random.SeedSequence([seed, 7919]))
    plan = trial_plan(size, ref, master)
    n_long = max(1, int(round(LONG_DROPOUT_FRACTION * len(plan))))
    long_set = set(master.permutation(len(plan))[:n_long].tolist())
    # Trials follow one another through the study: 25-40 s apart, whole milliseconds.
    starts = BASE_TIME_MS + np.cumsum(master.integers(25_000, 40_000, len(plan)))
    protos = {f: _prototypes(ref, f) for f in sorted(ref["food_norm"].unique())}
    keys = [(p, f, k, i in long_set, int(starts[i])) for i, (p, f, k) in enumerate(plan[:limit])]
    return rig, protos, keys


def generate_trials(size: str = "default", seed: int = 0, reference_csv: Path | None = None,
                    limit: int | None = None, scene_name="realistic",
                    pose_hz: float | None = None) -> tuple[Camera, Iterator[SynthTrial]]:
    """The camera and a lazy iterator over the trials of a size; the same (size, seed, scene, rate) gives the same
    trials (each trial is seeded by its own key, so `limit` only truncates the list)."""
    cfg = scene_config(scene_name, pose_hz)
    rig, protos, keys = _trial_keys(size, seed, reference_csv, limit, cfg)
    return rig.cam, (build_trial(rig, protos, p, f, k, seed, long, t0, cfg) for p, f, k, long, t0 in keys)


def _write_trials(out_dir: Path, fmt: str, rig, protos, keys, seed: int, cfg) -> list[dict]:
    """Build and write the trials of `keys` (each its own files); their ground truth, in key order."""
    if fmt == "mcap":
        from stages.common.synth import mcap_writer
    else:
        from stages.common.synth import csv_writer
    kept = []
    for p, f, k, long, t0 in keys:
        tr = build_trial(rig, protos, p, f, k, seed, long, t0, cfg)
        if fmt == "csv":
            csv_writer.write_trial(out_dir, tr)
        else:
            path = out_dir / f"subject{tr.participant}_{tr.food}" / f"{tr.trial}.mcap"
            path.parent.mkdir(parents=True, exist_ok=True)
            mcap_writer.write_trial(path, tr, rig.cam)
        kept.append({k: v for k, v in tr.truth.items() if k != "noise_free"})
    return kept


GT_FILES = ("schema_points.csv", "segments.csv", "foods.csv", "trials.csv", "schema_intent.csv")


def write_ground_truth(out_dir: Path, trials: list[dict]) -> None:
    gt = Path(out_dir) / "ground_truth"
    gt.mkdir(parents=True, exist_ok=True)
    sp = pd.DataFrame([t["schema_point"] for t in trials])
    sp.insert(0, "trial_id", [t["trial"]["trial_id"] for t in trials])
    sp = sp[["trial_id"] + schema.PAPER_COLUMNS]
    sp.to_csv(gt / "schema_points.csv", index=False)
    pd.DataFrame([t["segments"] for t in trials]).to_csv(gt / "segments.csv", index=False)
    pd.DataFrame([f for t in trials for f in t["foods"]]).to_csv(gt / "foods.csv", index=False)
    pd.DataFrame([t["trial"] for t in trials]).to_csv(gt / "trials.csv", index=False)
    pd.DataFrame([t["intent"] for t in trials]).to_csv(gt / "schema_intent.csv", index=False)


def synthesize(out_dir, size: str = "default", seed: int = 0, fmt: str = "csv",
               progress: Callable[[int, int, str], None] | None = None, reference_csv: Path | None = None,
               limit: int | None = None, scene: str = "realistic", pose_hz: float | None = None,
               workers: int | None = None) -> dict:
    """Write a synthetic dataset to out_dir (fmt "csv": the published layout; "mcap": one MCAP per trial) and its
    ground truth to out_dir/ground_truth/. Returns a summary.

    scene: "realistic" (default: depth holes on the plate, a hand on the rim, the marker fork and its cable, tape,
    a mat, far background, a napkin, irregular touching chunks, poses at 110 Hz) or "clean" (the earlier scene, 50 Hz
    poses, byte-identical to what earlier versions wrote); pose_hz overrides the scene's pose rate.
    workers: threads that build and write trials (default: the machine's cores; 1 = one after another). A trial is
    seeded by its own key and writes only its own files, so the bytes do not depend on how many there are."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if fmt not in ("csv", "mcap"):
        raise ValueError(f"unknown fmt {fmt!r} (csv | mcap)")
    tic = _time.perf_counter()
    cfg = scene_config(scene, pose_hz)
    rig, protos, keys = _trial_keys(size, seed, reference_csv, limit, cfg)
    if fmt == "csv":
        from stages.common.synth import csv_writer
        csv_writer.write_camera(out_dir, rig.cam)
    kept = _write_all(out_dir, fmt, rig, protos, keys, seed, cfg, workers or os.cpu_count() or 1, progress)
    write_ground_truth(out_dir, kept)
    info = pd.DataFrame([t["trial"] for t in kept])
    return {
        "out_dir": str(out_dir), "size": size, "seed": seed, "fmt": fmt, "scene": cfg.name, "pose_hz": cfg.pose_hz,
        "trials": len(kept),
        "participants": int(info["participant"].nunique()), "foods": int(info["food_normalised"].nunique()),
        "long_dropout_trials": int(info["has_long_dropout"].sum()), "stamp_unit": STAMP_UNIT,
        "bytes": int(sum(f.stat().st_size for f in out_dir.rglob("*") if f.is_file())),
        "seconds": round(_time.perf_counter() - tic, 2),
    }


def _write_all(out_dir, fmt, rig, protos, keys, seed, cfg, workers: int, progress) -> list[dict]:
    """Every trial built and written, in chunks of consecutive keys: one after another, or on `workers` threads
    (dask's threaded scheduler: the image drawing and encoding in OpenCV and NumPy release the GIL) when each gets a
    few chunks; progress(done, total, trial_id) as chunks finish."""
    n = len(keys)
    chunk = max(1, min(16, -(-n // (4 * workers))))
    chunks = [keys[i:i + chunk] for i in range(0, n, chunk)]
    done = [0]

    def finished(part: list[dict]) -> None:
        for t in part:
            done[0] += 1
            if progress:
                progress(done[0], n, t["trial"]["trial_id"])

    if workers <= 1 or len(chunks) < 2 * workers:
        out = []
        for c in chunks:
            out.append(_write_trials(out_dir, fmt, rig, protos, c, seed, cfg))
            finished(out[-1])
        return [t for part in out for t in part]
    import dask
    from dask.callbacks import Callback

    tasks = [dask.delayed(_write_trials, pure=False)(out_dir, fmt, rig, protos, c, seed, cfg) for c in chunks]
    ours = {t.key for t in tasks}   # the graph has other keys too (the arguments dask wraps)

    class _Progress(Callback):
        def _posttask(self, key, result, dsk, state, worker_id):
            if key in ours:
                finished(result)

    with _Progress():
        parts = dask.compute(*tasks, scheduler="threads", num_workers=workers)
    return [t for part in parts for t in part]
