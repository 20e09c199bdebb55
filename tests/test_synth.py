"""The synthetic generator: determinism, conformance to the published layout, and ground truth that the documented
rules can recover from what was written (the published dataset's layout and the released extraction rules)."""
from __future__ import annotations

import csv
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
from scipy.ndimage import median_filter

from stages.common.synth import generate, synthesize
from stages import reference
from stages.common import frames, schema

REF_CSV = reference.path("action_schema_data.csv")


@pytest.fixture(scope="module")
def data(synth_raw):
    """The session's small dataset (conftest: synthesize(size="small", seed=0)) and its summary, restated from
    the ground truth as synthesize() computes it (one synthesis per session, not two)."""
    out = synth_raw
    gt = {n: pd.read_csv(out / "ground_truth" / n) for n in generate.GT_FILES}
    info = gt["trials.csv"]
    summary = {"trials": len(info), "participants": int(info["participant"].nunique()),
               "foods": int(info["food_normalised"].nunique()), "long_dropout_trials": int(info["has_long_dropout"].sum())}
    return out, summary, gt


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.reader(f))


def _static(path):
    rows = _rows(path)
    return {(r[0], r[1]): np.array([float(v) for v in r[2:8]]) for r in rows[1:]}


def _T(vals):
    return frames.make_transforms(vals[:3], frames.rotation_from_file_euler(*vals[3:]))[0]


def _camera(out):
    r = _rows(out / "camera_intrinsics.csv")[1]
    return int(r[1]), int(r[2]), float(r[4]), float(r[5]), float(r[6]), float(r[7])


def _poses(path):
    df = pd.read_csv(path)
    df.columns = ["t", "fx", "fy", "fz", "tx", "ty", "tz", "x", "y", "z", "roll", "pitch", "yaw"]
    return df


def test_summary_and_sizes(data):
    out, summary, gt = data
    assert summary["trials"] == len(gt["trials.csv"]) == 30
    assert summary["participants"] == 3 and summary["foods"] == 5
    assert 1 <= summary["long_dropout_trials"] <= 4
    assert set(gt["schema_points.csv"].columns) == {"trial_id", *schema.PAPER_COLUMNS}


def test_deterministic_bytes(tmp_path):
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    synthesize(a, seed=3, limit=3)
    synthesize(b, seed=3, limit=3)
    synthesize(c, seed=4, limit=3)
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    assert len(files) > 10
    for f in files:
        assert (a / f).read_bytes() == (b / f).read_bytes(), f
    assert (a / "ground_truth" / "schema_points.csv").read_bytes() != (c / "ground_truth" / "schema_points.csv").read_bytes()


def test_parallel_synthesis_writes_the_same_bytes(tmp_path):
    """Trials built on several threads (chunks finishing in any order) give the bytes of one after another, ground
    truth included, and progress counts every trial once."""
    serial, threaded = tmp_path / "serial", tmp_path / "threaded"
    synthesize(serial, seed=5, limit=12, workers=1)
    seen = []
    synthesize(threaded, seed=5, limit=12, workers=3, progress=lambda done, total, tid: seen.append((done, total, tid)))
    assert [d for d, _, _ in seen] == list(range(1, 13)) and {t for _, t, _ in seen} == {12}
    assert len({tid for _, _, tid in seen}) == 12
    files = sorted(p.relative_to(serial) for p in serial.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(threaded) for p in threaded.rglob("*") if p.is_file()) and len(files) > 40
    for f in files:
        assert (serial / f).read_bytes() == (threaded / f).read_bytes(), f


