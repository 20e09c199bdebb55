"""Extraction stages on hand-built trials: the vectorised rules against a slow per-sample transcription of the
released reference script, and the schema fit against its own forward model.

The trials are built here (not by the synthetic generator) so that each rule can be pushed to its edge: 2 pi wraps,
dropouts, a start with no stationary window, a fork that never reaches the plate.
"""
from __future__ import annotations

import cv2
import numpy as np
import pandas as pd
import pytest
from scipy.ndimage import median_filter
from scipy.spatial.transform import Rotation

from stages import exclude, fit_schema, segment_time, smooth
from stages.common import frames, schema
from stages.common.schema import PAPER_COLUMNS
from conftest import run_stage

PLATE = np.array([-0.38, 0.01, 0.09])         # plate centre on the table, world (+Y up)
CAM = dict(width=640, height=480, fx=615.0, fy=615.0, cx=320.0, cy=240.0)
CAM_HEIGHT = 0.59                             # camera 0.59 m above the table, looking straight down
MOUTH = PLATE + np.array([0.30, 0.40, -0.30])
R_WC = np.column_stack([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])  # columns: optical x, y, z in world
FOOD_R = Rotation.from_euler("XYZ", [-np.pi / 2, 0.0, 0.3])


def _keyframes(kind: str):
    up = {"normal": 0.22, "low": 0.05}[kind]
    return np.array([
        # t,    dx,    dy (height above plate), dz
        [0.0, 0.15, 0.25, 0.10],
        [0.6, 0.05, up, 0.00],
        [2.0, 0.05, up + 0.004, 0.00],
        [2.9, 0.00, 0.02, 0.00],       # the food top: 2 cm above the plate
        [3.2, 0.00, 0.012, 0.00],
        [3.9, 0.005, 0.010, 0.003],
        [4.2, 0.01, 0.12, 0.00],
        [5.5, *(MOUTH - PLATE + np.array([0, 0, 0.03]))],
        [6.5, *(MOUTH - PLATE + np.array([0, 0, 0.06]))],
        [7.5, 0.10, 0.30, 0.00],
    ])


