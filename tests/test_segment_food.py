"""first_frame + segment_food: food items and frames on hand-made trials (options, fallbacks, degenerate input, external masks,
target choice) and the fast image pipeline against the slow transcription of the reference's image steps."""
from __future__ import annotations

import time

import cv2
import numpy as np
import pandas as pd
import pytest

from stages import first_frame, segment_food
from stages.common import vision
from test_first_frame import handmade_trial, synth_tables  # noqa: F401 (a fixture)
from conftest import run_stage
from pipeline.stage import Stage


def _with_surfaces(tables):
    out = dict(tables)
    out["surfaces"] = run_stage(first_frame, tables, {})["surfaces"]
    return out


def food(t, params=None):
    """first_frame then segment_food, chained as the runner chains them: their tables, exclusions together."""
    a = run_stage(first_frame, t, params or {})
    b = run_stage(segment_food, {"static_transforms": t["static_transforms"], "food_items": a["food_items"],
                          "segments": t.get("segments", pd.DataFrame()),
                          "smoothed_poses": t.get("smoothed_poses", pd.DataFrame())}, {})
    out = {"surfaces": a["surfaces"], "food_items": a["food_items"], "food_frames": b["food_frames"]}
    ex = [x["exclusions"] for x in (a, b) if "exclusions" in x]
    if ex:
        out["exclusions"] = pd.concat(ex, ignore_index=True)
    return out


def _angle_diff_mod_pi(a, b):
    d = (np.asarray(a) - np.asarray(b)) % np.pi
    return np.minimum(d, np.pi - d)


def _match(frames: pd.DataFrame, truth_foods):
    """For each truth ellipse, the frame row whose (u, v) is nearest."""
    uv = frames[["u", "v"]].to_numpy(float)
    return [frames.iloc[int(np.argmin(np.linalg.norm(uv - np.array(e[0]), axis=1)))] for e in truth_foods]


def test_items_and_angles_on_handmade_trial():
    tables, truth = handmade_trial()
    out = food(_with_surfaces(tables), {})
    ff = out["food_frames"]
    assert len(ff) == 3 and "exclusions" not in out
    for e, r in zip(truth["foods"], _match(ff, truth["foods"])):
        assert np.hypot(r.u - e[0][0], r.v - e[0][1]) < 1.5
        assert np.degrees(_angle_diff_mod_pi(r.angle, np.radians(e[2]))) < 3
        assert np.pi <= r.angle < 2 * np.pi  # the +pi symmetry rule
        # major radius: 28 px at the table depth (~0.50 m) with f = 615
        assert r.radius_major == pytest.approx(28 * 0.50 / 615, rel=0.15)
        assert r.radius_minor < r.radius_major
        # (table - food top) / 2: the food is 20 mm tall on an 8 mm plate
        assert r.height == pytest.approx(0.014, abs=0.002)
        # the origin is on the table: world y = camera height - table depth at the centre pixel
        table_mm = 520 + 0.02 * (int(r.u) - 320) + 0.05 * (int(r.v) - 240)
        assert r.y == pytest.approx(0.53 - table_mm / 1000, abs=0.0025)
    # world <- food: +Z up is world +Y, the origin sits on the table (world y = 0.53 - table depth)
    R = np.array([vision_rot(r) for _, r in ff.iterrows()])
    assert np.allclose(R[:, :, 2], [0, 1, 0], atol=1e-9)
    assert set(ff["method"]) == {"robust+ellipse"}
    assert ff["item"].tolist() == [0, 1, 2] and not ff["is_target"].any()  # no segments: no target
    # the released script's colour pipeline finds the same items
    col = food(_with_surfaces(tables), {"segmentation": "colour"})["food_frames"]
    assert set(col["method"]) == {"colour+ellipse"}
    assert np.abs(col[["x", "y", "z"]].to_numpy() - ff[["x", "y", "z"]].to_numpy()).max() < 0.002


def vision_rot(r):
    from scipy.spatial.transform import Rotation
    return Rotation.from_quat([r.qx, r.qy, r.qz, r.qw]).as_matrix()


def test_pca_agrees_with_ellipse_on_elongated_items():
    t = _with_surfaces(handmade_trial(seed=1)[0])
    ell = food(t, {})["food_frames"]
    pca = food(t, {"orientation": "pca"})["food_frames"]
    assert len(ell) == len(pca) == 3
    assert (np.degrees(_angle_diff_mod_pi(ell["angle"], pca["angle"])) < 2).all()
    assert np.allclose(ell[["x", "y", "z"]], pca[["x", "y", "z"]], atol=0.002)
    assert set(pca["method"]) == {"robust+pca"}


