"""Ingest: synthetic recordings come back intact; every malformed trial is excluded with file, rule and value."""
from __future__ import annotations

import zlib

import cv2
import numpy as np
import pandas as pd
import pytest

from conftest import copy_trials, run_stage
from pipeline import catalog, store
from pipeline.runner import RunConfig, Runner
from stages.common import frames


def ingest(raw, tmp_path, **kw):
    """Ingest through the runner; (manifest, data root), the manifest None when it excluded every trial (the run
    fails then, but its tables and exclusion rows are written to be read)."""
    from pipeline.stage import StageError
    cfg = RunConfig(data=tmp_path / "data", raw=raw, reports=tmp_path / "reports", manifests=tmp_path / "man",
                    workers=1, **kw)
    try:
        return Runner(cfg, log=lambda *a: None).run(["ingest"]), cfg.data
    except StageError as exc:
        if "no trial was accepted" not in str(exc):
            raise
        return None, cfg.data


def test_synth_then_ingest_recovers_poses_and_wrenches(synth_raw, tmp_path):
    ids = copy_trials(synth_raw, tmp_path / "raw", n=3)
    _, data = ingest(tmp_path / "raw", tmp_path)
    trials, poses, wrenches = (catalog.load(n, data) for n in ("trials", "poses", "wrenches"))
    assert sorted(trials["trial_id"]) == sorted(ids)
    for tid in ids:
        sub, trial = tid.split("/")
        raw = pd.read_csv(tmp_path / "raw" / sub / f"{trial}_wrenches_poses.csv")
        is_pose = raw.iloc[:, 7].notna()
        rp, rw = raw[is_pose].to_numpy(float), raw[~is_pose].to_numpy(float)
        p = poses[poses.trial_id == tid]
        w = wrenches[wrenches.trial_id == tid]
        np.testing.assert_allclose(p[["t", "x", "y", "z"]].to_numpy(), rp[:, [0, 7, 8, 9]], rtol=0, atol=1e-12)
        np.testing.assert_allclose(w[["t", "fx", "fy", "fz", "tx", "ty", "tz"]].to_numpy(), rw[:, :7], atol=1e-12)
        # robot convention: R_robot = R_file * Rz(+90 deg)
        r_file = frames.rotation_from_file_euler(rp[:, 10], rp[:, 11], rp[:, 12])
        r_robot = frames.robot_fork_rotation(r_file)
        got = frames.Rotation.from_quat(p[["qx", "qy", "qz", "qw"]].to_numpy())
        assert np.allclose((got.inv() * r_robot).magnitude(), 0, atol=1e-9)
        np.testing.assert_allclose(p[["rx", "ry", "rz"]].to_numpy(), frames.xyz_euler(r_robot), atol=1e-9)
        row = trials[trials.trial_id == tid].iloc[0]
        assert row.n_poses == is_pose.sum() and row.n_wrenches == (~is_pose).sum()
        assert row.t_start <= min(p.t.min(), w.t.min())


def _corrupt_csv(path, edit):
    lines = path.read_text().splitlines()
    path.write_text("\n".join(edit(lines)) + "\n")


def _first_pose_line(lines):
    return next(i for i, line in enumerate(lines[1:], 1) if line.split(",")[7] != "")


def _set_cell(lines, i, col, value):
    cells = lines[i].split(",")
    cells[col] = value
    lines[i] = ",".join(cells)
    return lines


CASES = {
    "missing_file": lambda d: d["wp"].unlink(),
    "empty_file": lambda d: d["wp"].write_bytes(b""),
    "row_neither_wrench_nor_pose": lambda d: _corrupt_csv(
        d["wp"], lambda ls: _set_cell(ls, _first_pose_line(ls), 1, "0.5")),
    "non_numeric": lambda d: _corrupt_csv(d["wp"], lambda ls: _set_cell(ls, _first_pose_line(ls), 8, "abc")),
    "nan_value": lambda d: _corrupt_csv(d["wp"], lambda ls: _set_cell(ls, _first_pose_line(ls), 9, "nan")),
    "non_monotonic_time": lambda d: _corrupt_csv(d["wp"], lambda ls: ls[:1] + [ls[5]] + ls[1:5] + ls[6:]),
    "missing_static_frame": lambda d: _corrupt_csv(d["st"], lambda ls: [x for x in ls if "MouthBody" not in x]),
    "unreadable_image": lambda d: sorted(d["img"].glob("*_rgb.jpg"))[0].write_bytes(b"not a jpeg"),
}


