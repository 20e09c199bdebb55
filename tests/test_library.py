"""The library stage: actions table contract, ada_feeding YAML, paper-format CSV, export profiles."""
from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml
from scipy.spatial.transform import Rotation

from conftest import run_stage
from pipeline.stage import StageError
from stages import cluster, library, reference
from stages.common.schema import (
    CLUSTER_FEATURES, EXTRACTION_ANGULAR, EXTRACTION_LINEAR, GRASP_ANGULAR, GRASP_LINEAR, INITIAL_ROTATION,
    INITIAL_TRANSLATION, SCHEMA_COLUMNS, TARGET_OFFSET, approach_angle, from_paper_csv,
)

REF = reference.path("action_schema_data.csv").parent

# the paper's released clustering script and the authors' robot adjustments
DOC_BASELINES = {
    "VS": ([0, 0, 1], [0, 0.7071068, -0.7071068, 0], 20.0),
    "TV": ([0, 0, 1], [-0.174941, 0.6851245, 0.6851245, -0.174941], 20.0),
    "TA": ([-0.4949747, 0, 0.6363961], [0.1379497, 0.6935199, 0.6935199, 0.1379497], 15.0),
}
MEDOID0_EULER = [2.8034, -0.6185, 0.2703]
MEDOID0_QUAT = [0.1992894, 0.9235141, -0.1772749, -0.275643]
FIELDS = {  # ada_feeding AcquisitionSchema: field -> vector length (None = scalar)
    "pre_pos": 3, "pre_quat": 4, "pre_offset": 3, "pre_force": None, "pre_torque": None, "grasp_linear": 3,
    "grasp_angular": 3, "grasp_duration": None, "grasp_force": None, "grasp_torque": None, "ext_linear": 3,
    "ext_angular": 3, "ext_duration": None, "ext_force": None, "ext_torque": None,
}


@pytest.fixture(scope="module")
def medoids():
    points = from_paper_csv(pd.read_csv(REF / "action_schema_data.csv"))
    return run_stage(cluster, {"schema_points": points, "elbow": pd.DataFrame(columns=["k", "chosen"])}, {"k": 11})["medoids"]


@pytest.fixture(scope="module")
def paper(medoids):
    return run_stage(library, {"medoids": medoids}, {"export_profile": "paper"})


@pytest.fixture(scope="module")
def robot(medoids):
    return run_stage(library, {"medoids": medoids}, {"export_profile": "robot"})


# The authors' later robot library: twists at 0.3 rad/s, offsets 2 cm down and 1 cm toward the approach's start.
MODIFIED = {"robot_angular_speed": 0.3, "robot_pre_offset_z": -0.02, "robot_pre_offset_back": 0.01}


@pytest.fixture(scope="module")
def robot_modified(medoids):
    return run_stage(library, {"medoids": medoids}, {"export_profile": "robot"} | MODIFIED)


def load_yaml(out):
    return yaml.safe_load(out["files"][library.YAML_PATH].decode())["actions"]


def same_rotation(q_wxyz_a, q_wxyz_b, atol=1e-6):
    a, b = np.asarray(q_wxyz_a, float), np.asarray(q_wxyz_b, float)
    return np.allclose(a, b, atol=atol) or np.allclose(a, -b, atol=atol)


