"""MCAP writer/reader: round trip, ROS 2 schemas, and every bad-input case on a real file made for it."""
from __future__ import annotations

import shutil

import cv2
import numpy as np
import pandas as pd
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer as McapWriter
from mcap_ros2._dynamic import generate_dynamic

from stages.common.raw import mcap_layout, ros2_msgdefs
from stages.common.synth import mcap_writer
from stages.common.synth.mcap_writer import jpeg_pixels, write_trial
from stages.common.synth.model import Camera, SynthTrial
from stages.common import frames
from conftest import run_stage

T0 = 1637000000.123456
CAM = Camera("camera_color_optical_frame", 64, 48, 600.0, 601.0, 32.0, 24.0)
REQUIRED_STATIC = ["camera_color_optical_frame", "MouthBody"]


def make_trial(n_pose=100, n_wrench=400, n_img=4, seed=0, stamp_unit=1e-9) -> SynthTrial:
    rng = np.random.default_rng(seed)
    # a random walk of a few mm per sample: a fork tip, not a teleporting point (ingest checks the speed)
    walk = np.cumsum(rng.normal(scale=0.004, size=(3, n_pose)), axis=1)
    poses = pd.DataFrame({"t": T0 + np.arange(n_pose) / 50.0, "x": walk[0], "y": walk[1], "z": walk[2],
                          "roll": rng.uniform(-3, 3, n_pose), "pitch": rng.uniform(-1.5, 1.5, n_pose),
                          "yaw": rng.uniform(-3, 3, n_pose)})
    wrenches = pd.DataFrame({"t": T0 + 0.003 + np.arange(n_wrench) / 200.0,
                             **{c: rng.normal(size=n_wrench) for c in ["fx", "fy", "fz", "tx", "ty", "tz"]}})
    static = pd.DataFrame({"parent": ["world"] * 3, "child": REQUIRED_STATIC + ["TableBody"],
                           "x": [0.1, 0.2, 0.3], "y": [0.5, 1.2, 0.0], "z": [0.0, 0.1, 0.2],
                           "roll": [0.1, 0.2, 0.3], "pitch": [0.2, -0.1, 0.0], "yaw": [1.0, 2.0, 3.0]})
    images = []
    for k in range(n_img):
        # smooth content (JPEG-like scene) plus noise
        yy, xx = np.mgrid[0:CAM.height, 0:CAM.width]
        bgr = np.stack([(xx * 4 + k) % 256, (yy * 5) % 256, (xx + yy) % 256], -1).astype(np.uint8)
        bgr = cv2.add(bgr, rng.integers(0, 20, bgr.shape, dtype=np.uint8))
        depth = rng.integers(0, 2000, (CAM.height, CAM.width)).astype(np.uint16)
        stamp_s = T0 + 0.01 + k / 30.0
        images.append((int(round(stamp_s / stamp_unit)), bgr, depth))
    return SynthTrial(3, "broccoli", 7, poses, wrenches, static, images, stamp_unit)


def source_for(path, root):
    srcs = [s for s in mcap_layout.discover(root) if s["path"] == path.relative_to(root).as_posix()]
    assert len(srcs) == 1
    return srcs[0]


def write_and_read(tmp_path, trial=None, camera=CAM, params=None, **kw):
    trial = trial or make_trial()
    path = write_trial(tmp_path, trial, camera, **kw)
    return trial, path, mcap_layout.read(source_for(path, tmp_path), params or {})


def fatal_rules(out):
    p = out["raw_problems"]
    return set(p.loc[p["fatal"].astype(bool), "rule"])