def make_trial(seed: int = 0, dropout=None, kind: str = "normal", never_over_plate: bool = False,
               participant: int = 1, food: str = "bagels", trial: int = 1) -> dict:
    """Raw-ish tables of one trial, in the columns the ingest stage writes (plus surfaces and food_frames)."""
    rng = np.random.default_rng(seed)
    t0 = 1637705108.0 + 17.3 * seed
    n = 400
    rel = np.arange(n) / 50.0 + rng.uniform(-0.002, 0.002, n)
    rel[0] = 0.01
    kf = _keyframes(kind)
    pos = PLATE + np.column_stack([np.interp(rel, kf[:, 0], kf[:, k]) for k in (1, 2, 3)])
    if never_over_plate:
        pos[:, 0] += 0.6
    pos += rng.normal(0, 0.0008, pos.shape)
    # orientation: roll runs through +-pi (exercises the continuity fix), pitch and yaw wobble
    angles = np.column_stack([2.9 + 0.12 * rel + rng.normal(0, 0.01, n), 0.3 + 0.2 * np.sin(rel),
                              -3.05 + 0.05 * rel + 0.1 * np.sin(2 * rel)])
    rot = Rotation.from_euler("XYZ", angles)
    keep = np.ones(n, bool)
    if dropout is not None:
        keep &= ~((rel >= dropout[0]) & (rel < dropout[0] + dropout[1]))
    rel, pos, rot = rel[keep], pos[keep], rot[keep]
    e, q = frames.xyz_euler(rot), rot.as_quat()
    tid = schema.trial_id(participant, food, trial)
    poses = pd.DataFrame({"trial_id": tid, "t": t0 + rel, "x": pos[:, 0], "y": pos[:, 1], "z": pos[:, 2],
                          "qx": q[:, 0], "qy": q[:, 1], "qz": q[:, 2], "qw": q[:, 3],
                          "rx": e[:, 0], "ry": e[:, 1], "rz": e[:, 2]})
    wt = np.arange(0.0, 8.0, 0.01)
    f = 0.3 + 9.0 * np.exp(-((wt - 3.5) / 0.4) ** 2) + rng.normal(0, 0.05, len(wt))
    wrenches = pd.DataFrame({"trial_id": tid, "t": t0 + wt, "fx": 0.2 * f, "fy": -0.9 * f, "fz": 0.3 * f,
                             "tx": 0.001 * f, "ty": 0.002 * f, "tz": -0.0005 * f})
    cam_pos = PLATE + np.array([0, CAM_HEIGHT, 0])
    qc, qm = Rotation.from_matrix(R_WC).as_quat(), np.array([0, 0, 0, 1.0])
    static = pd.DataFrame([
        {"trial_id": tid, "parent": "world", "child": "camera_color_optical_frame", **dict(zip("xyz", cam_pos)),
         **dict(zip(["qx", "qy", "qz", "qw"], qc))},
        {"trial_id": tid, "parent": "world", "child": "MouthBody", **dict(zip("xyz", MOUTH)),
         **dict(zip(["qx", "qy", "qz", "qw"], qm))},
    ])
    # surface: table 590 mm, a food disc 2 cm high (570 mm) of radius 3 cm at the plate centre, a few holes
    h, w = CAM["height"], CAM["width"]
    vv, uu = np.mgrid[0:h, 0:w]
    r_px = np.hypot(uu - CAM["cx"], vv - CAM["cy"]) * CAM_HEIGHT / CAM["fx"]
    surf = np.where(r_px < 0.03, 570, 590).astype(np.uint16)
    surf[rng.integers(0, h, 300), rng.integers(0, w, 300)] = 0
    ok, png = cv2.imencode(".png", surf)
    surfaces = pd.DataFrame([{"trial_id": tid, "plate_u": 320.0, "plate_v": 240.0, "plate_r": 125.0,
                              "plane_a": 0.0, "plane_b": 0.0, "plane_c": 590.0, "surface_png": png.tobytes(),
                              "plate_found": True}])
    fq = FOOD_R.as_quat()
    food_frames = pd.DataFrame([
        {"trial_id": tid, "item": 0, "is_target": True, "u": 320.0, "v": 240.0, **dict(zip("xyz", PLATE)),
         **dict(zip(["qx", "qy", "qz", "qw"], fq))},
        {"trial_id": tid, "item": 1, "is_target": False, "u": 400.0, "v": 240.0,
         **dict(zip("xyz", PLATE + [0.08, 0, 0])), **dict(zip(["qx", "qy", "qz", "qw"], fq))},
    ])
    camera = pd.DataFrame([{"trial_id": tid, **CAM}])
    t_start = min(poses["t"].iloc[0], wrenches["t"].iloc[0])
    t_end = max(poses["t"].iloc[-1], wrenches["t"].iloc[-1])
    trials = pd.DataFrame([{"trial_id": tid, "participant": participant, "food": schema.normalise_food(food),
                            "food_raw": food, "trial": trial, "source": "csv", "path": f"/raw/{tid}",
                            "n_poses": len(poses), "n_wrenches": len(wrenches), "n_rgb": 1, "n_depth": 1,
                            "t_start": t_start, "t_end": t_end, "duration": t_end - t_start}])
    return {"trials": trials, "poses": poses, "wrenches": wrenches, "static_transforms": static, "camera": camera,
            "surfaces": surfaces, "food_frames": food_frames}


def params_of(mod) -> dict:
    return dict(mod.STAGE["params"])