def test_mean_valid_depth_reads_the_food_top():
    t = _with_surfaces(handmade_trial(seed=2)[0])
    plane = food(t, {})["food_frames"]
    top = food(t, {"depth": "mean_valid"})["food_frames"]
    # the food top is 28 mm above the table (8 mm plate + 20 mm food): nearer the camera, higher in world y
    assert np.allclose(top["y"] - plane["y"], 0.028, atol=0.003)


def test_external_masks_replace_the_colour_segmentation():
    tables, truth = handmade_trial(seed=4)
    labels = np.zeros((480, 640), np.uint16)
    for i, e in enumerate(truth["foods"][:2]):  # only two of the three items are in the masks
        cv2.ellipse(labels, e, i + 7, -1)
    t = _with_surfaces(tables)
    t["instance_masks"] = pd.DataFrame([{"trial_id": "subject1_banana/1", "png": vision.encode_png(labels)}])
    ff = food(t, {"masks": "external"})["food_frames"]
    assert len(ff) == 2 and set(ff["method"]) == {"external+ellipse"}
    for e, r in zip(truth["foods"][:2], _match(ff, truth["foods"][:2])):
        assert np.hypot(r.u - e[0][0], r.v - e[0][1]) < 1.0
        assert np.degrees(_angle_diff_mod_pi(r.angle, np.radians(e[2]))) < 2
    # the optional input may be an empty table (what the runner passes when no masks exist)
    t["instance_masks"] = pd.DataFrame(columns=["trial_id", "png"])
    out = food(t, {"masks": "external"})
    assert set(out["food_frames"]["method"]) == {"plate"}  # no mask -> no item -> the plate fallback


def test_fallbacks_and_degenerate_inputs():
    # no food: the plate circle is the single item
    t = _with_surfaces(handmade_trial(food=False)[0])
    out = food(t, {})
    ff = out["food_frames"]
    assert len(ff) == 1 and ff["method"].iloc[0] == "plate"
    assert (ff["u"].iloc[0], ff["v"].iloc[0]) == (t["surfaces"]["plate_u"].iloc[0], t["surfaces"]["plate_v"].iloc[0])
    # no plate, no food (and a blank image): excluded, no traceback
    for kw in ({"plate": False, "food": False}, {"blank": True}):
        t = _with_surfaces(handmade_trial(**kw)[0])
        assert t["surfaces"].empty
        out = food(t, {})
        assert out["food_frames"].empty
        assert out["exclusions"]["rule"].tolist() == ["no_plate"]  # one row per trial per root cause
    # corrupt image bytes and missing transforms: exclusions
    t = _with_surfaces(handmade_trial()[0])
    t["images"].loc[0, "encoded"] = b"\x89PNG garbage"
    assert food(t, {})["exclusions"]["rule"].tolist() == ["no_image"]
    t = _with_surfaces(handmade_trial()[0])
    t["static_transforms"] = t["static_transforms"].iloc[:0]
    assert food(t, {})["exclusions"]["rule"].tolist() == ["no_camera_transform"]


def test_target_is_the_item_nearest_the_fork_tip_at_contact():
    t = _with_surfaces(handmade_trial()[0])
    ff = food(t, {})["food_frames"]
    goal = ff.iloc[2]
    tid = "subject1_banana/1"
    t["smoothed_poses"] = pd.DataFrame({"trial_id": tid, "i": [0, 1, 2], "t": [100.0, 100.5, 101.0],
                                        "x": [0.0, goal.x + 0.004, 0.0], "y": [0.3, goal.y + 0.01, 0.3],
                                        "z": [0.0, goal.z, 0.0]})
    t["segments"] = pd.DataFrame([{"trial_id": tid, "t_start": 99.0, "contact": 1.2, "t_contact": 100.2,
                                   "pose_contact": 1}])
    out = food(t, {})["food_frames"]
    assert out["is_target"].tolist() == [False, False, True]
    # without pose_contact: the first sample after t_contact
    t["segments"] = t["segments"].drop(columns="pose_contact")
    assert food(t, {})["food_frames"]["is_target"].tolist() == [False, False, True]


def test_deterministic():
    t = _with_surfaces(handmade_trial(seed=5)[0])
    a = food(t, {})["food_frames"]
    b = food(t, {})["food_frames"]
    pd.testing.assert_frame_equal(a, b)