def rewrite(src, dst, encoding=None, drop_metadata=False):
    """Copy an MCAP record by record with the library, changing channel encodings / dropping metadata."""
    encoding = encoding or {}
    with open(src, "rb") as f, open(dst, "wb") as g:
        reader = make_reader(f)
        summary = reader.get_summary()
        w = McapWriter(g)
        w.start(profile="ros2", library="test")
        sid = {s.id: w.register_schema(s.name, s.encoding, s.data) for s in summary.schemas.values()}
        cid = {c.id: w.register_channel(c.topic, encoding.get(c.topic, c.message_encoding), sid[c.schema_id])
               for c in summary.channels.values()}
        if not drop_metadata:
            for m in reader.iter_metadata():
                w.add_metadata(m.name, m.metadata)
        for _, ch, msg in reader.iter_messages(log_time_order=True):
            w.add_message(cid[ch.id], msg.log_time, msg.data, msg.publish_time, msg.sequence)
        w.finish()


# --------------------------------------------------------------------------------------------------------- schemas
@pytest.mark.parametrize("name", ["geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/WrenchStamped",
                                  "tf2_msgs/msg/TFMessage", "sensor_msgs/msg/Image", "sensor_msgs/msg/CameraInfo"])
def test_msgdefs_are_complete_concatenated_ros2_definitions(name):
    text = ros2_msgdefs.msgdef(name)
    sections = text.split("=" * 80 + "\n")
    assert all(s.startswith("MSG: ") for s in sections[1:])
    assert "MSG: builtin_interfaces/Time" in text and "MSG: std_msgs/Header" in text
    assert name in generate_dynamic(name, text)


def test_camera_info_definition_carries_its_nested_dependencies():
    text = ros2_msgdefs.msgdef("sensor_msgs/msg/CameraInfo")
    assert "MSG: sensor_msgs/RegionOfInterest" in text
    tf = ros2_msgdefs.msgdef("tf2_msgs/msg/TFMessage")
    for dep in ("TransformStamped", "Transform", "Vector3", "Quaternion"):
        assert f"MSG: geometry_msgs/{dep}\n" in tf