def run_chain(tables: dict, manual: pd.DataFrame | None = None) -> dict:
    """smooth -> segment_time -> exclude -> fit_schema on one trial; every stage's outputs and exclusions."""
    out = dict(tables)
    excl = []
    r = run_stage(smooth, {"poses": out["poses"], "trials": out["trials"]}, params_of(smooth))
    out["smoothed_poses"] = r["smoothed_poses"]
    r = run_stage(segment_time, {k: out[k] for k in segment_time.STAGE["inputs"]}, params_of(segment_time))
    out["segments"] = r["segments"]
    excl.append(r.get("exclusions"))
    man = manual if manual is not None else pd.DataFrame(columns=["participant", "food", "trial", "reason"])
    r = run_stage(exclude, {**{k: out[k] for k in exclude.STAGE["inputs"] if k != "manual_exclusions"},
                     "manual_exclusions": man}, params_of(exclude))
    out["accepted"] = r["accepted"]
    excl.append(r.get("exclusions"))
    if len(out["accepted"]):
        r = run_stage(fit_schema, {k: out[k] for k in fit_schema.STAGE["inputs"]}, params_of(fit_schema))
        out["schema_points"] = r["schema_points"]
        excl.append(r.get("exclusions"))
    else:
        out["schema_points"] = pd.DataFrame(columns=fit_schema.COLUMNS)
    excl = [e for e in excl if e is not None]
    out["exclusions"] = pd.concat(excl, ignore_index=True) if excl else pd.DataFrame(columns=["trial_id", "rule"])
    return out


# ------------------------------------------------------------------ slow transcription of the reference's rules

def ref_fix_continuity(a, threshold=0.75):
    out, prev = [], None
    for x in a:
        if prev is not None:
            if prev > 0 and x < 0 and prev - x > 2 * np.pi * threshold:
                x += 2 * np.pi
            elif prev < 0 and x > 0 and x - prev > 2 * np.pi * threshold:
                x -= 2 * np.pi
        out.append(x)
        prev = x
    return np.array(out)


def ref_smooth(poses):
    cols = {c: poses[c].to_numpy(dtype=float) for c in ("x", "y", "z", "rx", "ry", "rz")}
    cols["rx"], cols["rz"] = ref_fix_continuity(cols["rx"]), ref_fix_continuity(cols["rz"])
    return {c: median_filter(v, size=int(50.0 / 3.0)) for c, v in cols.items()}


def ref_times(tables, sm):
    """The reference's get_forktip_to_table_distances + get_deliminating_timestamps, sample by sample."""
    st = tables["static_transforms"]
    T_wc = frames.static_poses(st, "world", ["camera_color_optical_frame"])[0]
    T_cw = np.linalg.inv(T_wc)
    mouth = frames.static_poses(st, "world", ["MouthBody"])[0][:3, 3]
    cam = tables["camera"].iloc[0]
    surf_row = tables["surfaces"].iloc[0]
    surf = cv2.imdecode(np.frombuffer(surf_row["surface_png"], np.uint8), cv2.IMREAD_UNCHANGED)
    t_all = tables["poses"]["t"].to_numpy()
    raw = tables["poses"][["x", "y", "z"]].to_numpy()
    b = float(tables["trials"]["t_start"].iloc[0])
    n = len(t_all)
    dists, dts = [], []
    for k in range(n):
        p = T_cw @ np.array([sm["x"][k], sm["y"][k], sm["z"][k], 1.0])
        u = cam["fx"] * p[0] / p[2] + cam["cx"]
        v = cam["fy"] * p[1] / p[2] + cam["cy"]
        if u < 0 or u > cam["width"] or v < 0 or v > cam["height"]:
            continue
        if ((u - surf_row["plate_u"]) ** 2 + (v - surf_row["plate_v"]) ** 2) ** 0.5 <= surf_row["plate_r"]:
            d = surf[int(v), int(u)] / 1000.0
            if d > 0:
                dists.append(d - p[2])
                dts.append(t_all[k])
    dists = median_filter(np.array(dists), size=16)
    mouth_d = [float(np.linalg.norm(raw[k] - mouth)) for k in range(n)]
    ci = int(np.argmin(mouth_d))
    ys = [sm["y"][k] for k in range(ci + 1)]
    ts = [t_all[k] - b for k in range(ci + 1)]
    pts_all = [(sm["x"][k], sm["y"][k], sm["z"][k]) for k in range(ci + 1)]
    min_h = min(ys)
    contact_i = int(np.argmax(dists <= 0))
    if contact_i == 0:
        contact_i = int(np.argmin(dists))
    contact = dts[contact_i] - b
    start, best_y, fb, fb_move = None, None, 0.0, None
    for i in range(len(ts)):
        if ts[i] >= contact:
            break
        if ys[i] < min_h + 0.05 or mouth_d[i] <= 0.35:
            continue
        success = False
        for j in range(i + 1, len(ts)):
            if ts[j] >= contact or ys[j] < min_h + 0.05 or mouth_d[j] <= 0.35:
                break
            if ts[j] - ts[i] > 0.5 and j - i > 2:
                success = True
                break
        if success:
            pts = np.array(pts_all[i:j])
            move = np.linalg.norm(pts - pts.mean(axis=0), axis=1).max()
            top = pts[:, 1].max()
            if move <= 0.05 and (best_y is None or top >= best_y):
                start, best_y = ts[j], top
            if fb_move is None or move < fb_move:
                fb, fb_move = ts[j], move
    if start is None:
        start = fb
    end = None
    for k in range(len(ts)):
        if ys[k] <= min_h + 0.07 and ts[k] > contact:
            end = ts[k]
    end = ts[-1] if end is None else end
    cands = [k for k in range(len(ts)) if ys[k] <= min_h + 0.07 and ts[k] > contact and ts[k] >= end - 2.0]
    if cands:
        low = min(ys[k] for k in cands)
        extraction = max(ts[k] for k in cands if ys[k] <= low + 0.01)
    else:
        extraction = ts[-1]
    return start, contact, extraction, end