@pytest.mark.parametrize("rule", sorted(CASES))
def test_malformed_trial_is_excluded_and_the_run_goes_on(synth_raw, tmp_path, rule):
    ids = copy_trials(synth_raw, tmp_path / "raw", n=2)
    bad = ids[0]
    sub, trial = bad.split("/")
    d = tmp_path / "raw" / sub
    CASES[rule]({"wp": d / f"{trial}_wrenches_poses.csv", "st": d / f"{trial}_static_transforms.csv",
                 "img": d / trial})
    _, data = ingest(tmp_path / "raw", tmp_path)
    trials, exc = catalog.load("trials", data), catalog.load("exclusions", data)
    assert list(trials["trial_id"]) == [ids[1]]
    assert list(exc["trial_id"]) == [bad]
    row = exc.iloc[0]
    assert row.rule == rule and row.stage == "ingest"
    assert sub in row.file  # names the file (or the trial folder)
    if rule in ("non_numeric", "row_neither_wrench_nor_pose"):
        assert "line" in row.value


def test_every_trial_on_disk_is_accounted_for(synth_raw, tmp_path):
    ids = copy_trials(synth_raw, tmp_path / "raw")
    sub, trial = ids[-1].split("/")
    (tmp_path / "raw" / sub / f"{trial}_static_transforms.csv").unlink()
    _, data = ingest(tmp_path / "raw", tmp_path)
    seen = set(catalog.load("trials", data)["trial_id"]) | set(catalog.load("exclusions", data)["trial_id"])
    assert seen == set(ids)
    assert len(catalog.load("trials", data)) == len(ids) - 1


def test_a_run_where_every_trial_is_excluded_fails_and_changes_nothing_downstream(synth_raw, tmp_path):
    """Bad input loses nothing: the run fails at ingest naming the count and the rule, the exclusion rows are there to
    read (each value readable), and nothing after ingest is written."""
    from pipeline.stage import StageError
    ids = copy_trials(synth_raw, tmp_path / "raw", n=2)
    for tid in ids:
        sub, trial = tid.split("/")
        (tmp_path / "raw" / sub / f"{trial}_static_transforms.csv").unlink()
    cfg = RunConfig(data=tmp_path / "data", raw=tmp_path / "raw", reports=tmp_path / "reports",
                    manifests=tmp_path / "man", workers=1)
    with pytest.raises(StageError, match=r"no trial was accepted by ingest: 2 excluded \(missing_file 2\)"):
        Runner(cfg, log=lambda *a: None).run(["schema_points", "report_extraction", "report_food"])
    exc = catalog.load("exclusions", cfg.data)
    assert set(exc["trial_id"]) == set(ids)
    assert all(v.endswith("_static_transforms.csv not found") for v in exc["value"]), exc["value"].tolist()
    assert "missing_file: ;" not in "".join(exc["reason"]) and all(r.strip(" ;:") for r in exc["reason"])
    assert catalog.load("trials", cfg.data).empty   # to be read, but ingest stays stale: it fails again next time
    assert not (cfg.data / "smoothed_poses.parquet").exists() and not (cfg.data / "schema_points.parquet").exists()
    assert not (cfg.reports).exists() and "ingest" not in store.load_lock(cfg.data)["stages"]


def test_zero_norm_quaternion_is_an_exclusion_not_a_crash(synth_raw, tmp_path):
    from stages.common import raw
    from stages import ingest
    copy_trials(synth_raw, tmp_path / "raw", n=1)
    source = raw.discover(tmp_path / "raw")[0]
    tables = raw.read(source)
    tables["raw_poses"].loc[3, ["qx", "qy", "qz", "qw"]] = 0.0  # as an MCAP PoseStamped may carry
    out = run_stage(ingest, tables, ingest.STAGE["params"])
    assert list(out) == ["exclusions"] and out["exclusions"].iloc[0]["rule"] == "bad_quaternion"