# ------------------------------------------------------------------------------------------------------ round trip
def test_file_is_ros2_with_expected_types_and_metadata(tmp_path):
    trial, path, _ = write_and_read(tmp_path)
    assert path == tmp_path / "subject3_broccoli" / "7.mcap"
    with open(path, "rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        types = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        assert {summary.schemas[c.schema_id].encoding for c in summary.channels.values()} == {"ros2msg"}
        assert {c.message_encoding for c in summary.channels.values()} == {"cdr"}
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        # log times are the header stamps in ns
        log_times = [m.log_time for _, ch, m in reader.iter_messages(topics=["/forque/forqueSensor"])]
    tp = mcap_writer.default_topics()
    assert types == {tp["pose"]: "geometry_msgs/msg/PoseStamped", tp["wrench"]: "geometry_msgs/msg/WrenchStamped",
                     tp["tf_static"]: "tf2_msgs/msg/TFMessage", tp["colour"]: "sensor_msgs/msg/Image",
                     tp["depth"]: "sensor_msgs/msg/Image", tp["camera_info"]: "sensor_msgs/msg/CameraInfo"}
    assert meta[mcap_writer.METADATA_NAME] == {"participant": "3", "food": "broccoli", "trial": "7",
                                               "trial_id": "subject3_broccoli/7"}
    np.testing.assert_array_equal(log_times, mcap_writer.stamp_ns(trial.wrenches["t"].to_numpy()))


def test_writer_is_deterministic(tmp_path):
    a = write_trial(tmp_path / "a", make_trial(), CAM).read_bytes()
    b = write_trial(tmp_path / "b", make_trial(), CAM).read_bytes()
    assert a == b


def test_round_trip_recovers_every_table(tmp_path):
    trial, path, out = write_and_read(tmp_path)
    assert out["raw_problems"].empty
    assert out["raw_trial"].iloc[0].to_dict() == {
        "trial_id": "subject3_broccoli/7", "participant": 3, "food_raw": "broccoli", "trial": 7, "source": "mcap",
        "path": "subject3_broccoli/7.mcap"}
    poses = out["raw_poses"]
    # times come back bit-exact from sec/nanosec; positions exact; quaternions exactly the CSV reader's conversion
    np.testing.assert_array_equal(poses["t"], trial.poses["t"])
    np.testing.assert_array_equal(poses[["x", "y", "z"]], trial.poses[["x", "y", "z"]])
    q_csv = frames.rotation_from_file_euler(trial.poses["roll"], trial.poses["pitch"], trial.poses["yaw"]).as_quat()
    np.testing.assert_array_equal(poses[["qx", "qy", "qz", "qw"]], q_csv)
    rpy = frames.file_euler_from_rotation(frames.Rotation.from_quat(poses[["qx", "qy", "qz", "qw"]].to_numpy()))
    np.testing.assert_allclose(rpy, trial.poses[["roll", "pitch", "yaw"]], atol=1e-12)
    pd.testing.assert_frame_equal(out["raw_wrenches"], trial.wrenches.reset_index(drop=True))
    st = out["raw_static"]
    assert st["parent"].tolist() == ["world"] * 3 and st["child"].tolist() == trial.static["child"].tolist()
    np.testing.assert_array_equal(st[["x", "y", "z"]], trial.static[["x", "y", "z"]])
    q_st = frames.rotation_from_file_euler(trial.static["roll"], trial.static["pitch"], trial.static["yaw"]).as_quat()
    np.testing.assert_array_equal(st[["qx", "qy", "qz", "qw"]], q_st)
    assert out["raw_camera"].iloc[0].to_dict() == {"frame_id": CAM.frame_id, "width": 64, "height": 48,
                                                   "fx": 600.0, "fy": 601.0, "cx": 32.0, "cy": 24.0}


def test_round_trip_images_rows_and_first_pixels(tmp_path):
    trial, path, out = write_and_read(tmp_path)
    im = out["raw_images"]
    assert im["kind"].tolist() == ["depth"] * 4 + ["rgb"] * 4
    stems = [s for s, _, _ in trial.images]
    for kind, topic in (("rgb", "/camera/color/image_raw"), ("depth", "/camera/aligned_depth_to_color/image_raw")):
        rows = im[im["kind"] == kind].reset_index(drop=True)
        assert rows["stamp"].tolist() == stems
        np.testing.assert_allclose(rows["t"], np.array(stems) * 1e-9, rtol=0, atol=1e-6)
        assert rows["ref"].tolist() == [f"{topic}@{s}" for s in stems]   # log_time = stamp
        assert rows["encoded"].iloc[0] is not None and rows["encoded"].iloc[1:].isna().all()
        assert (rows["width"] == 64).all() and (rows["height"] == 48).all() and (rows["error"] == "").all()
    rgb = cv2.imdecode(np.frombuffer(im[im.kind == "rgb"]["encoded"].iloc[0], np.uint8), cv2.IMREAD_UNCHANGED)
    depth = cv2.imdecode(np.frombuffer(im[im.kind == "depth"]["encoded"].iloc[0], np.uint8), cv2.IMREAD_UNCHANGED)
    # colour: exactly the pixels the CSV layout's JPEG decodes to, back in BGR order
    np.testing.assert_array_equal(rgb, jpeg_pixels(trial.images[0][1]))
    assert depth.dtype == np.uint16
    np.testing.assert_array_equal(depth, trial.images[0][2])


def test_bgr8_colour_and_ms_stems_round_trip(tmp_path):
    trial = make_trial(stamp_unit=1e-3)
    _, _, out = write_and_read(tmp_path, trial=trial, colour_encoding="bgr8", jpeg_quality=None)
    im = out["raw_images"]
    rgb = cv2.imdecode(np.frombuffer(im[im.kind == "rgb"]["encoded"].iloc[0], np.uint8), cv2.IMREAD_COLOR)
    np.testing.assert_array_equal(rgb, trial.images[0][1])     # no JPEG: the raw pixels
    assert im[im.kind == "rgb"]["stamp"].tolist() == [s * 1_000_000 for s, _, _ in trial.images]  # ms -> ns


def test_compressed_colour_decodes_like_the_csv_jpeg(tmp_path):
    trial = make_trial()
    _, path, out = write_and_read(tmp_path, trial=trial, colour_encoding="jpeg")
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    types = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
    assert types["/camera/color/image_raw"] == "sensor_msgs/msg/CompressedImage"
    im = out["raw_images"]
    rgb = im[im.kind == "rgb"]
    assert out["raw_problems"].empty and rgb["encoded"].notna().sum() == 1
    assert (rgb["width"].tolist(), rgb["height"].tolist()) == ([64, 0, 0, 0], [48, 0, 0, 0])  # later: not decoded
    np.testing.assert_array_equal(cv2.imdecode(np.frombuffer(rgb["encoded"].iloc[0], np.uint8), cv2.IMREAD_COLOR),
                                  jpeg_pixels(trial.images[0][1]))


def test_poses_on_tf_with_fork_tip_child_frame(tmp_path):
    trial = make_trial()
    topics = {"pose": "/tf", "fork_tip_frame": "ForkTip"}
    _, _, out = write_and_read(tmp_path, trial=trial, params={"topics": topics}, topics=topics)
    assert out["raw_problems"].empty
    np.testing.assert_array_equal(out["raw_poses"][["x", "y", "z"]], trial.poses[["x", "y", "z"]])
    # the same file read with the default child frame finds no fork-tip transform: a clear fatal problem
    _, _, out2 = write_and_read(tmp_path / "b", trial=trial, params={"topics": {"pose": "/tf"}}, topics=topics)
    assert "mcap_missing_topic" in fatal_rules(out2) and out2["raw_poses"].empty


def test_poses_outside_the_world_frame_are_fatal(tmp_path):
    _, _, out = write_and_read(tmp_path, topics={"world_frame": "TableBody"})
    assert fatal_rules(out) == {"mcap_pose_frame"} and out["raw_poses"].empty
    assert "'TableBody'" in out["raw_problems"]["value"].iloc[0]


def test_only_first_images_are_fully_decoded(tmp_path, monkeypatch):
    calls = []

    class CountingFactory(mcap_layout.DecoderFactory):
        def decoder_for(self, message_encoding, schema):
            dec = super().decoder_for(message_encoding, schema)
            return lambda data: (calls.append(schema.name), dec(data))[1]

    monkeypatch.setattr(mcap_layout, "DecoderFactory", CountingFactory)
    trial, _, out = write_and_read(tmp_path, trial=make_trial(n_img=6))
    assert len(out["raw_images"]) == 12
    assert calls.count("sensor_msgs/msg/Image") == 2          # first colour + first depth
    assert calls.count("sensor_msgs/msg/CameraInfo") == 1
    assert calls.count("geometry_msgs/msg/PoseStamped") == len(trial.poses)


def test_metadata_identifies_trial_even_if_renamed_and_name_is_fallback(tmp_path):
    trial = make_trial()
    path = write_trial(tmp_path / "a", trial, CAM)
    (tmp_path / "raw" / "misc").mkdir(parents=True)
    shutil.copy(path, tmp_path / "raw" / "recording.mcap")   # top level: identified by its metadata
    (tmp_path / "raw" / "subject5_carrot").mkdir()
    rewrite(path, tmp_path / "raw" / "subject5_carrot" / "2.mcap", drop_metadata=True)
    (tmp_path / "raw" / "ground_truth").mkdir()
    shutil.copy(path, tmp_path / "raw" / "ground_truth" / "x.mcap")
    shutil.copy(path, tmp_path / "raw" / "misc" / "other.mcap")  # not a documented place: never looked at
    rewrite(path, tmp_path / "raw" / "unnamed.mcap", drop_metadata=True)
    found = {s["path"]: s for s in mcap_layout.discover(tmp_path / "raw")}
    assert set(found) == {"recording.mcap", "subject5_carrot/2.mcap", "unnamed.mcap"}
    # neither metadata nor a parsable name: still listed (by its path), and read() says why it is unusable
    assert found["unnamed.mcap"]["trial_id"] == "unnamed.mcap"
    assert fatal_rules(mcap_layout.read(found["unnamed.mcap"], {})) == {"mcap_no_metadata"}
    assert found["recording.mcap"]["trial_id"] == "subject3_broccoli/7"
    assert found["subject5_carrot/2.mcap"]["trial_id"] == "subject5_carrot/2"
    assert found["subject5_carrot/2.mcap"]["root"] == str((tmp_path / "raw").resolve())
    out = mcap_layout.read(found["subject5_carrot/2.mcap"], {})
    assert out["raw_problems"].empty and len(out["raw_poses"]) == len(trial.poses)


# ------------------------------------------------------------------------------------------------------- bad input
def test_truncated_file_falls_back_to_linear_scan(tmp_path):
    trial = make_trial(n_pose=400, n_wrench=1600, n_img=8)
    path = write_trial(tmp_path, trial, CAM, chunk_size=16 * 1024)
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * 0.7)])
    out = mcap_layout.read(source_for(path, tmp_path), {})
    p = out["raw_problems"]
    assert p["rule"].tolist() == ["mcap_truncated"] and not p["fatal"].any()
    n = len(out["raw_poses"])
    assert 0 < n < len(trial.poses)
    np.testing.assert_array_equal(out["raw_poses"][["x", "y", "z"]], trial.poses[["x", "y", "z"]].iloc[:n])
    assert out["raw_trial"]["trial_id"].iloc[0] == "subject3_broccoli/7"   # metadata comes first, survives the cut
    assert out["raw_images"]["encoded"].notna().sum() == 2