def ref_tracking(t, start, end):
    inside = [k for k in range(len(t)) if start <= t[k] <= end]
    rate = len(inside) / (end - start)
    gaps = [t[k] - t[k - 1] for k in inside if k >= 1]
    return rate, max(gaps)


# ------------------------------------------------------------------ tests

CASES = [dict(seed=0), dict(seed=1, dropout=(3.0, 0.3)), dict(seed=2, kind="low"), dict(seed=3, dropout=(2.5, 0.8))]


@pytest.mark.parametrize("case", CASES)
def test_vectorised_smoothing_equals_reference_transcription(case):
    """Exact (bitwise) equality of the filtered series, angles included, with the per-sample reference loop."""
    tables = make_trial(**case)
    got = run_stage(smooth, {"poses": tables["poses"], "trials": tables["trials"]}, params_of(smooth))["smoothed_poses"]
    want = ref_smooth(tables["poses"])
    for c in ("x", "y", "z", "rx", "ry", "rz"):
        np.testing.assert_array_equal(got[c].to_numpy(), want[c])
    assert (np.abs(np.diff(got["rx"])) < np.pi).all()  # the wrap through +-pi was undone


def test_unwrap_jumps_matches_reference_rule_on_random_walks():
    rng = np.random.default_rng(7)
    for _ in range(100):
        a = np.cumsum(rng.normal(0, rng.uniform(0.05, 2.0), rng.integers(2, 400)))
        a = (a + np.pi) % (2 * np.pi) - np.pi
        np.testing.assert_array_equal(frames.unwrap_jumps(a), ref_fix_continuity(a))


@pytest.mark.parametrize("case", CASES)
def test_vectorised_segmentation_equals_reference_transcription(case):
    """The four times agree exactly (same samples) with the per-sample transcription; tracking figures too."""
    tables = make_trial(**case)
    out = run_chain(tables)
    seg = out["segments"].iloc[0]
    start, contact, extraction, end = ref_times(tables, ref_smooth(tables["poses"]))
    assert (seg["start"], seg["contact"], seg["extraction"], seg["end"]) == (start, contact, extraction, end)
    t = tables["poses"]["t"].to_numpy()
    rate, gap = exclude.tracking_stats(t, seg["t_action_start"], seg["t_action_end"])
    want_rate, want_gap = ref_tracking(t, seg["t_action_start"], seg["t_action_end"])
    assert rate == pytest.approx(want_rate, rel=1e-12) and gap == want_gap