def test_fast_and_careful_csv_paths_read_the_same_tables(synth_raw, tmp_path, monkeypatch):
    """A clean CSV is parsed in one go straight to floats; anything unusual takes the careful cell-by-cell path that
    names the problem. On clean files (here also with CRLF line ends and spaces after commas) both give the same
    tables, value for value and dtype for dtype."""
    from stages.common import raw
    from stages.common.raw import csv_layout
    ids = copy_trials(synth_raw, tmp_path / "raw", n=2)
    sub, trial = ids[1].split("/")
    for f in (tmp_path / "raw" / sub).glob(f"{trial}_*.csv"):
        f.write_bytes(f.read_bytes().replace(b",", b", ").replace(b"\n", b"\r\n"))
    sources = raw.discover(tmp_path / "raw")
    fast_files = []

    def spy(fast_path):
        def read(*args, **kw):
            fast_files.append(fast_path(*args, **kw))
            return fast_files[-1]
        return read

    fast_paths = ("_clean_csv", "_small_clean_csv")  # pandas' reader; the few-row files' split and to_numeric
    for name in fast_paths:
        monkeypatch.setattr(csv_layout, name, spy(getattr(csv_layout, name)))
    csv_layout._CAMERAS.clear()
    fast = [raw.read(s) for s in sources]
    # the fast paths read every file: two trials' two CSVs and the shared intrinsics (parsed once)
    assert len(fast_files) == 5 and all(f is not None for f in fast_files)
    for name in fast_paths:
        monkeypatch.setattr(csv_layout, name, lambda *a, **k: None)
    csv_layout._CAMERAS.clear()
    careful = [raw.read(s) for s in sources]
    for f, c in zip(fast, careful):
        assert list(f) == list(c)
        for name in f:
            pd.testing.assert_frame_equal(f[name], c[name], check_exact=True)
    assert len(fast[1]["raw_poses"]) > 0 and fast[1]["raw_problems"].empty


def test_camera_intrinsics_edited_in_place_are_read_anew(synth_raw, tmp_path):
    """The intrinsics file is parsed once per content, not once per path: an edit of the same size is seen."""
    from stages.common import raw
    copy_trials(synth_raw, tmp_path / "raw", n=1)
    source = raw.discover(tmp_path / "raw")[0]
    cam = tmp_path / "raw" / "camera_intrinsics.csv"
    header, row = cam.read_text().splitlines()[:2]
    fx = row.split(",")[4]
    before = raw.read(source)["raw_camera"]
    cam.write_text(f"{header}\n{row.replace(fx, fx[:-1] + ('1' if fx[-1] != '1' else '2'), 1)}\n")
    after = raw.read(source)["raw_camera"]
    assert len(cam.read_text()) == len(header) + len(row) + 2  # same size
    assert after.at[0, "fx"] != before.at[0, "fx"]
    after.loc[0, "fx"] = -1.0  # a caller's edit stays its own
    assert raw.read(source)["raw_camera"].at[0, "fx"] == pd.to_numeric(cam.read_text().splitlines()[1].split(",")[4])
    cam.write_text(f"{header}\n{row.replace(fx, 'abc', 1)}\n")
    problems = raw.read(source)["raw_problems"]
    assert list(problems["rule"]) == ["non_numeric"] and "camera_intrinsics" in problems.iloc[0]["file"]


def test_infinite_intrinsics_are_an_exclusion(synth_raw, tmp_path):
    from stages.common import raw
    from stages import ingest
    copy_trials(synth_raw, tmp_path / "raw", n=1)
    cam = tmp_path / "raw" / "camera_intrinsics.csv"
    header, row = cam.read_text().splitlines()[:2]
    cells = row.split(",")
    cells[header.split(",").index("Width")] = "inf"
    cam.write_text(f"{header}\n{','.join(cells)}\n")
    out = run_stage(ingest, raw.read(raw.discover(tmp_path / "raw")[0]), dict(ingest.STAGE["params"]))
    assert out["exclusions"]["rule"].tolist() == ["missing_camera"] and "trials" not in out