def test_layout_conformance(data):
    out, _, gt = data
    rows = _rows(out / "camera_intrinsics.csv")
    assert rows[0][0] == "Frame ID" and len(rows) == 2 and len(rows[1]) == 8
    for tid in gt["trials.csv"]["trial_id"]:
        folder, trial = tid.split("/")
        d = out / folder
        wp = _rows(d / f"{trial}_wrenches_poses.csv")
        assert wp[0][0] == "Time (sec)"
        body = wp[1:]
        assert all(len(r) == 13 for r in body)
        filled = np.array([[c != "" for c in r] for r in body])
        is_wrench = filled[:, 1:7].all(1) & ~filled[:, 7:].any(1)
        is_pose = filled[:, 7:].all(1) & ~filled[:, 1:7].any(1)
        assert (is_wrench ^ is_pose).all() and filled[:, 0].all()
        t = np.array([float(r[0]) for r in body])
        assert (np.diff(t) >= 0).all()
        tp = t[is_pose]
        assert 95 < (len(tp) - 1) / (tp[-1] - tp[0]) <= 111         # ~110 Hz mocap (measured rate), minus dropouts
        assert 0.75 * is_pose.sum() < is_wrench.sum() < 1.05 * is_pose.sum()  # F/T at 100 Hz, mocap ~110 Hz
        st = _rows(d / f"{trial}_static_transforms.csv")
        assert st[0][0] == "Parent Frame" and all(len(r) == 8 for r in st)
        pairs = {(r[0], r[1]) for r in st[1:]}
        assert {("world", "camera_color_optical_frame"), ("world", "MouthBody")} <= pairs
        imgs = sorted((d / trial).iterdir())
        stems = sorted({int(p.name.split("_")[0]) for p in imgs})
        assert len(stems) == 2 and len(imgs) == 4
        assert {p.name for p in imgs} == {f"{s}_{k}" for s in stems for k in ("rgb.jpg", "depth.png")}
        first = stems[0] * generate.STAMP_UNIT
        assert first <= tp[0] and abs(first - min(t[0], tp[0])) < 1e-6   # the trial starts with the first image
        depth = cv2.imread(str(d / trial / f"{stems[0]}_depth.png"), cv2.IMREAD_ANYDEPTH)
        assert depth.dtype == np.uint16 and depth.shape == (480, 640)
        assert (depth == 0).any() and 400 < np.median(depth[depth > 0]) < 700    # mm, camera ~0.55 m up


def test_plate_found_by_documented_hough(data):
    out, _, gt = data
    info = gt["trials.csv"].set_index("trial_id")
    for tid, r in info.iterrows():
        folder, trial = tid.split("/")
        stem = min(int(p.name.split("_")[0]) for p in (out / folder / trial).iterdir())
        bgr = cv2.imread(str(out / folder / trial / f"{stem}_rgb.jpg"))
        grey = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
        c = cv2.HoughCircles(grey[60:], cv2.HOUGH_GRADIENT, 1.5, 100, param1=100, param2=70, minRadius=103, maxRadius=140)
        assert c is not None, tid
        u, v, rad = max(c[0], key=lambda x: x[2])
        # within a few px (the hand, tape and mat leave fewer and weaker rim edges than the clean scene's 6 px)
        assert np.hypot(u - r.plate_u, v + 60 - r.plate_v) < 8 and abs(rad - r.plate_r) < 8, tid
        assert r.plate_u - r.plate_r >= 160 and r.plate_v - r.plate_r >= 60       # clear of the crop margins
        rgb = bgr[..., ::-1].astype(int)
        yy, xx = np.mgrid[0:480, 0:640]
        table = np.hypot(xx - r.plate_u, yy - r.plate_v) > r.plate_r + 10
        # off the plate only the clutter reads as glare (napkin, marker balls): a few percent of the pixels
        assert (rgb[table][:, 2] >= 185).mean() < 0.08
        b, g, rr = rgb[..., 2], rgb[..., 1], rgb[..., 0]
        blue = (b > 85) & (b > 1.75 * rr) & (b > 1.75 * g)
        inner = np.hypot(xx - r.plate_u, yy - r.plate_v) < r.plate_r - 20
        assert blue[inner].mean() > 0.5                            # a blue plate