def test_segment_times_are_where_the_trial_was_built():
    """Contact within 3 samples of where the tip crosses the food top (2 cm); end after the lift; start in the hover."""
    tables = make_trial(seed=4)
    seg = run_chain(tables)["segments"].iloc[0]
    assert seg["contact_rule"] == "below_surface" and seg["start_rule"] == "stationary"
    # the keyframes reach the food top (0.02 m over the plate) at 2.9 s
    assert abs(seg["contact"] - 2.9) < 3 / 50
    assert 0.6 < seg["start"] < 2.9
    assert 3.9 < seg["extraction"] < seg["end"] < 4.6
    assert seg["warnings"] == ""


def test_no_stationary_window_falls_back_and_says_so():
    """A hover only 5 cm above the lowest point has no valid start window: least motion or trial start, noted."""
    seg = run_chain(make_trial(seed=2, kind="low"))["segments"].iloc[0]
    assert seg["start_rule"] in ("least_motion", "trial_start")
    assert "no stationary window" in seg["warnings"]


def test_dropout_over_half_a_second_excludes_and_shorter_does_not():
    short = run_chain(make_trial(seed=1, dropout=(3.0, 0.3)))
    long = run_chain(make_trial(seed=3, dropout=(3.0, 0.8)))
    assert len(short["accepted"]) == 1 and short["exclusions"].empty
    assert long["accepted"].empty
    row = long["exclusions"].iloc[0]
    assert row["rule"] == "tracking_gap" and float(row["value"]) > 0.5 and row["file"].startswith("/raw/")


def test_never_over_plate_is_excluded():
    out = run_chain(make_trial(seed=5, never_over_plate=True))
    assert out["segments"].empty and list(out["exclusions"]["rule"]) == ["never_over_plate"]


def test_manual_exclusion_list_is_data(tmp_path):
    manual = pd.read_csv(__import__("pathlib").Path(__file__).resolve().parents[1] / "manifests"
                         / "manual_exclusions.csv")
    assert {(1, "broccoli", 2), (5, "riceandbeans", 1)} <= set(zip(manual.participant, manual.food, manual.trial))
    out = run_chain(make_trial(seed=0, participant=1, food="broccoli", trial=2), manual=manual)
    assert out["accepted"].empty and list(out["exclusions"]["rule"]) == ["manual"]
    assert "skewer" in out["exclusions"]["reason"].iloc[0]
    assert len(run_chain(make_trial(seed=0, participant=1, food="broccoli", trial=3), manual=manual)["accepted"]) == 1


def test_schema_point_reruns_through_the_recorded_poses():
    """forward_path of the fitted point passes exactly through the smoothed poses at contact, extraction and end."""
    tables = make_trial(seed=0)
    out = run_chain(tables)
    sp = out["schema_points"]
    assert list(sp.columns) == ["trial_id"] + PAPER_COLUMNS and len(sp) == 1
    row = sp.iloc[0]
    T_food = schema.food_transform([row[c] for c in schema.FOOD_FRAME_COLUMNS[:3]],
                                   [row[c] for c in schema.FOOD_FRAME_COLUMNS[3:]])
    fp = schema.forward_path(row, T_food, steps=20)["poses"]
    sm = out["smoothed_poses"]
    seg = out["segments"].iloc[0]
    T = frames.make_transforms(sm[["x", "y", "z"]].to_numpy(), frames.from_xyz_euler(sm[["rx", "ry", "rz"]]))
    for k, col in ((20, "pose_contact"), (40, "pose_extraction"), (60, "pose_end")):
        np.testing.assert_allclose(fp[k], T[int(seg[col])], atol=1e-9)
    # the initial transform is 0.1 m from the target, as in every row of the paper's CSV
    gap = np.linalg.norm(row[schema.INITIAL_TRANSLATION].to_numpy(float) - row[schema.TARGET_OFFSET].to_numpy(float))
    assert gap == pytest.approx(0.1, abs=1e-12)
    assert row["Save Timestamp"] == row["Trial_Start_Time"] == tables["trials"]["t_start"].iloc[0]
    assert row["Food"] == "bagel" and row["Trial"] == "1"