def test_fast_image_pipeline_agrees_with_the_reference_transcription():
    """The released script's colour pipeline, fast: food origins within 5 mm of the slow transcription (full-image
    Telea, 10-attempt k-means on all pixels)."""
    fast_s = ref_s = 0.0
    colour = {"segmentation": "colour", "plane": "lsq"}
    for seed in (6, 7):
        t = _with_surfaces(handmade_trial(seed=seed)[0])
        t0 = time.perf_counter()
        fast = food(t, colour)["food_frames"]
        t1 = time.perf_counter()
        ref = food(t, {"image_path": "reference"})["food_frames"]
        t2 = time.perf_counter()
        fast_s, ref_s = fast_s + t1 - t0, ref_s + t2 - t1
        assert len(fast) == len(ref) == 3
        d = np.linalg.norm(fast[["x", "y", "z"]].to_numpy() - ref[["x", "y", "z"]].to_numpy(), axis=1)
        assert (d < 0.005).all(), d
        assert (np.degrees(_angle_diff_mod_pi(fast["angle"], ref["angle"])) < 3).all()
    assert ref_s / fast_s > 8, (ref_s, fast_s)  # the benchmark reports the real ratio (~40x)


# ------------------------------------------------------------------------------------------- synthetic dataset


def _slice(tables, tid):
    return {n: (df[df["trial_id"] == tid] if len(df) and "trial_id" in df else df) for n, df in tables.items()}


@pytest.fixture(scope="module")
def synth_frames(synth_raw, synth_tables):
    """The chain ingest -> first_frame -> smooth -> segment_time -> segment_food over the whole synthetic dataset."""
    from stages import segment_time, smooth
    tables = dict(synth_tables)
    tables["surfaces"] = run_stage(first_frame, tables, {})["surfaces"]
    out, excl = [], []
    for tid in sorted(tables["trials"]["trial_id"]):
        t = _slice(tables, tid)
        t["smoothed_poses"] = run_stage(smooth, t, dict(smooth.STAGE["params"]))["smoothed_poses"]
        t["segments"] = run_stage(segment_time, t, dict(segment_time.STAGE["params"]))["segments"]
        r = food(t, {})
        out.append(r["food_frames"])
        if "exclusions" in r:
            excl.append(r["exclusions"])
    truth = pd.read_csv(synth_raw / "ground_truth" / "foods.csv")
    return tables, pd.concat(out, ignore_index=True), excl, truth


def test_synthetic_target_food_position_and_yaw(synth_frames):
    tables, ff, excl, truth = synth_frames
    assert not excl
    assert set(ff["trial_id"]) == set(tables["trials"]["trial_id"])
    assert (ff.groupby("trial_id")["is_target"].sum() == 1).all()
    got = ff[ff["is_target"]].set_index("trial_id").sort_index()
    want = truth[truth["is_target"]].set_index("trial_id").loc[got.index]
    err_mm = 1e3 * np.linalg.norm(got[["x", "y", "z"]].to_numpy() - want[["x", "y", "z"]].to_numpy(), axis=1)
    yaw_deg = np.degrees(_angle_diff_mod_pi(got["rz"].to_numpy(), want["yaw"].to_numpy()))
    assert np.median(err_mm) < 2.5 and err_mm.max() < 5.0, dict(zip(got.index, err_mm.round(2)))
    assert np.median(yaw_deg) < 1.5 and yaw_deg.max() < 5.0, dict(zip(got.index, yaw_deg.round(2)))
    assert (got["method"] == "robust+ellipse").all()


def test_synthetic_every_item_found(synth_frames):
    """The issue's accuracy on the realistic default set: every piece found (touching ones split), nothing else
    reported (no hand, fork, tape or napkin), every origin within 5 mm and yaw within 5 deg (mod pi) of the truth,
    the target right at contact on >= 98% of trials; heights from the pieces' own depth within 3 mm of the truth's."""
    _, ff, _, truth = synth_frames
    n_ok_target = 0
    for tid, want in truth.groupby("trial_id"):
        got = ff[ff["trial_id"] == tid]
        assert len(got) == len(want), tid
        d = np.linalg.norm(want[["x", "y", "z"]].to_numpy()[:, None] - got[["x", "y", "z"]].to_numpy()[None], axis=2)
        j = d.argmin(axis=1)
        assert len(set(j)) == len(want) and (d.min(axis=1) < 0.005).all(), (tid, d.min(axis=1))
        yaw = np.degrees(_angle_diff_mod_pi(got["rz"].to_numpy()[j], want["yaw"].to_numpy()))
        assert (yaw < 5).all(), (tid, yaw)
        # height: half of (table - top), the top 8 mm plate + the piece's thickness above the table
        h_want = (0.008 + want["height"].to_numpy()) / 2
        assert (np.abs(got["height"].to_numpy()[j] - h_want) < 0.003).all(), (tid, got["height"].to_numpy()[j], h_want)
        n_ok_target += bool(got["is_target"].to_numpy()[j][want["is_target"].to_numpy()][0])
    assert n_ok_target >= 0.98 * truth["trial_id"].nunique()