def test_target_food_recoverable_from_image(data):
    """Segment non-blue pixels on the plate, fit an ellipse to the target's blob, apply the documented food-frame
    rule with the written camera: it gives the ground-truth food frame."""
    out, _, gt = data
    W, H, fx, fy, cx, cy = _camera(out)
    foods = gt["foods.csv"]
    info = gt["trials.csv"].set_index("trial_id")
    sp = gt["schema_points.csv"].set_index("trial_id")
    touching = []
    for tid, f in foods[foods.is_target].set_index("trial_id").iterrows():
        folder, trial = tid.split("/")
        T_wc = _T(_static(out / folder / f"{trial}_static_transforms.csv")[("world", "camera_color_optical_frame")])
        uvz = frames.apply(frames.invert(T_wc), np.array([[f.x, f.y, f.z]]))[0]
        u, v = fx * uvz[0] / uvz[2] + cx, fy * uvz[1] / uvz[2] + cy
        r = info.loc[tid]
        assert np.hypot(u - r.plate_u, v - r.plate_v) < r.plate_r, tid     # the target is on the plate
        assert abs(f.y - 0.010) < 0.002                                   # origin at the table plane
        stem = min(int(p.name.split("_")[0]) for p in (out / folder / trial).iterdir())
        rgb = cv2.imread(str(out / folder / trial / f"{stem}_rgb.jpg"))[..., ::-1].astype(int)
        b, g, rr = rgb[..., 2], rgb[..., 1], rgb[..., 0]
        food = ~((b > 85) & (b > 1.5 * rr) & (b > 1.5 * g)) & ~((rr > 200) & (g > 200) & (b > 200))
        yy, xx = np.mgrid[0:H, 0:W]
        food &= np.hypot(xx - r.plate_u, yy - r.plate_v) < r.plate_r - 8
        n, lab = cv2.connectedComponents(cv2.morphologyEx(food.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3))))
        k = lab[int(round(f.v)), int(round(f.u))]
        assert k > 0, tid
        others = foods[(foods.trial_id == tid) & ~foods.is_target]
        if any(lab[int(round(o.v)), int(round(o.u))] == k for o in others.itertuples()):
            touching.append(tid)      # this simple segmentation merges touching pieces (first_frame splits them)
            continue
        cnts, _ = cv2.findContours((lab == k).astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        (eu, ev), (ew, eh), ang = cv2.fitEllipse(max(cnts, key=cv2.contourArea))
        (_, (rw, rh), _) = cv2.minAreaRect(max(cnts, key=cv2.contourArea))
        assert 500 <= rw * rh <= 50000
        rot = np.radians(ang) + (0 if ew > eh else np.pi / 2)
        rot = rot + np.pi if rot < np.pi else rot
        assert abs(rot - f.image_angle) < 0.12, tid                       # same side of the pi symmetry
        assert np.hypot(eu - f.u, ev - f.v) < 2.5, tid
        # The truth row's food frame is this food's frame.
        assert np.allclose(sp.loc[tid, schema.FOOD_FRAME_COLUMNS[:3]].to_numpy(float), [f.x, f.y, f.z])
    assert len(touching) <= 2 * len(info) // 3, touching


def test_truth_contact_on_target_and_segments(data):
    out, _, gt = data
    seg = gt["segments.csv"].set_index("trial_id")
    sp = gt["schema_points.csv"].set_index("trial_id")
    info = gt["trials.csv"].set_index("trial_id")
    for tid, s in seg.iterrows():
        assert 0 < s.start < s.contact < s.extraction < s.end, tid
        if info.loc[tid, "has_long_dropout"]:
            continue                                                    # excluded by the tracking-loss rule
        assert abs(s.contact - s.intent_contact) <= 3 * 0.021 + 1e-9, tid   # rule vs intent: <= 3 samples
        assert abs(s.end - s.intent_end) <= 3 * 0.021 + 1e-9, tid
        assert s.start >= s.intent_start                                # the end of the stationary window
        row = sp.loc[tid]
        assert np.isfinite(row[schema.SCHEMA_COLUMNS].to_numpy(float)).all()
        assert np.isclose(row.Trial_Start_Time, s.trial_start)
        T_wf = schema.food_transform(row[schema.FOOD_FRAME_COLUMNS[:3]].to_numpy(float),
                                     row[schema.FOOD_FRAME_COLUMNS[3:]].to_numpy(float))
        target_w = frames.apply(T_wf, row[schema.TARGET_OFFSET].to_numpy(float)[None])[0]
        folder, trial = tid.split("/")
        p = _poses(out / folder / f"{trial}_wrenches_poses.csv").dropna(subset=["x"])
        i = int(np.argmin(np.abs(p.t.to_numpy() - (s.trial_start + s.contact))))
        assert np.linalg.norm(p[["x", "y", "z"]].to_numpy()[i] - target_w) < 0.006, tid
        assert bool(info.loc[tid, "has_long_dropout"]) == (info.loc[tid, "max_gap_in_action_s"] >= 0.5)
    assert info.has_long_dropout.sum() >= 1
    assert (info.loc[~info.has_long_dropout, "max_gap_in_action_s"] <= 0.2 + 1e-6).all()


def test_force_thresholds_from_written_signal(data):
    out, _, gt = data
    seg = gt["segments.csv"].set_index("trial_id")
    sp = gt["schema_points.csv"].set_index("trial_id")
    for tid in list(seg.index)[:8]:
        folder, trial = tid.split("/")
        w = _poses(out / folder / f"{trial}_wrenches_poses.csv").dropna(subset=["fx"])
        t = w.t.to_numpy() - seg.loc[tid, "trial_start"]
        fm = np.linalg.norm(w[["fx", "fy", "fz"]].to_numpy(), axis=1)
        tm = np.linalg.norm(w[["tx", "ty", "tz"]].to_numpy(), axis=1)
        s = seg.loc[tid]
        pre = (t >= s.start - 1e-6) & (t <= s.contact + 1e-6)
        g = (t >= s.contact - 1e-6) & (t <= s.extraction + 1e-6)
        assert np.isclose(0.5 * fm[pre].max(), sp.loc[tid, "Pre_Grasp_Force_Threshold"], rtol=1e-5)
        assert np.isclose(0.5 * fm[g].max(), sp.loc[tid, "Grasp_Force_Threshold"], rtol=1e-5)
        assert np.isclose(0.5 * tm[g].max(), sp.loc[tid, "Grasp_Torque_Threshold"], rtol=1e-4)
        assert sp.loc[tid, "Grasp_Force_Threshold"] > 1.2 * sp.loc[tid, "Pre_Grasp_Force_Threshold"]  # contact shows


def test_forward_model_reproduces_recorded_path(data):
    """The truth schema point run through the forward model lands on the recorded fork tip at contact, extraction
    and end (within mocap noise), and starts 0.1 m from the contact along the approach."""
    out, _, gt = data
    seg = gt["segments.csv"].set_index("trial_id")
    sp = gt["schema_points.csv"].set_index("trial_id")
    for tid in list(seg.index)[:10]:
        row = sp.loc[tid]
        T_wf = schema.food_transform(row[schema.FOOD_FRAME_COLUMNS[:3]].to_numpy(float),
                                     row[schema.FOOD_FRAME_COLUMNS[3:]].to_numpy(float))
        fp = schema.forward_path(row, T_wf, steps=20)
        P = fp["poses"][:, :3, 3]
        folder, trial = tid.split("/")
        p = _poses(out / folder / f"{trial}_wrenches_poses.csv").dropna(subset=["x"])
        t = p.t.to_numpy() - seg.loc[tid, "trial_start"]
        # The documented smoothing (16-sample median) of the recorded positions, as the truth's path is smoothed.
        xyz = median_filter(p[["x", "y", "z"]].to_numpy(), size=(16, 1))

        def at(time):       # the pose "at" a boundary: the first recorded sample after it (the reference's)
            return xyz[np.flatnonzero(t > time + 1e-7)[0]]

        s = seg.loc[tid]
        assert np.linalg.norm(P[0] - P[20]) == pytest.approx(0.1, abs=1e-6)
        for k, time in ((20, s.contact), (40, s.extraction), (60, s.end)):
            assert np.linalg.norm(P[k] - at(time)) < 0.004, (tid, k)      # ~1 mm mocap noise, smoothed


def test_paper_plan_matches_dataset():
    ref = generate.load_reference(REF_CSV)
    plan = generate.trial_plan("paper", ref, None)
    assert 450 <= len(plan) <= 560
    assert {p for p, _, _ in plan} == set(range(1, 10))
    foods = {f for _, f, _ in plan}
    assert {schema.normalise_food(f) for f in foods} == set(ref["food_norm"])
    assert len({schema.normalise_food(f) for f in foods}) == 13
    assert foods <= set(ref["Food"]) and {"bagels", "doughnutholes", "mashedpotato"} <= foods
    assert len(set(plan)) == len(plan)
    with pytest.raises(ValueError):
        generate.trial_plan("huge", ref, None)


def _first_images(out, tid):
    folder, trial = tid.split("/")
    stem = min(int(p.name.split("_")[0]) for p in (out / folder / trial).iterdir())
    return (cv2.imread(str(out / folder / trial / f"{stem}_rgb.jpg")),
            cv2.imread(str(out / folder / trial / f"{stem}_depth.png"), cv2.IMREAD_ANYDEPTH))


def test_realistic_scene_has_the_measured_depth_holes_and_clutter(data):
    """The default scene as the published first frame measured: ~21% of the plate circle without depth, more toward
    its centre (39% inside 70% of the radius there), the food's own depth kept; skin on the rim; far background at the
    top edge; dark cable and bright marker balls on the table."""
    out, _, gt = data
    info = gt["trials.csv"].set_index("trial_id")
    foods = gt["foods.csv"]
    yy, xx = np.mgrid[0:480, 0:640]
    plate_frac, inner_frac, food_valid = [], [], []
    for tid, r in info.iterrows():
        bgr, depth = _first_images(out, tid)
        rad = np.hypot(xx - r.plate_u, yy - r.plate_v) / r.plate_r
        plate_frac.append((depth[rad <= 1] == 0).mean())
        inner_frac.append((depth[rad <= 0.7] == 0).mean())
        for f in foods[foods.trial_id == tid].itertuples():
            win = depth[int(f.v) - 2:int(f.v) + 3, int(f.u) - 2:int(f.u) + 3]
            food_valid.append((win > 0).mean())
        rgb = bgr[..., ::-1].astype(int)
        skin = (rgb[..., 0] > 170) & (rgb[..., 0] - rgb[..., 2] > 50) & (rgb[..., 1] > 120)
        assert skin[(rad > 0.9) & (rad < 1.1)].sum() > 300, tid            # a hand over the rim
        assert np.median(depth[:20][depth[:20] > 0]) > 850, tid           # legs ~0.9 m+ at the top edge
        dark = (rgb < 80).all(-1) & (rad > 1.3)
        assert dark.sum() > 80, tid                                        # the fork's cable
    assert 0.17 < np.mean(plate_frac) < 0.25, np.mean(plate_frac)
    assert np.mean(inner_frac) > 0.3, np.mean(inner_frac)
    assert min(food_valid) == 1.0                                          # every piece keeps its depth
    # some trials have two pieces nearly touching in the image (first_frame must split them)
    n_touch = 0
    for tid, f in foods.groupby("trial_id"):
        uv = f[["u", "v"]].to_numpy()
        size = f["major_radius"].to_numpy()
        d = np.linalg.norm(uv[:, None] - uv[None], axis=2) + np.eye(len(f)) * 1e9
        n_touch += int((d.min(1) < 2.6 * 615 * size.max() / 0.55).any())
    assert n_touch >= 5


def test_clean_scene_and_pose_rate_are_options(tmp_path):
    summary = synthesize(tmp_path / "clean", seed=0, limit=2, scene="clean")
    assert summary["scene"] == "clean" and summary["pose_hz"] == 50.0
    gt = pd.read_csv(tmp_path / "clean" / "ground_truth" / "trials.csv")
    for tid in gt["trial_id"]:
        _, depth = _first_images(tmp_path / "clean", tid)
        r = gt.set_index("trial_id").loc[tid]
        yy, xx = np.mgrid[0:480, 0:640]
        assert (depth[np.hypot(xx - r.plate_u, yy - r.plate_v) <= r.plate_r] == 0).mean() == 0   # no holes
        folder, trial = tid.split("/")
        p = _poses(tmp_path / "clean" / folder / f"{trial}_wrenches_poses.csv").dropna(subset=["x"])
        assert 40 < (len(p) - 1) / (p.t.iloc[-1] - p.t.iloc[0]) <= 51
    s = synthesize(tmp_path / "r80", seed=0, limit=1, pose_hz=80)
    assert s["scene"] == "realistic" and s["pose_hz"] == 80.0
    with pytest.raises(ValueError):
        synthesize(tmp_path / "bad", seed=0, limit=1, scene="dark")
    with pytest.raises(ValueError):
        synthesize(tmp_path / "bad", seed=0, limit=1, pose_hz=0)