def test_actions_table_contract(paper, medoids):
    a = paper["actions"]
    assert list(a.columns) == library.ACTION_COLUMNS
    assert list(a["action"]) == ["VS", "TV", "TA"] + [f"A{i}" for i in range(11)]
    assert list(a["kind"]) == ["baseline"] * 3 + ["medoid"] * 11
    assert (a["utensil"] == "fork").all()
    assert list(a["source_trial_id"]) == ["", "", ""] + list(medoids["source_trial_id"])
    np.testing.assert_array_equal(a[SCHEMA_COLUMNS].iloc[3:].to_numpy(float), medoids[SCHEMA_COLUMNS].to_numpy(float))
    # Paper profile: the schema has no approach torque / extraction thresholds.
    assert a[library.EXTRA_THRESHOLDS].isna().all().all()
    base = a.iloc[:3]
    for (_, r), (name, (pos, quat, force)) in zip(base.iterrows(), DOC_BASELINES.items()):
        assert r["action"] == name
        np.testing.assert_allclose(r[INITIAL_TRANSLATION].to_numpy(float), pos, atol=1e-7)
        q = Rotation.from_euler("XYZ", r[INITIAL_ROTATION].to_numpy(float)).as_quat()[[3, 0, 1, 2]]
        assert same_rotation(q, quat)
        # the robot file's pre_offsets (acquisition_library.yaml): below the robot's food frame at the mask's depth
        file_offset = {"VS": [0, 0, -0.025], "TV": [0, 0, -0.04], "TA": [-0.01, 0, -0.025]}[name]
        assert list(r[TARGET_OFFSET]) == file_offset and (r[GRASP_LINEAR + GRASP_ANGULAR] == 0).all()
        assert r["Grasp_Duration"] == 0 and r["Extraction_Duration"] == 1.0
        assert list(r[EXTRACTION_LINEAR]) == [0, 0, 0.08] and (r[EXTRACTION_ANGULAR] == 0).all()
        assert r["Pre_Grasp_Force_Threshold"] == force
        assert r["Approach_Frame_Rotation_Z"] == approach_angle(pos)


def test_yaml_fields_types_and_baselines(paper):
    acts = load_yaml(paper)
    assert len(acts) == 14
    for act in acts:
        assert list(act) == list(FIELDS)
        for f, n in FIELDS.items():
            if n is None:
                assert isinstance(act[f], float)
            else:
                assert isinstance(act[f], list) and len(act[f]) == n and all(isinstance(v, float) for v in act[f])
        assert np.linalg.norm(act["pre_quat"]) == pytest.approx(1.0, abs=1e-6)
    for act, (pos, quat, force) in zip(acts[:3], DOC_BASELINES.values()):
        np.testing.assert_allclose(act["pre_pos"], pos, atol=1e-7)
        assert act["pre_quat"] == quat  # the robot file's quaternion verbatim
        assert act["pre_force"] == force and act["grasp_duration"] == 0.0 and act["grasp_linear"] == [0.0] * 3
        assert act["ext_linear"] == [0.0, 0.0, 0.08] and act["ext_duration"] == 1.0


def test_yaml_quaternions_match_medoids(paper, medoids):
    acts = load_yaml(paper)[3:]
    for act, (_, m) in zip(acts, medoids.iterrows()):
        q = Rotation.from_euler("XYZ", m[INITIAL_ROTATION].to_numpy(float)).as_quat()[[3, 0, 1, 2]]
        assert same_rotation(act["pre_quat"], q, atol=5e-7)
    # The doc's medoid 0 (paper cluster 0) -> its published quaternion.
    q_doc = library.quat_wxyz(MEDOID0_EULER)[0]
    assert same_rotation(q_doc, MEDOID0_QUAT, atol=5e-5)  # doc Euler is rounded to 4 digits
    eul = medoids[INITIAL_ROTATION].to_numpy(float)
    i = int(np.argmin(np.abs(eul - MEDOID0_EULER).sum(axis=1)))
    assert np.allclose(eul[i], MEDOID0_EULER, atol=1e-4)
    assert same_rotation(acts[i]["pre_quat"], MEDOID0_QUAT, atol=1e-7)