@pytest.mark.slow
def test_synthetic_fast_agrees_with_reference_transcription(tmp_path):
    """The released script's colour pipeline (fast) against its slow transcription, on clean synthetic trials."""
    from stages.common.synth import synthesize
    from test_first_frame import ingest_dir
    synthesize(tmp_path / "raw", seed=0, scene="clean", limit=19)
    tables = ingest_dir(tmp_path / "raw")
    colour = {"segmentation": "colour", "plane": "lsq"}
    fast_s = ref_s = 0.0
    for tid in sorted(tables["trials"]["trial_id"])[::9][:3]:
        t = _slice(tables, tid)
        t0 = time.perf_counter()
        t["surfaces"] = run_stage(first_frame, t, colour)["surfaces"]
        fast = food(t, colour)["food_frames"]
        t1 = time.perf_counter()
        t["surfaces"] = run_stage(first_frame, t, {"image_path": "reference"})["surfaces"]
        ref = food(t, {"image_path": "reference"})["food_frames"]
        t2 = time.perf_counter()
        fast_s, ref_s = fast_s + t1 - t0, ref_s + t2 - t1
        assert len(fast) == len(ref), tid
        d = np.linalg.norm(fast[["x", "y", "z"]].to_numpy() - ref[["x", "y", "z"]].to_numpy(), axis=1)
        assert (d < 0.005).all(), (tid, d)
    assert ref_s / fast_s > 8, (ref_s, fast_s)


def test_synthetic_pca_agrees_with_ellipse_on_elongated_foods(synth_frames):
    tables, ff, _, _ = synth_frames
    ids = sorted(i for i in tables["trials"]["trial_id"] if "fries" in i or "chicken" in i)[:6]
    for tid in ids:
        t = _slice(tables, tid)
        pca = food(t, {"orientation": "pca"})["food_frames"]
        ell = ff[ff["trial_id"] == tid]
        big = (ell["radius_major"] / ell["radius_minor"]).to_numpy() > 2  # elongated pieces (not rim slivers)
        d = np.linalg.norm(ell[["x", "y", "z"]].to_numpy()[:, None] - pca[["x", "y", "z"]].to_numpy()[None], axis=2)
        j = d.argmin(axis=1)
        assert (d.min(axis=1)[big] < 0.003).all(), tid   # irregular outlines: centroid vs fitted-ellipse centre
        assert (np.degrees(_angle_diff_mod_pi(ell["angle"].to_numpy()[big], pca["angle"].to_numpy()[j][big])) < 3).all()


def test_report_draws_sampled_trials():
    from stages import report_food
    parts = [handmade_trial(tid=f"subject1_banana/{i}", seed=i, food=i != 2) for i in range(3)]
    tables = {n: pd.concat([p[0][n] for p in parts], ignore_index=True) for n in parts[0][0]}
    tables["surfaces"] = run_stage(first_frame, tables, {})["surfaces"]
    tables["food_frames"] = food(tables, {})["food_frames"]
    out = run_stage(report_food, tables, {"n_sample": 2})
    html_text = out["files"][report_food.REPORT_PATH].decode()
    assert html_text.count("<figure") == 2 and html_text.count("data:image/png;base64,") == 2
    assert "robust+ellipse" in html_text or "plate" in html_text
    assert "<h2>Legend</h2>" in html_text and html_text.count("<li>") == len(report_food.LEGEND)
    pngs = sorted(k for k in out["files"] if k.startswith(report_food.PNG_DIR + "/"))
    assert len(pngs) == 2 and all(vision.decode_png(out["files"][k]).shape == (480, 640, 3) for k in pngs)
    assert all(f'href="food_frames/{k.rsplit("/", 1)[1]}"' in html_text for k in pngs)
    png = report_food.draw_trial(vision.decode_png(tables["images"]["encoded"].iloc[0]), tables["surfaces"].iloc[:1],
                                 tables["food_frames"][tables["food_frames"]["trial_id"] == "subject1_banana/0"],
                                 tables["camera"].iloc[:1], tables["static_transforms"].iloc[:1],
                                 Stage.from_module("stages.report_food").full_params())
    drawn = vision.decode_png(png)
    original = vision.decode_png(tables["images"]["encoded"].iloc[0])
    assert drawn.shape == original.shape and (drawn != original).any(axis=2).sum() > 1000  # ellipses and circle