def test_discovery_looks_only_at_the_documented_places(synth_raw, tmp_path):
    """Issue 10: never an unbounded walk (`--raw /tmp` must not read other programs' MCAP files)."""
    from stages.common import raw
    from stages.common.raw import input_files
    rawdir = tmp_path / "raw"
    ids = copy_trials(synth_raw, rawdir, n=2)
    for rel in ("other_program/session/rec.mcap", "cache/x.mcap", "ground_truth/y.mcap", ".hidden/z.mcap"):
        (rawdir / rel).parent.mkdir(parents=True, exist_ok=True)
        (rawdir / rel).write_bytes(b"not ours")
    sub = ids[0].split("/")[0]
    (rawdir / sub / "1234567890").mkdir()            # 10 digits: not a trial number any column holds
    (rawdir / "subject1234567890_rice").mkdir()
    (rawdir / "3_wrenches_poses.csv").write_text("Time (sec)\n")   # a trial file outside any subject folder
    found = {s["trial_id"]: s for s in raw.discover(rawdir)}
    assert {t for t, s in found.items() if s["source"] == "csv"} == set(ids)
    assert {t for t, s in found.items() if s["source"] == "unrecognised"} == {
        f"{sub}/1234567890", "subject1234567890_rice", "3_wrenches_poses.csv"}
    assert not [s for s in found.values() if s["source"] == "mcap"]
    listed = input_files(rawdir)
    assert not [f for f in listed if f.endswith(".mcap")]
    assert "camera_intrinsics.csv" in listed and f"{ids[0]}_static_transforms.csv" in listed


def test_a_fifo_is_never_opened(synth_raw, tmp_path):
    import os
    import threading
    rawdir = tmp_path / "raw"
    ids = copy_trials(synth_raw, rawdir, n=1)
    sub, trial = ids[0].split("/")
    (rawdir / sub / trial / "1_rgb.jpg").unlink(missing_ok=True)
    os.mkfifo(rawdir / sub / trial / "1_rgb.jpg")       # the earliest colour image, as a FIFO
    (rawdir / "camera_intrinsics.csv").unlink()
    os.mkfifo(rawdir / "camera_intrinsics.csv")
    os.mkfifo(rawdir / sub / "2.mcap")
    out = {}   # every trial is excluded here, so the run fails and ingest() returns no manifest
    t = threading.Thread(target=lambda: out.update(done=ingest(rawdir, tmp_path)[1]), daemon=True)
    t.start()
    t.join(120)
    assert not t.is_alive(), "ingest blocked on a FIFO"
    assert out["done"] == tmp_path / "data"   # ingest returned (no error in the thread)
    exc = catalog.load("exclusions", tmp_path / "data").set_index("trial_id")
    assert exc.loc[ids[0], "rule"] == "not_regular_file"
    assert exc.loc[ids[0], "file"] == str(rawdir / "camera_intrinsics.csv")
    mc = exc.loc[f"{sub}/2"]
    assert (mc["rule"], mc["file"]) == ("not_regular_file", str((rawdir / sub / "2.mcap").resolve()))


@pytest.mark.parametrize("mode", ["drop", "exclude", "keep"])
def test_rows_written_twice_follow_the_repeated_samples_param(synth_raw, tmp_path, mode):
    ids = copy_trials(synth_raw, tmp_path / "raw", n=1)
    sub, trial = ids[0].split("/")
    wp = tmp_path / "raw" / sub / f"{trial}_wrenches_poses.csv"
    clean = pd.read_csv(wp)
    _corrupt_csv(wp, lambda ls: ls[:1] + [x for line in ls[1:] for x in (line, line)])
    _, data = ingest(tmp_path / "raw", tmp_path, overrides={"ingest": {"repeated_samples": mode}})
    exc, trials = catalog.load("exclusions", data), catalog.load("trials", data)
    if mode == "exclude":
        assert exc["rule"].tolist() == ["repeated_samples"] and trials.empty
        return
    assert exc.empty and "repeated_samples" in trials["warnings"].iloc[0]
    n = int(clean.iloc[:, 7].notna().sum())
    assert trials["n_poses"].iloc[0] == (n if mode == "drop" else 2 * n)