def test_yaml_round_trip_gives_medoid_values(paper, medoids):
    acts = load_yaml(paper)[3:]
    back = pd.DataFrame([{
        **dict(zip(INITIAL_TRANSLATION, a["pre_pos"])),
        **dict(zip(INITIAL_ROTATION, library.euler_from_wxyz(a["pre_quat"])[0])),
        **dict(zip(TARGET_OFFSET, a["pre_offset"])),
        "Pre_Grasp_Force_Threshold": a["pre_force"],
        **dict(zip(GRASP_LINEAR, a["grasp_linear"])), **dict(zip(GRASP_ANGULAR, a["grasp_angular"])),
        "Grasp_Force_Threshold": a["grasp_force"], "Grasp_Torque_Threshold": a["grasp_torque"],
        "Grasp_Duration": a["grasp_duration"],
        **dict(zip(EXTRACTION_LINEAR, a["ext_linear"])), **dict(zip(EXTRACTION_ANGULAR, a["ext_angular"])),
        "Extraction_Duration": a["ext_duration"],
    } for a in acts])
    cols = list(back.columns)
    exact = [c for c in cols if c not in INITIAL_ROTATION]
    # written at 7 significant digits (library.YAML_DIGITS)
    np.testing.assert_allclose(back[exact].to_numpy(float), medoids[exact].to_numpy(float), rtol=5e-7, atol=0)
    np.testing.assert_allclose(back[INITIAL_ROTATION].to_numpy(float), medoids[INITIAL_ROTATION].to_numpy(float),
                               atol=1e-6)
    assert all(np.isnan([a["pre_torque"], a["ext_force"], a["ext_torque"]]).all() for a in acts)


def test_yaml_comments(paper, robot):
    p_txt = paper["files"][library.YAML_PATH].decode()
    r_txt = robot["files"][library.YAML_PATH].decode()
    assert "# profile: paper" in p_txt and "# profile: robot" in r_txt
    assert "# source: 11 k-medoids medoids (method alternate, k=11)" in p_txt
    assert "VS/TV pre_force: 20 N" in p_txt
    assert "in-food rotations <= 3 deg zeroed" in r_txt and "twists as demonstrated" in r_txt
    assert "pre_offset z -0.03 m, 0 m toward the approach's start" in r_txt
    assert "W, X, Y, Z" in p_txt


def test_robot_profile_adjusts_medoids_only(paper, robot, robot_modified, medoids):
    # the first robot library's profile: thresholds, small rotations zeroed, the fixed offset, the motion kept
    first = robot["actions"].iloc[3:]
    np.testing.assert_array_equal(first[TARGET_OFFSET].to_numpy(), np.tile([0.0, 0.0, -0.03], (11, 1)))
    timed = GRASP_LINEAR + EXTRACTION_LINEAR + EXTRACTION_ANGULAR + ["Grasp_Duration", "Extraction_Duration"]
    np.testing.assert_array_equal(first[timed].to_numpy(float), medoids[timed].to_numpy(float))
    # the modified library's: the same, with the offsets and the 0.3 rad/s twists below
    p, r = paper["actions"], robot_modified["actions"]
    pd.testing.assert_frame_equal(p.iloc[:3][SCHEMA_COLUMNS], r.iloc[:3][SCHEMA_COLUMNS])  # baselines untouched
    med = r.iloc[3:]
    assert (med["Grasp_Torque_Threshold"] == 1.0).all()
    assert (r["Pre_Grasp_Torque_Threshold"] == 4.0).all() and (r["Extraction_Torque_Threshold"] == 4.0).all()
    assert (r["Extraction_Force_Threshold"] == 50.0).all()
    assert (r.iloc[:3]["Grasp_Torque_Threshold"] == 4.0).all()
    # pre_offset: 2 cm below the food frame, 1 cm horizontally toward the approach's start
    off = med[TARGET_OFFSET].to_numpy(float)
    start = med[INITIAL_TRANSLATION[:2]].to_numpy(float)
    np.testing.assert_allclose(off[:, 2], -0.02)
    np.testing.assert_allclose(off[:, :2], 0.01 * start / np.linalg.norm(start, axis=1, keepdims=True))
    w = medoids[GRASP_ANGULAR].to_numpy(float)
    deg = np.degrees(np.abs(w) * medoids["Grasp_Duration"].to_numpy(float)[:, None])
    small = deg <= 3.0
    assert small.any() and (~small).any()  # the paper data exercises both sides
    zeroed = np.where(small, 0.0, w)
    # every rotating twist runs at 0.3 rad/s over the same motion (velocity x duration unchanged)
    for lin, ang, dur, w0 in ((GRASP_LINEAR, GRASP_ANGULAR, "Grasp_Duration", zeroed),
                              (EXTRACTION_LINEAR, EXTRACTION_ANGULAR, "Extraction_Duration",
                               medoids[EXTRACTION_ANGULAR].to_numpy(float))):
        d0, d1 = medoids[dur].to_numpy(float), med[dur].to_numpy(float)
        speed = np.linalg.norm(med[ang].to_numpy(float), axis=1)
        turns = np.linalg.norm(w0, axis=1) > 0
        np.testing.assert_allclose(speed[turns], 0.3)
        np.testing.assert_allclose(med[ang].to_numpy(float) * d1[:, None], w0 * d0[:, None], atol=1e-12)
        np.testing.assert_allclose(med[lin].to_numpy(float) * d1[:, None],
                                   medoids[lin].to_numpy(float) * d0[:, None], atol=1e-12)
    # Everything else about the motion is the medoid's.
    moved = GRASP_ANGULAR + GRASP_LINEAR + EXTRACTION_ANGULAR + EXTRACTION_LINEAR + TARGET_OFFSET
    keep = [c for c in SCHEMA_COLUMNS if c not in moved + ["Grasp_Torque_Threshold", "Grasp_Duration",
                                                           "Extraction_Duration"]]
    np.testing.assert_array_equal(med[keep].to_numpy(float), medoids[keep].to_numpy(float))
    acts = load_yaml(robot_modified)
    assert all(a["grasp_torque"] == 1.0 and a["ext_force"] == 50.0 and a["pre_torque"] == 4.0 for a in acts[3:])
    # Without the robot's offset the medoids keep their own target offsets.
    kept = run_stage(library, {"medoids": medoids}, {"export_profile": "robot", "robot_pre_offset_z": None})["actions"]
    np.testing.assert_array_equal(kept.iloc[3:][TARGET_OFFSET].to_numpy(float), medoids[TARGET_OFFSET].to_numpy(float))