def test_force_thresholds_are_half_the_window_maxima():
    tables = make_trial(seed=0)
    out = run_chain(tables)
    row, seg = out["schema_points"].iloc[0], out["segments"].iloc[0]
    w = tables["wrenches"]
    F = np.linalg.norm(w[["fx", "fy", "fz"]].to_numpy(), axis=1)
    tau = np.linalg.norm(w[["tx", "ty", "tz"]].to_numpy(), axis=1)
    pre = (w.t >= seg.t_action_start) & (w.t <= seg.t_contact)
    grasp = (w.t >= seg.t_contact) & (w.t <= seg.t_extraction)
    assert row["Pre_Grasp_Force_Threshold"] == pytest.approx(0.5 * F[pre].max(), rel=1e-12)
    assert row["Grasp_Force_Threshold"] == pytest.approx(0.5 * F[grasp].max(), rel=1e-12)
    assert row["Grasp_Torque_Threshold"] == pytest.approx(0.5 * tau[grasp].max(), rel=1e-12)


def test_zero_duration_becomes_non_finite_exclusion():
    """A grasp of zero duration gives an infinite twist: the trial leaves with a non_finite_schema row."""
    tables = make_trial(seed=0)
    out = run_chain(tables)
    seg = out["segments"].copy()
    seg.loc[:, "extraction"] = seg["contact"]
    seg.loc[:, "t_extraction"] = seg["t_contact"]
    seg.loc[:, "pose_extraction"] = seg["pose_contact"] + 3
    r = run_stage(fit_schema, {**{k: out[k] for k in fit_schema.STAGE["inputs"]}, "segments": seg},
                  params_of(fit_schema))
    assert r["schema_points"].empty
    assert r["exclusions"]["rule"].tolist() == ["non_finite_schema"]
    assert "Grasp_In_Food_Twist_Linear_X" in r["exclusions"]["value"].iloc[0]


def test_outputs_are_deterministic():
    a, b = run_chain(make_trial(seed=0)), run_chain(make_trial(seed=0))
    for name in ("smoothed_poses", "segments", "accepted", "schema_points"):
        pd.testing.assert_frame_equal(a[name], b[name])


def test_report_draws_sampled_trials_and_counts(tmp_path):
    from stages import report_extraction
    outs = [run_chain(make_trial(seed=s, trial=s + 1)) for s in (0, 4)]
    bad = run_chain(make_trial(seed=3, dropout=(3.0, 0.8), trial=9))
    cat = {k: pd.concat([o[k] for o in outs + [bad]], ignore_index=True)
           for k in ("trials", "smoothed_poses", "segments", "accepted", "schema_points", "exclusions")}
    params = {"sample": 1}
    r = run_stage(report_extraction, cat, params)
    pngs = [k for k in r["files"] if k.endswith(".png")]
    assert len(pngs) == 1 and r["files"][pngs[0]][:8] == b"\x89PNG\r\n\x1a\n"
    index = r["files"][report_extraction.INDEX].decode()
    assert "tracking_gap" in index and index.count("<img") == 1
    # an explicit list of trials picks exactly those; the predicted path starts at the start time
    ids = cat["schema_points"]["trial_id"].tolist()
    r2 = run_stage(report_extraction, cat, {**params, "sample": ids})
    assert sorted(k for k in r2["files"] if k.endswith(".png")) == sorted(
        f"reports/extraction/{i.replace('/', '_')}.png" for i in ids)
    pred = report_extraction.predicted_path(cat["schema_points"].iloc[0], 20, 0.75)
    row = cat["schema_points"].iloc[0]
    assert pred["t"].iloc[0] == row["Action_Start_Time"]
    assert pred["t"].iloc[-1] == pytest.approx(row["Action_End_Time"], abs=1e-9)


