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

Sizes: "default" = 3 participants x 5 foods x 2 trials (30; two folder spellings are aliases: chicken, mashedpotato);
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
DEFAULT_PARTICIPANTS = [1, 2, 3]
DEFAULT_TRIALS = 2
MOUTH_OFFSET = (0.40, 0.42)     # horizontal distance toward the participant, height above the table (m)


def load_reference(path: Path | None = None) -> pd.DataFrame:
    path = Path(path) if path else reference.path("action_schema_data.csv")
    df = pd.read_csv(path)
    df["food_norm"] = df["Food"].map(schema.normalise_food)
    return df


def trial_plan(size: str, ref: pd.DataFrame, rng: np.random.Generator) -> list[tuple[int, str, int]]:
    """(participant, food folder spelling, trial number) for every trial of a size."""
    if size == "default":
        return [(p, f, k) for p in DEFAULT_PARTICIPANTS for f in DEFAULT_FOODS for k in range(1, DEFAULT_TRIALS + 1)]
    if size != "paper":
        raise ValueError(f"unknown size {size!r} (default | paper)")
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
    rng = _trial_rng(seed, participant, food, trial_no)
    dt = 1.0 / cfg.pose_hz
    k_rate = cfg.pose_hz / 50.0       # sample counts below were set at 50 Hz
    food_norm = schema.normalise_food(food)
    cam, T_wc = rig.cam, rig.T_world_cam
    t0 = t0_ms / 1000.0

    protos = protos_by_food[food_norm]
    proto = protos.iloc[int(rng.integers(len(protos)))]
    plate_centre = scene.PLATE_CENTRE + np.array([rng.uniform(-0.01, 0.01), 0.0, rng.uniform(-0.01, 0.01)])

    # Target's major axis from the prototype's food yaw, kept away from the pi-symmetry boundary of the rule.
    theta = float(proto["Food_Reference_Frame_Rotation_Z"]) + rng.normal(0, 0.15)
    r = float(np.clip(np.mod(scene.CAMERA_YAW - theta, 2 * np.pi), np.pi + 0.25, 2 * np.pi - 0.25))
    R_wf_design = scene.camera_rotation() * Rotation.from_euler("x", np.pi) * Rotation.from_euler("z", -r)
    axis = R_wf_design.apply([1.0, 0.0, 0.0])
    axis[1] = 0.0
    axis /= np.linalg.norm(axis)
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
    bgr1, d16_1, depth_nf, labels = scene.render(sc, rng)

    food_frames = [truth.food_frame_from_ellipse(p.fit["ellipse"], T_wc, cam, rig.table_depth_at) for p in pieces]
    T_wf, food_angle = food_frames[0]

    mouth = plate_centre.copy()
    mouth[1] = scene.TABLE_Y
    mouth += rig.toward_participant * MOUTH_OFFSET[0] + np.array([0.0, MOUTH_OFFSET[1], 0.0])
    mouth += np.array([rng.uniform(-0.03, 0.03), rng.uniform(-0.02, 0.02), rng.uniform(-0.02, 0.02)])

    row = motion.intent_schema(proto, rng, T_wf, pieces[0], float(plate_centre[1]), dt)
    t_first = t0 + 0.004
    n_grid = int(round(1000 * k_rate))
    t_grid = np.round(t_first + np.arange(n_grid) * dt
                      + np.concatenate([[0.0], np.clip(rng.normal(0, 0.0004, n_grid - 1), -0.001, 0.001)]), 6)
    path = motion.build_path(row, T_wf, mouth, t_grid, t_first, rng, slow=long_dropout)
    t_stop = path["times"]["mouth"] + rng.uniform(1.0, 1.4)
    n = int(np.searchsorted(t_grid, t_stop))
    t_all, pos_nf, rot_nf = t_grid[:n], path["pos"][:n], path["rot"][:n]

    # Tracking dropouts: short gaps anywhere; for the seeded few, one long gap inside the action.
    drop = np.zeros(n, bool)
    pt = path["times"]
    # Short gaps (<= 0.2 s) anywhere but on the start peak and the other phase boundaries, where a missing sample
    # would move a documented boundary by the length of the gap.
    quiet = ((t_all > pt["move"] - 0.4) & (t_all < pt["move"] + 0.9))
    for k in ("contact", "extraction", "end"):
        quiet |= np.abs(t_all - pt[k]) < 0.12
    for _ in range(int(rng.integers(0, 4))):
        a, m = int(rng.integers(5, n - 15)), int(rng.integers(1, int(round(9 * k_rate))))
        g2 = int(round(2 * k_rate))
        span, near = slice(a, a + m), slice(max(a - g2, 0), a + m + g2)
        if not quiet[span].any() and not drop[near].any():      # separate gaps stay separate (<= 0.2 s)
            drop[span] = True
    if long_dropout:
        s_full, r_full = truth.smooth(t_all, pos_nf, rot_nf)
        ft = truth.segment_times(t_all, s_full, pos_nf, mouth, T_wc, cam, depth_nf, sc.plate_circle)
        # Missing samples: a gap of 0.82-0.98 s, before contact if it fits, else in the grasp/extraction, so the
        # contact itself stays observable; the 0.5 s tracking-loss rule must exclude the trial either way.
        L = int(rng.integers(int(round(40 * k_rate)), int(round(45 * k_rate))))
        c2, c3, c6 = (int(round(c * k_rate)) for c in (2, 3, 6))
        spans = [(ft["start_i"] + c2, ft["contact_i"] - c6 - L), (ft["contact_i"] + c3, ft["end_i"] - c2 - L)]
        fits = [(lo, hi) for lo, hi in spans if hi >= lo]
        lo, hi = fits[0] if fits else (ft["start_i"] + c2, max(ft["start_i"] + c2, ft["end_i"] - c2 - L))
        a = int(rng.integers(lo, hi + 1))
        drop[a:a + L] = True
    keep = ~drop
    keep[0] = True
    t_rec = t_all[keep]

    # Wrenches at 100 Hz from the trial start (which is also the first image's stamp).
    n_w = int((t_all[-1] - t0) / motion.DT_WRENCH) + 1
    t_w = np.round(t0 + np.arange(n_w) * motion.DT_WRENCH
                   + np.concatenate([[0.0], np.clip(rng.normal(0, 0.0003, n_w - 1), -0.0008, 0.0008)]), 6)
    F, Tq = motion.wrench_signal(t_w, path["times"], row, proto, rng)

    # Truth: the documented rules on the noise-free path at the recorded times.
    pos_k, rot_k = pos_nf[keep], rot_nf[keep]
    pos_s, rot_s = truth.smooth(t_rec, pos_k, rot_k)
    times = truth.segment_times(t_rec, pos_s, pos_k, mouth, T_wc, cam, depth_nf, sc.plate_circle)
    sp = truth.schema_point(t_rec, pos_s, rot_s, t_w, F, Tq, T_wf, times)
    in_action = (t_rec >= times["start"]) & (t_rec <= times["end"])
    gaps = np.diff(t_rec)[in_action[1:]]
    max_gap = float(gaps.max()) if len(gaps) else float("nan")

    # Recorded poses: ~1 mm, ~0.5 deg noise; dataset fork-tip convention, file Euler angles.
    pos_noisy = pos_k + rng.normal(0, 0.001, pos_k.shape)
    rot_noisy = rot_k * Rotation.from_rotvec(rng.normal(0, np.radians(0.5), (len(t_rec), 3)))
    eul = frames.file_euler_from_rotation(frames.dataset_fork_rotation(rot_noisy))
    poses = pd.DataFrame({"t": t_rec, "x": pos_noisy[:, 0], "y": pos_noisy[:, 1], "z": pos_noisy[:, 2],
                          "roll": eul[:, 0], "pitch": eul[:, 1], "yaw": eul[:, 2]})
    wrenches = pd.DataFrame({"t": t_w, "fx": F[:, 0], "fy": F[:, 1], "fz": F[:, 2],
                             "tx": Tq[:, 0], "ty": Tq[:, 1], "tz": Tq[:, 2]})

    T_mouth = frames.make_transforms(mouth, Rotation.from_euler("y", np.arctan2(rig.toward_participant[0], rig.toward_participant[2]) + np.pi))[0]
    statics = []
    for parent, child, T in [("world", "camera_color_optical_frame", T_wc),
                             ("fork_tip", "ft_sensor", frames.make_transforms([0.003, 0.0013, -0.065], Rotation.identity())[0]),
                             ("world", "MouthBody", T_mouth)]:
        tr, e = _euler_rows(T)
        statics.append({"parent": parent, "child": child, "x": tr[0], "y": tr[1], "z": tr[2],
                        "roll": e[0], "pitch": e[1], "yaw": e[2]})
    static = pd.DataFrame(statics)

    # Second image pair near the end, the target gone.
    bgr2, d16_2, _, _ = scene.render(sc, np.random.default_rng(rng.integers(2 ** 63)), skip_target=True)
    stamp1 = t0_ms * 1_000_000
    stamp2 = stamp1 + int(round((t_rec[-1] - 0.1 - t0) * 1000)) * 1_000_000
    images = [(stamp1, bgr1, d16_1), (stamp2, bgr2, d16_2)]

    trial_start = t0
    trial_end = max(t_w[-1], t_rec[-1], stamp2 * STAMP_UNIT)
    tid = schema.trial_id(participant, food, trial_no)
    rel = {k: float(times[k] - trial_start) for k in ("start", "contact", "extraction", "end")}
    intent_rel = {"start": pt["move"] - trial_start, "contact": pt["contact"] - trial_start,
                  "extraction": pt["extraction"] - trial_start, "end": pt["end"] - trial_start}
    food_t = T_wf[:3, 3]
    food_r = frames.xyz_euler(frames.rotation_of(T_wf))[0]
    # As the project's schema_points: Save Timestamp = trial start (no wall clock), Food normalised.
    paper_row = {"Save Timestamp": trial_start, "Participant": participant, "Food": food_norm,
                 "Trial": trial_no, "Trial_Start_Time": trial_start,
                 "Action_Start_Time": rel["start"], "Action_Contact_Time": rel["contact"],
                 "Action_Extraction_Time": rel["extraction"], "Action_End_Time": rel["end"],
                 "Trial_Duration": trial_end - trial_start}
    paper_row.update(zip(schema.FOOD_FRAME_COLUMNS, list(food_t) + list(food_r)))
    paper_row.update(sp)
    # The intent's thresholds are the prototype's; restate them from the written signal over the intended phases.
    fmag, tmag = np.linalg.norm(F, axis=1), np.linalg.norm(Tq, axis=1)
    pre = (t_w >= pt["move"]) & (t_w <= pt["contact"])
    g = (t_w >= pt["contact"]) & (t_w <= pt["extraction"])
    intent_row = {"trial_id": tid, **{c: row[c] for c in schema.SCHEMA_COLUMNS},
                  "Pre_Grasp_Force_Threshold": 0.5 * fmag[pre].max(), "Grasp_Force_Threshold": 0.5 * fmag[g].max(),
                  "Grasp_Torque_Threshold": 0.5 * tmag[g].max(),
                  **{f"{k}_time": v for k, v in intent_rel.items()}}

    foods = []
    for k, (p, (T, ang)) in enumerate(zip(pieces, food_frames)):
        (eu, ev), (ew, eh), _ = p.fit["ellipse"]
        foods.append({"trial_id": tid, "item": k, "is_target": bool(p.is_target),
                      "x": T[0, 3], "y": T[1, 3], "z": T[2, 3],
                      "yaw": float(frames.xyz_euler(frames.rotation_of(T))[0][2]), "image_angle": ang,
                      "u": eu, "v": ev, "major_radius": p.a, "minor_radius": p.b, "height": p.h,
                      "rect_area_px": float(p.fit["rect"][1][0] * p.fit["rect"][1][1])})
    n_short = int(np.sum(np.diff(t_rec) > 1.5 * dt))
    info = {"trial_id": tid, "max_gap_in_action_s": max_gap, "has_long_dropout": bool(max_gap >= 0.5),
            "food": food, "participant": participant, "trial": trial_no, "food_normalised": food_norm,
            "long_dropout_planned": bool(long_dropout), "n_gaps": n_short, "n_poses": len(t_rec),
            "n_wrenches": n_w, "stamp_unit": STAMP_UNIT, "plate_u": sc.plate_circle[0], "plate_v": sc.plate_circle[1],
            "plate_r": sc.plate_circle[2], "prototype_index": int(proto.name),
            "mouth_x": mouth[0], "mouth_y": mouth[1], "mouth_z": mouth[2]}
    segments = {"trial_id": tid, **rel, "trial_start": trial_start,
                **{f"intent_{k}": v for k, v in intent_rel.items()}}
    return SynthTrial(participant=participant, food=food, trial=trial_no, poses=poses, wrenches=wrenches,
                      static=static, images=images, stamp_unit=STAMP_UNIT,
                      truth={"schema_point": paper_row, "intent": intent_row, "segments": segments,
                             "foods": foods, "trial": info,
                             "noise_free": {"t": t_rec, "pos": pos_k, "rot": rot_k, "T_world_food": T_wf,
                                            "mouth": mouth, "phase": path["phase"][:n][keep]}})