# Medoids of the authors' robot libraries (personalrobotics/ada_feeding, ada_feeding_action_select/config/), identified
# by pre_pos: (pre_pos, pre_offset, ext_linear, ext_angular, ext_duration), as the files give them. The first library
# (full_acquisition_library.yaml.orig, the paper's medoids unchanged):
ADA_FIRST_MEDOIDS = [
    ([0.04736757613920517, 0.06214566762976613, 0.09712448722679744], [0.0, 0.0, -0.03],
     [0.016968510869459982, -0.025293421026779155, 0.17759520198398798],
     [-1.4817376904583732, -1.0331735009906369, 0.5955795989364793], 0.2799816131591797),
    ([-0.002959228034460005, 0.04584299368442489, 0.0700856193569379], [0.0, 0.0, -0.03],
     [0.059105317568144466, 0.03430855443460551, 0.16439846573235475],
     [-2.2115749311569037, -1.102065933623468, 0.09200795248035332], 0.3600335121154785),
    ([0.004001633017756162, 0.06312380680746105, 0.09670041120942788], [0.0, 0.0, -0.03],
     [-0.00279398103849407, -0.0009295186946551969, 0.2436915569289975],
     [-1.4885864653567276, 0.10789792956565336, 0.20254261991547], 0.2499504089355469),
]
# ... and the modified one (full_acquisition_library.yaml, "modified by modify_ac_library.py"):
ADA_MODIFIED_MEDOIDS = [
    ([0.04736757613920517, 0.06214566762976613, 0.09712448722679744], [0.006061929708926245, 0.007953175982212223, -0.02],
     [0.0026763823861303358, -0.0039894406198535655, 0.02801145451759559],
     [-0.2337091737817557, -0.16295875231130133, 0.09393863494533573], 1.7751092186081665),
    ([-0.002959228034460005, 0.04584299368442489, 0.0700856193569379],
     [-0.0006441729968228633, 0.009979230488878601, -0.02],
     [0.007171042658066108, 0.00416253761099389, 0.01994589419688225],
     [-0.26832269625403954, -0.13370982759552483, 0.011163004942105861], 2.967475733089353),
    ([0.004001633017756162, 0.06312380680746105, 0.09670041120942788],
     [0.0006326640684665858, 0.009979966742252768, -0.02],
     [-0.000556506241026603, -0.00018514189881736962, 0.04853858005764152],
     [-0.29649723704827075, 0.021491152004918076, 0.040342518615513294], 1.2548946474373373),
]