def test_rows_out_of_order_give_the_same_outputs():
    """The stages skip sorting inputs that are already in order; shuffled inputs still give exactly the same tables."""
    tables = make_trial(seed=1, dropout=(3.0, 0.3))
    want = run_chain(tables)
    assert [list(want[n].columns) for n in ("smoothed_poses", "segments", "accepted", "schema_points")] == [
        smooth.COLUMNS, segment_time.COLUMNS, exclude.COLUMNS, fit_schema.COLUMNS]
    rng = np.random.default_rng(0)
    shuffle = {k: tables[k].iloc[rng.permutation(len(tables[k]))].reset_index(drop=True)
               for k in ("poses", "wrenches")}
    got = run_chain({**tables, **shuffle})
    for name in ("smoothed_poses", "segments", "accepted", "schema_points"):
        pd.testing.assert_frame_equal(got[name], want[name], check_exact=True)
    # smoothed poses out of order, straight into the stages that read them
    sp = want["smoothed_poses"]
    sp = sp.iloc[rng.permutation(len(sp))].reset_index(drop=True)
    seg = run_stage(segment_time, {**{k: want[k] for k in segment_time.STAGE["inputs"]}, "smoothed_poses": sp},
                           params_of(segment_time))["segments"]
    pd.testing.assert_frame_equal(seg, want["segments"], check_exact=True)
    pts = run_stage(fit_schema, {**{k: want[k] for k in fit_schema.STAGE["inputs"]}, "smoothed_poses": sp,
                                 "wrenches": shuffle["wrenches"]}, params_of(fit_schema))["schema_points"]
    pd.testing.assert_frame_equal(pts, want["schema_points"], check_exact=True)


def test_median_columns_is_the_two_d_filter_bit_for_bit():
    """smooth's per-column fast path picks exactly the samples of median_filter(size=(w, 1)), even -0.0 and NaN."""
    rng = np.random.default_rng(11)
    for k in range(120):
        n = int(rng.integers(1, 300))
        a = rng.normal(size=(n, 3)) if k % 2 else rng.choice([0.0, -0.0, 1.0, -2.0, np.inf, np.nan], size=(n, 3))
        for w in (1, 2, 16):
            if n < w:
                continue  # scipy itself is unreliable there (below)
            want, got = median_filter(a, size=(w, 1)), smooth.median_columns(a, w)
            np.testing.assert_array_equal(got, want)
            assert (np.signbit(got) == np.signbit(want)).all()


def test_median_columns_on_inputs_shorter_than_the_window():
    """scipy's median_filter reads past its buffer when the window outgrows the input (e.g. [1, -2] with size 16 gives
    1.6e-322); smooth reflects such inputs itself: each output is the upper median of its reflected window."""
    rng = np.random.default_rng(5)
    for n in range(1, 16):
        a = rng.choice([0.5, 1.0, -2.0, 3.0], size=(n, 3))
        got = smooth.median_columns(a, 16)
        ext = np.pad(a, ((64, 64), (0, 0)), mode="symmetric")
        want = np.array([np.sort(ext[64 + i - 8:64 + i + 8], axis=0)[8] for i in range(n)])
        np.testing.assert_array_equal(got, want)
        np.testing.assert_array_equal(smooth.median_columns(a, 16), got)  # and the same every time


def test_manual_list_rows_compare_as_text():
    """Manual rows match on stripped text and normalised food names; the first match wins; odd rows never raise."""
    manual = pd.DataFrame({"participant": ["2", None, " 1 ", "1"], "food": ["bagel", "bagel", "Bagels ", "bagel"],
                           "trial": [1, 1, " 1", 1],
                           "reason": ["other participant", "no participant", "first", "second"]})
    out = run_chain(make_trial(seed=0, participant=1, food="bagel", trial=1), manual=manual)
    assert out["accepted"].empty and out["exclusions"][["rule", "reason"]].values.tolist() == [["manual", "first"]]
    assert len(run_chain(make_trial(seed=0, participant=1, food="bagel", trial=2), manual=manual)["accepted"]) == 1