def scene_config(scene_name="realistic", pose_hz: float | None = None) -> scene.SceneConfig:
    """The named scene (realistic | clean, or a SceneConfig), with its pose rate overridden when pose_hz is given."""
    import dataclasses
    cfg = scene.SceneConfig.named(scene_name)
    if pose_hz is not None:
        if not (np.isfinite(pose_hz) and 10 <= pose_hz <= 1000):
            raise ValueError(f"pose_hz must be in [10, 1000] Hz, got {pose_hz!r}")
        cfg = dataclasses.replace(cfg, pose_hz=float(pose_hz))
    return cfg


def generate_trials(size: str = "default", seed: int = 0, reference_csv: Path | None = None,
                    limit: int | None = None, scene_name="realistic",
                    pose_hz: float | None = None) -> tuple[Camera, Iterator[SynthTrial]]:
    """The camera and a lazy iterator over the trials of a size; the same (size, seed, scene, rate) gives the same
    trials (each trial is seeded by its own key, so `limit` only truncates the list)."""
    cfg = scene_config(scene_name, pose_hz)
    ref = load_reference(reference_csv)
    rig = _Rig()
    master = np.random.default_rng(np.random.SeedSequence([seed, 7919]))
    plan = trial_plan(size, ref, master)
    n_long = max(1, int(round(LONG_DROPOUT_FRACTION * len(plan))))
    long_set = set(master.permutation(len(plan))[:n_long].tolist())
    # Trials follow one another through the study: 25-40 s apart, whole milliseconds.
    starts = BASE_TIME_MS + np.cumsum(master.integers(25_000, 40_000, len(plan)))

    protos = {f: _prototypes(ref, f) for f in sorted(ref["food_norm"].unique())}

    def it():
        for i, (p, f, k) in enumerate(plan[:limit]):
            yield build_trial(rig, protos, p, f, k, seed, i in long_set, int(starts[i]), cfg)

    return rig.cam, it()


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
               limit: int | None = None, scene: str = "realistic", pose_hz: float | None = None) -> dict:
    """Write a synthetic dataset to out_dir (fmt "csv": the published layout; "mcap": one MCAP per trial) and its
    ground truth to out_dir/ground_truth/. Returns a summary.

    scene: "realistic" (default: depth holes on the plate, a hand on the rim, the marker fork and its cable, tape,
    a mat, far background, a napkin, irregular touching chunks, poses at 110 Hz) or "clean" (the earlier scene, 50 Hz
    poses, byte-identical to what earlier versions wrote); pose_hz overrides the scene's pose rate."""
    from stages.common.synth import csv_writer
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if fmt not in ("csv", "mcap"):
        raise ValueError(f"unknown fmt {fmt!r} (csv | mcap)")
    if fmt == "mcap":
        from stages.common.synth import mcap_writer
    tic = _time.perf_counter()
    cfg = scene_config(scene, pose_hz)
    cam, trials = generate_trials(size, seed, reference_csv, limit, cfg)
    if fmt == "csv":
        csv_writer.write_camera(out_dir, cam)
    kept = []
    n_total = len(trial_plan(size, load_reference(reference_csv), None)[:limit])
    for i, tr in enumerate(trials):
        if fmt == "csv":
            csv_writer.write_trial(out_dir, tr)
        else:
            path = out_dir / f"subject{tr.participant}_{tr.food}" / f"{tr.trial}.mcap"
            path.parent.mkdir(parents=True, exist_ok=True)
            mcap_writer.write_trial(path, tr, cam)
        kept.append({k: v for k, v in tr.truth.items() if k != "noise_free"})
        if progress:
            progress(i + 1, n_total, tr.trial_id)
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