@pytest.mark.parametrize("which", ["first", "modified"])
def test_robot_profile_gives_the_authors_robot_library(robot, robot_modified, which):
    """The robot profile of the paper's medoids reproduces the authors' own robot files: by default their first
    library (offset (0, 0, -0.03), the demonstrated twists), with MODIFIED their later one (offsets 2 cm down and
    1 cm toward the start, extraction twists retimed to 0.3 rad/s), to the files' own digits (1e-6)."""
    acts = load_yaml(robot if which == "first" else robot_modified)
    for pre_pos, pre_offset, ext_linear, ext_angular, ext_duration in (
            ADA_FIRST_MEDOIDS if which == "first" else ADA_MODIFIED_MEDOIDS):
        [a] = [a for a in acts if np.allclose(a["pre_pos"], pre_pos, atol=1e-6)]
        np.testing.assert_allclose(a["pre_offset"], pre_offset, atol=1e-6)
        np.testing.assert_allclose(a["ext_linear"], ext_linear, atol=1e-6)
        np.testing.assert_allclose(a["ext_angular"], ext_angular, atol=1e-6)
        assert a["ext_duration"] == pytest.approx(ext_duration, abs=1e-5)


def test_csv_matches_paper_format(paper):
    text = paper["files"][library.CSV_PATH].decode()
    ref_text = (REF / "kmedoids_centers_k_11.csv").read_text()
    assert text.splitlines()[0] == ref_text.splitlines()[0]
    ours = pd.read_csv(io.StringIO(text), index_col=0)
    ref = pd.read_csv(REF / "kmedoids_centers_k_11.csv", index_col=0)
    assert list(ours.columns) == list(ref.columns) == ["Cluster ID"] + CLUSTER_FEATURES
    assert list(ours.index) == list(range(11)) and list(ours["Cluster ID"]) == [float(i) for i in range(11)]
    a, b = ours[CLUSTER_FEATURES].to_numpy(), ref[CLUSTER_FEATURES].to_numpy()
    close = np.all(np.isclose(b[:, None, :], a[None, :, :], rtol=1e-9, atol=1e-12), axis=2)
    assert (close.sum(axis=0) == 1).all() and (close.sum(axis=1) == 1).all()


def test_deterministic_files(medoids, paper):
    again = run_stage(library, {"medoids": medoids.copy()}, {"export_profile": "paper"})
    assert again["files"] == paper["files"]
    pd.testing.assert_frame_equal(again["actions"], paper["actions"])


def test_vertical_pre_force_param(medoids):
    out = run_stage(library, {"medoids": medoids}, {"baseline_vertical_pre_force": 15.0})
    acts = load_yaml(out)
    assert [a["pre_force"] for a in acts[:3]] == [15.0, 15.0, 15.0]
    assert "VS/TV pre_force: 15 N" in out["files"][library.YAML_PATH].decode()


def test_empty_medoids_are_refused_not_a_baselines_only_library(medoids):
    with pytest.raises(StageError, match="no medoids"):
        run_stage(library, {"medoids": medoids.iloc[:0]}, {})


def test_default_export_is_robot_ready(medoids):
    """What README tells a user to load on the robot: the robot profile, every field a finite number at one
    precision, and a header that gives units, profile and source."""
    out = run_stage(library, {"medoids": medoids}, {})
    text = out["files"][library.YAML_PATH].decode()
    assert "# profile: robot" in text and "# units:" in text and "N*m" in text and "rad/s" in text
    assert ".nan" not in text
    for act in yaml.safe_load(text)["actions"]:
        for field, value in act.items():
            values = value if isinstance(value, list) else [value]
            assert all(np.isfinite(v) for v in values), field
            assert all(float(f"{v:.{library.YAML_DIGITS}g}") == v for v in values), field
    grasp_torque = [a["grasp_torque"] for a in yaml.safe_load(text)["actions"][3:]]
    assert min(grasp_torque) == 1.0  # not the paper medoids' 0.004-0.019 N*m, which trip on sensor noise