def test_surface_distance_filter_on_fewer_samples_than_its_window():
    """Three samples over the plate (fewer than the 16-sample window): medians of the reflected input, every call."""
    T = np.eye(4)
    cam = {"fx": 600.0, "fy": 600.0, "cx": 320.0, "cy": 240.0}
    pos = np.array([[0.0, 0.0, 0.50], [0.001, 0.0, 0.49], [0.002, 0.0, 0.47]])
    surf = np.full((480, 640), 520, np.uint16)
    runs = [segment_time.fork_surface_distance(pos, T, cam, (320, 240, 100), surf, 16)[1] for _ in range(200)]
    assert all(np.array_equal(r, runs[0]) for r in runs)
    np.testing.assert_allclose(runs[0], [0.03, 0.03, 0.03])  # the upper median of {0.02, 0.03, 0.05} reflected


def test_frames_from_euler_is_scipys_bit_for_bit():
    """frames.from_euler (scipy's per-row quaternion composition, vectorised) gives Rotation.from_euler's bits for
    the sequences the stages use, on random angles, zeros of both signs, multiples of pi / 2 and denormals; NaN and
    short inputs go to scipy itself."""
    from scipy.spatial.transform import Rotation
    from stages.common import frames
    rng = np.random.default_rng(3)
    a = np.vstack([rng.uniform(-7, 7, (5000, 3)), [[0.0, -0.0, 0.0], [-0.0, -0.0, -0.0], [np.pi / 2, -np.pi, np.pi],
                                                  [5e-324, -1e-310, 1e-300]]])
    for seq in ("XYZ", "ZYX", "xyz", "zyx"):
        assert frames.from_euler(seq, a).as_quat().tobytes() == Rotation.from_euler(seq, a).as_quat().tobytes(), seq
    assert frames._EULER_EXACT["XYZ"] and frames._EULER_EXACT["ZYX"]   # the fast path was the one compared
    b = a[:20].copy()
    b[3, 1] = np.nan
    assert np.array_equal(frames.from_euler("XYZ", b).as_quat(), Rotation.from_euler("XYZ", b).as_quat(),
                          equal_nan=True)


def test_frames_robot_fork_rotation_is_scipys_product_bit_for_bit():
    """frames.robot_fork_rotation (the product and per-row normalisation, vectorised) equals rot * FILE_TO_ROBOT_FORK
    bit for bit on random rotations; a single rotation goes through scipy."""
    from scipy.spatial.transform import Rotation
    from stages.common import frames
    rot = Rotation.from_quat(np.random.default_rng(4).normal(size=(20000, 4)))
    got = frames.robot_fork_rotation(rot).as_quat()
    assert got.tobytes() == (rot * frames.FILE_TO_ROBOT_FORK).as_quat().tobytes()
    assert frames._MUL_EXACT == [True]
    one = Rotation.from_euler("xyz", [0.1, 0.2, 0.3])
    assert np.array_equal(frames.robot_fork_rotation(one).as_quat(), (one * frames.FILE_TO_ROBOT_FORK).as_quat())


@pytest.mark.parametrize("values", [
    [1.5, float("nan"), -0.0], [np.float64(2.0), np.float64(-1.0)], [3, 4], [2 ** 63, 1], [np.int64(5)],
    [True, False], [np.bool_(True)], ["a", "bc"], [b"\x89PNG", b""], [1, 2.5], ["a", None], ["a", float("nan")],
    [None, None], [np.float32(1.0)], [1, True], [np.int64(1), 2], [(1, 2)],
])
def test_frame_columns_have_the_dtypes_and_values_pandas_infers(values):
    """tables.frame builds plain columns itself (pandas' per-column inference is most of a one-row table's cost); the
    table must be the one pd.DataFrame(rows) gives, down to the Parquet bytes."""
    from pipeline import store
    from stages.common.tables import frame
    rows = [{"c": v, "k": i} for i, v in enumerate(values)]
    got, want = frame(rows, ["c", "k"]), pd.DataFrame(rows)
    assert list(got.dtypes) == list(want.dtypes), values
    pd.testing.assert_frame_equal(got, want)
    try:
        want_bytes = store.parquet_bytes(want)
    except Exception as exc:  # noqa: BLE001 - a column Arrow cannot store (mixed int and bool): fails alike
        with pytest.raises(type(exc)):
            store.parquet_bytes(got)
    else:
        assert store.parquet_bytes(got) == want_bytes