def _png_with_bad_data(png: bytes) -> bytes:
    """The PNG with bytes of its compressed pixel data flipped and every CRC made right again: only decoding finds it."""
    out, i = bytearray(png[:8]), 8
    while i < len(png):
        n = int.from_bytes(png[i:i + 4], "big")
        kind, data = png[i + 4:i + 8], bytearray(png[i + 8:i + 8 + n])
        if kind == b"IDAT":
            data[2:40] = bytes(b ^ 0xFF for b in data[2:40])
        out += n.to_bytes(4, "big") + kind + data + zlib.crc32(kind + data).to_bytes(4, "big")
        i += 12 + n
    return bytes(out)


def test_ingest_checks_image_headers_and_first_frame_decodes(synth_raw, tmp_path):
    """Ingest reads the first images' headers and PNG CRCs without decoding the pixels (first_frame decodes them):
    a truncated depth PNG and an 8-bit one are ingest's unreadable_image; a PNG whose compressed data is corrupt
    under valid CRCs passes ingest and is first_frame's no_image, naming the file. Every trial is accounted for."""
    ids = copy_trials(synth_raw, tmp_path / "raw", n=4)
    depth = {}
    for tid in ids:
        sub, trial = tid.split("/")
        depth[tid] = sorted((tmp_path / "raw" / sub / trial).glob("*_depth.png"))[0]
    truncated, eight_bit, bad_data, good = ids
    depth[truncated].write_bytes(depth[truncated].read_bytes()[:-2000])
    cv2.imwrite(str(depth[eight_bit]), np.zeros((480, 640), np.uint8))
    depth[bad_data].write_bytes(_png_with_bad_data(depth[bad_data].read_bytes()))
    cfg = RunConfig(data=tmp_path / "data", raw=tmp_path / "raw", reports=tmp_path / "reports",
                    manifests=tmp_path / "man", workers=1)
    Runner(cfg, log=lambda *a: None).run(["first_frame"])
    exc = catalog.load("exclusions", cfg.data).set_index("trial_id")
    assert set(exc.index) == {truncated, eight_bit, bad_data}
    for tid, stage, rule in ((truncated, "ingest", "unreadable_image"), (eight_bit, "ingest", "unreadable_image"),
                             (bad_data, "first_frame", "no_image")):
        assert (exc.loc[tid, "stage"], exc.loc[tid, "rule"]) == (stage, rule), exc.loc[tid].to_dict()
        assert depth[tid].name in exc.loc[tid, "file"]
    assert "16-bit" in exc.loc[eight_bit, "value"]
    assert list(catalog.load("surfaces", cfg.data)["trial_id"]) == [good]


@pytest.mark.parametrize("edit", ["blank line", "whitespace line", "quoted cell", "inf", "empty cell", "non-number"])
def test_the_static_transforms_fast_path_reads_what_the_careful_path_reads(synth_raw, tmp_path, monkeypatch, edit):
    """The few-row fast path (line split + pd.to_numeric) gives the table and problems of the careful path on unusual
    but readable files, or leaves them to it."""
    from stages.common.raw import csv_layout
    ids = copy_trials(synth_raw, tmp_path / "raw", n=1)
    sub, trial = ids[0].split("/")
    path = tmp_path / "raw" / sub / f"{trial}_static_transforms.csv"
    text = path.read_text()
    first, rest = text.split("\n", 1)
    text = {"blank line": first + "\n\n" + rest, "whitespace line": first + "\n   \n" + rest,
            "quoted cell": text.replace("world", '"world"', 1), "inf": text.replace(",0,", ",inf,", 1),
            "empty cell": text.replace(",0,", ",,", 1), "non-number": text.replace(",0,", ",abc,", 1)}[edit]
    assert text != path.read_text()  # the edit applies to this file
    path.write_text(text)
    fast_problems, careful_problems = csv_layout._Problems(), csv_layout._Problems()
    fast = csv_layout._static(path, fast_problems)
    monkeypatch.setattr(csv_layout, "_small_clean_csv", lambda *a, **k: None)
    careful = csv_layout._static(path, careful_problems)
    pd.testing.assert_frame_equal(fast, careful, check_exact=True)
    assert list(fast_problems) == list(careful_problems)
    assert len(fast) == 3 and bool(fast_problems) == (edit == "non-number")  # only a non-number is reported here