def test_truncated_to_nothing_usable_is_fatal(tmp_path):
    path = write_trial(tmp_path, make_trial(), CAM, chunk_size=16 * 1024)
    data = path.read_bytes()
    path.write_bytes(data[:400])          # header, metadata, no complete chunk
    out = mcap_layout.read(source_for(path, tmp_path), {})
    assert {"mcap_missing_topic"} <= fatal_rules(out)
    assert out["raw_poses"].empty and list(out["raw_poses"].columns) == ["t", "x", "y", "z", "qx", "qy", "qz", "qw"]
    path.write_bytes(data[:5])            # not even the magic
    out = mcap_layout.read({**source_for(path, tmp_path), "trial": 7}, {})
    assert fatal_rules(out) == {"mcap_unreadable"}
    assert set(out) == set(mcap_layout.COLS) | {"raw_trial"}


@pytest.mark.parametrize("role", ["pose", "wrench", "tf_static", "colour", "depth", "camera_info"])
def test_missing_topic_is_fatal(tmp_path, role):
    _, _, out = write_and_read(tmp_path, topics={role: None})
    p = out["raw_problems"]
    assert p["rule"].tolist() == ["mcap_missing_topic"] and p["fatal"].all()
    assert p["value"].iloc[0].startswith(f"{role}:")


def test_topic_override_reads_renamed_topic(tmp_path):
    _, _, out = write_and_read(tmp_path, topics={"wrench": "/ft"}, params={"topics": {"wrench": "/ft"}})
    assert out["raw_problems"].empty and len(out["raw_wrenches"]) == 400
    _, _, out = write_and_read(tmp_path / "b", topics={"wrench": "/ft"})
    assert fatal_rules(out) == {"mcap_missing_topic"}


@pytest.mark.parametrize("compression", ["zstd", "none"])
def test_corrupted_chunk_is_fatal(tmp_path, compression):
    path = write_trial(tmp_path, make_trial(), CAM, chunk_size=16 * 1024, compression=compression)
    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    c = chunks[len(chunks) // 2]
    data = bytearray(path.read_bytes())
    mid = c.chunk_start_offset + c.chunk_length // 2      # inside the chunk's (compressed) records
    data[mid:mid + 8] = bytes(b ^ 0xFF for b in data[mid:mid + 8])
    path.write_bytes(bytes(data))
    out = mcap_layout.read(source_for(path, tmp_path), {})
    assert "mcap_chunk_crc" in fatal_rules(out)


def test_unknown_message_encoding_is_fatal(tmp_path):
    path = write_trial(tmp_path / "a", make_trial(), CAM)
    dst = tmp_path / "raw" / "subject3_broccoli" / "7.mcap"
    dst.parent.mkdir(parents=True)
    rewrite(path, dst, encoding={"/forque/forqueSensor": "protobuf"})
    out = mcap_layout.read(source_for(dst, tmp_path / "raw"), {})
    p = out["raw_problems"]
    assert p["rule"].tolist() == ["mcap_unknown_encoding"] and p["fatal"].all()   # not also "missing"
    assert "/forque/forqueSensor" in p["value"].iloc[0] and "protobuf" in p["value"].iloc[0]
    assert out["raw_wrenches"].empty and len(out["raw_poses"]) == 100


def test_image_size_disagreeing_with_camera_info_is_fatal(tmp_path):
    cam = Camera(CAM.frame_id, 640, 480, 600.0, 601.0, 320.0, 240.0)
    _, _, out = write_and_read(tmp_path, camera=cam)
    p = out["raw_problems"]
    assert set(p["rule"]) == {"mcap_image_size"} and p["fatal"].all() and len(p) == 2   # one row per kind
    assert "640x480" in p["value"].iloc[0] and "64x48" in p["value"].iloc[0]
    assert (out["raw_images"]["error"].str.contains("!= camera_info")).all()


def test_ingest_turns_fatal_mcap_problems_into_exclusions_and_keeps_truncated(tmp_path):
    from stages import ingest
    params = dict(ingest.STAGE["params"])
    _, _, out = write_and_read(tmp_path / "a", topics={"depth": None})
    ex = run_stage(ingest, out, params)["exclusions"]
    assert ex["rule"].tolist() == ["mcap_missing_topic"] and "depth" in ex["value"].iloc[0]
    trial = make_trial(n_pose=400, n_wrench=1600, n_img=8)
    path = write_trial(tmp_path / "b", trial, CAM, chunk_size=16 * 1024)
    path.write_bytes(path.read_bytes()[: int(path.stat().st_size * 0.7)])
    res = run_stage(ingest, mcap_layout.read(source_for(path, tmp_path / "b"), params), params)
    assert "exclusions" not in res and res["trials"]["warnings"].iloc[0].startswith("mcap_truncated")
    assert 0 < len(res["poses"]) < len(trial.poses)


def test_damaged_files_never_raise(tmp_path):
    """Cuts and byte flips anywhere (header, chunks, schemas, summary, footer): problem rows, never an exception."""
    path = write_trial(tmp_path, make_trial(), CAM, chunk_size=16 * 1024)
    orig = path.read_bytes()
    src = source_for(path, tmp_path)
    rng = np.random.default_rng(1)
    damaged = [orig[:cut] for cut in np.linspace(0, len(orig) - 1, 20).astype(int)]
    for pos in rng.integers(0, len(orig) - 4, 60):
        d = bytearray(orig)
        d[pos:pos + 4] = bytes(b ^ 0x5A for b in d[pos:pos + 4])
        damaged.append(bytes(d))
    n_problem = 0
    for data in damaged:
        path.write_bytes(data)
        out = mcap_layout.read(src, {})
        assert set(out) == set(mcap_layout.COLS) | {"raw_trial"}
        for name, cols in mcap_layout.COLS.items():
            assert list(out[name].columns) == cols
        n_problem += not out["raw_problems"].empty
    assert n_problem >= 60     # every cut and most flips are reported
