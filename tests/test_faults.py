"""Fault injection through `acqlib run schema_points` (issue 14): one damaged copy of the default synthetic set, one
fault per trial (or per extra folder), against a clean run of the same raw folder.

For every fault: the run exits 0, every trial on disk ends up in `trials` or `exclusions`, the trials no fault touched
have byte-identical rows in every artifact, and the damaged trial's exclusion has the expected rule and names the
damaged file. Classes (issue 14): 1 duplicates, 2 columns by name, 3 physical ranges, 4 repeated samples, 5 files that
are not regular, 8 unrecognised layout (and the documented readings of case and underscores), 10 readable rows.
Classes 6 (staleness) and 9 (two runs) have their own tests below.
"""
from __future__ import annotations

import dataclasses
import functools
import os
import shutil
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from conftest import copy_trials
from pipeline import catalog, cli, store
from stages.common import raw
from pipeline.runner import RunConfig, Runner

TABLES = ["trials", "poses", "wrenches", "static_transforms", "camera", "images", "image_index", "smoothed_poses",
          "surfaces", "food_items", "segments", "accepted", "food_frames", "schema_points"]


def acqlib(*args, root: Path) -> int:
    """`acqlib ARGS` in-process with explicit output folders; its exit code."""
    argv = [*args, "--reports", str(root / "reports"), "--manifests", str(root / "manifests"), "--workers", "1"]
    try:
        return cli.main(argv)
    except SystemExit as e:  # argparse and friends
        return int(e.code or 0)


@functools.lru_cache(maxsize=64)
def _table(data: Path, name: str) -> pd.DataFrame:
    return catalog.load(name, data)


def rows(data: Path, name: str, tid: str) -> bytes:
    """One trial's rows of an artifact, as Parquet bytes (tables are read once per run folder)."""
    df = _table(data, name)
    return store.parquet_bytes(df[df["trial_id"] == tid].reset_index(drop=True))


# ------------------------------------------------------------------------------------------------ the damage
def _lines(p: Path) -> list[str]:
    return p.read_text().splitlines()


def _write(p: Path, lines: list[str]) -> None:
    p.write_text("\n".join(lines) + "\n")


def _is_pose(line: str) -> bool:
    return line.split(",")[7] != ""


def _edit_cell(p: Path, kind: str, col: int, value, which: float = 0.5) -> None:
    """Set column `col` of the wrench/pose row at fraction `which` of those rows (value: str or f(old) -> str)."""
    ls = _lines(p)
    idx = [i for i in range(1, len(ls)) if _is_pose(ls[i]) == (kind == "pose")]
    i = idx[int(which * (len(idx) - 1))]
    cells = ls[i].split(",")
    cells[col] = value(cells[col]) if callable(value) else value
    ls[i] = ",".join(cells)
    _write(p, ls)


def _swap_columns(p: Path, a: list[int], b: list[int]) -> None:
    out = []
    for line in _lines(p):
        c = line.split(",")
        for i, j in zip(a, b):
            c[i], c[j] = c[j], c[i]
        out.append(",".join(c))
    _write(p, out)


def _every_row_twice(p: Path) -> None:
    ls = _lines(p)
    _write(p, ls[:1] + [x for line in ls[1:] for x in (line, line)])


def _pose_repeated_with_other_value(p: Path) -> None:
    ls = _lines(p)
    i = [k for k in range(1, len(ls)) if _is_pose(ls[k])][100]
    c = ls[i].split(",")
    c[7] = repr(float(c[7]) + 0.001)
    ls.insert(i + 1, ",".join(c))
    _write(p, ls)


def _only_three_poses(p: Path) -> None:
    ls = _lines(p)
    poses = [k for k in range(1, len(ls)) if _is_pose(ls[k])]
    _write(p, [ls[k] for k in range(len(ls)) if k == 0 or not _is_pose(ls[k]) or k in poses[:3]])


def _fifo(p: Path) -> None:
    p.unlink()
    os.mkfifo(p)


def _zero_depth(d: Path) -> None:
    import cv2
    first = sorted(d.glob("*_depth.png"))[0]
    cv2.imwrite(str(first), np.zeros((480, 640), np.uint16))


# trial index in the clean set -> (what is damaged, rule, which file the row must name, damage(paths))
FAULTS = {
    2: ("force and torque columns swapped, headers too", "bad_header", "wp",
        lambda f: _swap_columns(f["wp"], [1, 2, 3], [4, 5, 6])),
    3: ("pose x and z columns swapped, headers too", "bad_header", "wp",
        lambda f: _swap_columns(f["wp"], [7], [9])),
    4: ("a force of 1e30 N", "force_out_of_range", "wp", lambda f: _edit_cell(f["wp"], "wrench", 3, "1e30")),
    5: ("a torque of 1e308", "torque_out_of_range", "wp", lambda f: _edit_cell(f["wp"], "wrench", 6, "1e308")),
    6: ("one pose 1 m off (a teleport)", "fork_speed_out_of_range", "wp",
        lambda f: _edit_cell(f["wp"], "pose", 7, lambda v: repr(float(v) + 1.0))),
    7: ("a pose 50 m up", "outside_capture_volume", "wp", lambda f: _edit_cell(f["wp"], "pose", 8, "50.0")),
    8: ("a repeated time with another value", "repeated_timestamp", "wp",
        lambda f: _pose_repeated_with_other_value(f["wp"])),
    9: ("the wrenches_poses CSV is a FIFO", "not_regular_file", "wp", lambda f: _fifo(f["wp"])),
    10: ("an infinite pose cell", "non_finite", "wp", lambda f: _edit_cell(f["wp"], "pose", 9, "inf")),
    11: ("three poses only", "too_short", "wp", lambda f: _only_three_poses(f["wp"])),
    12: ("the static transforms CSV is a folder", "not_regular_file", "st",
         lambda f: (f["st"].unlink(), f["st"].mkdir())),
    13: ("static x and y swapped, headers too", "bad_header", "st", lambda f: _swap_columns(f["st"], [2], [3])),
}
REPEATED = 14      # every row written twice: the exact repeats are dropped, the trial comes out as if clean
ZERO_DEPTH = 15    # an all-zero first depth image: one exclusion row (first_frame's), not one per stage
DUPLICATED = 0     # copied as subject01_{food}/ (same trial, another spelling) and as an MCAP next to it


@pytest.fixture(scope="module")
def damaged(synth_raw, tmp_path_factory):
    root = tmp_path_factory.mktemp("faults")
    rawdir = root / "raw"
    ids = copy_trials(synth_raw, rawdir, n=22)
    assert acqlib("run", "schema_points", "--raw", str(rawdir), "--data", str(root / "clean"), root=root) == 0

    def paths(tid):
        sub, trial = tid.split("/")
        d = rawdir / sub
        return {"wp": d / f"{trial}_wrenches_poses.csv", "st": d / f"{trial}_static_transforms.csv", "img": d / trial}

    for i, (_, _, _, damage) in FAULTS.items():
        damage(paths(ids[i]))
    _every_row_twice(paths(ids[REPEATED])["wp"])
    _zero_depth(paths(ids[ZERO_DEPTH])["img"])
    # class 1: the same trial under another spelling of its folder, and as an MCAP beside its CSV
    dup = ids[DUPLICATED]
    sub, trial = dup.split("/")
    other = rawdir / sub.replace("subject", "subject0", 1)
    other.mkdir()
    for f in (rawdir / sub).glob(f"{trial}_*.csv"):
        shutil.copy(f, other / f.name)
    shutil.copytree(rawdir / sub / trial, other / trial)
    from stages.common.synth import generate_trials, mcap_writer
    camera, trials = generate_trials("default", seed=0, limit=1)
    first = next(trials)
    assert first.trial_id == dup
    mcap_writer.write_trial(rawdir / sub / f"{trial}.mcap", first, camera)
    # class 8: entries that look like a recording but do not fit, and the two documented readings
    src = rawdir / sub
    (src / "1x").mkdir()
    (src / "abc").mkdir()
    for name in ("subjectX_chicken", "Subject6_rice", "subject7_sweet_potato"):
        (rawdir / name).mkdir()
        for f in src.glob(f"{trial}_*.csv"):
            shutil.copy(f, rawdir / name / f.name)
        shutil.copytree(src / trial, rawdir / name / trial)
    previous = signal.signal(signal.SIGALRM, lambda *a: (_ for _ in ()).throw(TimeoutError("ingest blocked")))
    signal.alarm(300)  # a FIFO that is opened blocks forever: fail instead of hanging the suite
    try:
        code = acqlib("run", "schema_points", "--raw", str(rawdir), "--data", str(root / "damaged"), root=root)
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
    return {"root": root, "raw": rawdir, "ids": ids, "code": code, "paths": paths, "dup": dup, "other": other}


def test_the_damaged_run_exits_0(damaged):
    assert damaged["code"] == 0


def test_every_trial_on_disk_is_accounted_for_once(damaged):
    data = damaged["root"] / "damaged"
    trials, exc = catalog.load("trials", data), catalog.load("exclusions", data)
    found = {s["trial_id"] for s in raw.discover(damaged["raw"])}
    assert set(damaged["ids"]) <= found
    assert found == set(trials["trial_id"]) | set(exc["trial_id"])
    ingest_exc = set(exc.loc[exc["stage"] == "ingest", "trial_id"])
    assert not ingest_exc & set(trials["trial_id"])
    # one row per trial per root cause: no trial is excluded twice, by one stage or by two
    assert not exc["trial_id"].duplicated().any(), exc[exc["trial_id"].duplicated(keep=False)]


def test_untouched_trials_rows_are_byte_identical_to_a_clean_run(damaged):
    root, ids = damaged["root"], damaged["ids"]
    touched = set(FAULTS) | {REPEATED, ZERO_DEPTH}
    untouched = [t for i, t in enumerate(ids) if i not in touched]
    assert len(untouched) >= 6
    for name in TABLES:
        for tid in untouched:
            assert rows(root / "clean", name, tid) == rows(root / "damaged", name, tid), (name, tid)
    clean, bad = (catalog.load("exclusions", root / d) for d in ("clean", "damaged"))
    keep = lambda e: e[e["trial_id"].isin(untouched)].reset_index(drop=True)  # noqa: E731
    pd.testing.assert_frame_equal(keep(clean), keep(bad))


@pytest.mark.parametrize("index", sorted(FAULTS))
def test_damaged_trial_is_excluded_by_its_rule_naming_the_file(damaged, index):
    what, rule, which, _ = FAULTS[index]
    tid = damaged["ids"][index]
    exc = catalog.load("exclusions", damaged["root"] / "damaged")
    row = exc[exc["trial_id"] == tid]
    assert len(row) == 1, (what, row)
    row = row.iloc[0]
    assert (row["stage"], row["rule"]) == ("ingest", rule), (what, row.to_dict())
    assert Path(row["file"]) == damaged["paths"](tid)[which], (what, row["file"])
    assert "np." not in row["value"] and row["value"], row["value"]


def test_headers_name_the_swapped_column(damaged):
    exc = catalog.load("exclusions", damaged["root"] / "damaged").set_index("trial_id")
    assert exc.loc[damaged["ids"][2], "value"] == "column 2: 'Torque X (Nm)', expected 'Force X (N)'"
    assert exc.loc[damaged["ids"][3], "value"] == "column 8: 'Forktip Pose Z (m)', expected 'Forktip Pose X (m)'"


def test_ranges_give_the_bound_and_the_value(damaged):
    exc = catalog.load("exclusions", damaged["root"] / "damaged").set_index("trial_id")
    force = exc.loc[damaged["ids"][4]]
    assert "|F| = 1e+30" in force["value"] and force["threshold"] == "1000"
    assert "1e+308" in exc.loc[damaged["ids"][5], "value"]
    assert "50" in exc.loc[damaged["ids"][7], "value"]


def test_rows_written_twice_are_dropped_with_a_note_and_change_nothing(damaged):
    root, tid = damaged["root"], damaged["ids"][REPEATED]
    for name in TABLES[1:]:
        assert rows(root / "clean", name, tid) == rows(root / "damaged", name, tid), name
    trials = catalog.load("trials", root / "damaged").set_index("trial_id")
    assert "repeated_samples" in trials.loc[tid, "warnings"] and "dropped" in trials.loc[tid, "warnings"]


def test_all_zero_depth_is_one_row_naming_a_file(damaged):
    exc = catalog.load("exclusions", damaged["root"] / "damaged")
    row = exc[exc["trial_id"] == damaged["ids"][ZERO_DEPTH]]
    assert len(row) == 1, row
    assert os.path.lexists(row["file"].iloc[0]), row["file"].iloc[0]


def test_duplicates_are_excluded_naming_both_files(damaged):
    exc = catalog.load("exclusions", damaged["root"] / "damaged")
    dup = exc[exc["rule"] == "duplicate_trial"].sort_values("file")
    kept = str(damaged["paths"](damaged["dup"])["wp"])
    sub, trial = damaged["dup"].split("/")
    assert dup["file"].tolist() == sorted([str(damaged["raw"] / sub / f"{trial}.mcap"),
                                           str(damaged["other"] / f"{trial}_wrenches_poses.csv")])
    assert (dup["value"] == kept).all() and dup["reason"].str.contains(kept, regex=False).all()
    # the copy that was kept is untouched: the same rows as in the clean run
    for name in TABLES:
        assert rows(damaged["root"] / "clean", name, damaged["dup"]) == rows(damaged["root"] / "damaged", name,
                                                                             damaged["dup"]), name


def test_unrecognised_layout_rows_and_the_documented_readings(damaged):
    data, rawdir = damaged["root"] / "damaged", damaged["raw"]
    exc = catalog.load("exclusions", data)
    un = exc[exc["rule"] == "unrecognised_layout"]
    sub = damaged["dup"].split("/")[0]
    assert sorted(un["file"]) == sorted(str(rawdir / p) for p in (f"{sub}/1x", f"{sub}/abc", "subjectX_chicken"))
    trials = catalog.load("trials", data).set_index("trial_id")
    # "subject" in any case; the food is everything after the first underscore
    assert trials.loc["subject6_rice/1", ["participant", "food", "food_raw"]].tolist() == [6, "rice", "rice"]
    assert trials.loc["subject7_sweet_potato/1", ["participant", "food"]].tolist() == [7, "sweet_potato"]
    assert trials.loc["subject6_rice/1", "path"] == "Subject6_rice/1"


def test_every_exclusion_row_names_an_existing_file_and_a_readable_value(damaged):
    for d in ("clean", "damaged"):
        exc = catalog.load("exclusions", damaged["root"] / d)
        for r in exc.itertuples():
            assert os.path.lexists(r.file), (r.trial_id, r.rule, r.file)
            assert "np." not in r.value and "np." not in r.threshold, (r.rule, r.value, r.threshold)


# ---------------------------------------------------------------------------------------- reports (class 7)
def test_names_with_nul_and_250_characters_do_not_crash_the_extraction_report(synth_raw, tmp_path):
    from stages.common.synth import generate_trials, mcap_writer
    rawdir = tmp_path / "raw"
    copy_trials(synth_raw, rawdir, n=2)
    camera, trials = generate_trials("default", seed=0, limit=3)
    trials = list(trials)
    long_food = "a" * 241  # subject1_ + 241 = 250 characters, legal on disk
    src = rawdir / trials[0].trial_id.split("/")[0]
    (rawdir / f"subject1_{long_food}").mkdir()
    for f in src.glob("1_*.csv"):
        shutil.copy(f, rawdir / f"subject1_{long_food}" / f.name)
    shutil.copytree(src / "1", rawdir / f"subject1_{long_food}" / "1")
    nul = dataclasses.replace(trials[2], participant=8, food="ri\x00ce<b>")   # from metadata only
    mcap_writer.write_trial(rawdir / "nul.mcap", nul, camera)
    code = acqlib("run", "report_extraction", "--raw", str(rawdir), "--data", str(tmp_path / "data"),
                  "--set", "report_extraction.sample=100", root=tmp_path)
    assert code == 0
    ids = set(catalog.load("schema_points", tmp_path / "data")["trial_id"])
    assert f"subject8_ri\x00ce<b>/{nul.trial}" in ids and f"subject1_{long_food}/1" in ids
    out = tmp_path / "reports" / "extraction"
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert len(pngs) == len(ids) and all(len(n) <= 84 for n in pngs)
    page = (out / "index.html").read_text()
    assert "<b>" not in page and "\x00" not in page
    for name in pngs:  # every PNG written there is linked from the page
        assert f'href="{name}"' in page


# -------------------------------------------------------------------------------------- staleness (class 6)
def _cfg(raw_dir, root, **kw):
    return RunConfig(data=root / "data", raw=raw_dir, reports=root / "reports", manifests=root / "man", workers=1, **kw)


def _same_size_edit(p: Path) -> None:
    """Change one digit of a file, keeping its size, and put its mtime back."""
    st = p.stat()
    data = bytearray(p.read_bytes())
    i = len(data) // 2
    while not chr(data[i]).isdigit():
        i += 1
    data[i] = ord("1") if data[i] != ord("1") else ord("2")
    p.write_bytes(bytes(data))
    os.utime(p, ns=(st.st_atime_ns, st.st_mtime_ns))


def test_edit_inside_a_symlinked_subject_folder_makes_ingest_stale(synth_raw, tmp_path):
    real = tmp_path / "elsewhere"
    ids = copy_trials(synth_raw, real, n=2)
    rawdir = tmp_path / "raw"
    rawdir.mkdir()
    shutil.copy(real / "camera_intrinsics.csv", rawdir)
    sub = ids[0].split("/")[0]
    (rawdir / sub).symlink_to(real / sub, target_is_directory=True)
    Runner(_cfg(rawdir, tmp_path), log=lambda *a: None).run(["ingest"])
    before = catalog.load("poses", tmp_path / "data")
    assert set(before["trial_id"]) == set(ids)
    assert Runner(_cfg(rawdir, tmp_path), log=lambda *a: None).run(["ingest"])["executed"] == []
    _same_size_edit(real / sub / "1_wrenches_poses.csv")
    status = dict(Runner(_cfg(rawdir, tmp_path), log=lambda *a: None).status(["ingest"]))
    assert status["ingest"] == ["input raw changed"]
    assert Runner(_cfg(rawdir, tmp_path), log=lambda *a: None).run(["ingest"])["executed"] == ["ingest"]


def test_raw_hash_covers_exactly_what_ingest_reads(synth_raw, tmp_path):
    ids = copy_trials(synth_raw, tmp_path / "raw", n=2)
    rawdir = tmp_path / "raw"
    Runner(_cfg(rawdir, tmp_path), log=lambda *a: None).run(["ingest"])
    (rawdir / "notes").mkdir()
    (rawdir / "notes" / "x.mcap").write_bytes(b"another program's recording")
    (rawdir / "README.txt").write_text("not a recording")
    (rawdir / "ground_truth").mkdir(exist_ok=True)
    (rawdir / "ground_truth" / "x.csv").write_text("1,2\n")
    assert dict(Runner(_cfg(rawdir, tmp_path), log=lambda *a: None).status(["ingest"]))["ingest"] == []
    (rawdir / ids[0].split("/")[0] / "abc").mkdir()  # an unrecognised entry is an exclusion row: stale
    assert dict(Runner(_cfg(rawdir, tmp_path), log=lambda *a: None).status(["ingest"]))["ingest"] == [
        "input raw changed"]
    listed = raw.input_files(rawdir)
    assert "notes/x.mcap" not in listed and "README.txt" not in listed and f"{ids[0]}_wrenches_poses.csv" in listed


def test_same_size_artifact_edit_with_mtime_restored_is_rebuilt(synth_raw, tmp_path):
    copy_trials(synth_raw, tmp_path / "raw", n=2)
    cfg = _cfg(tmp_path / "raw", tmp_path)
    Runner(cfg, log=lambda *a: None).run(["ingest"])
    from pipeline import datasets
    p = next(iter(datasets.PartitionedTable(store.parts_dir(cfg.data, "poses")).part_paths()))   # one of its parts
    original = p.read_bytes()
    st = p.stat()
    edited = bytearray(original)
    edited[len(edited) // 2] ^= 0x01   # same size, one bit
    p.write_bytes(bytes(edited))
    os.utime(p, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert p.stat().st_mtime_ns == st.st_mtime_ns and p.stat().st_size == st.st_size
    assert dict(Runner(cfg, log=lambda *a: None).status(["ingest"]))["ingest"] == ["output poses modified"]
    Runner(cfg, log=lambda *a: None).run(["ingest"])
    assert p.read_bytes() == original


# ------------------------------------------------------------------------------------------- two runs (class 9)
def test_a_run_that_waited_for_another_redoes_nothing(synth_raw, tmp_path):
    copy_trials(synth_raw, tmp_path / "raw", n=2)
    cfg = _cfg(tmp_path / "raw", tmp_path)
    waiting = Runner(cfg, log=lambda *a: None)      # made (and its lock file read) before the other run
    first = Runner(cfg, log=lambda *a: None)
    with store.run_lock(cfg.data):                  # the first run holds the root ...
        t = threading.Thread(target=lambda: out.append(waiting.run(["smooth"])))
        out: list = []
        t.start()
        time.sleep(0.5)
        assert t.is_alive()                         # ... so the second one waits
        first._reload_lock()
        first._run(["smooth"])
    t.join(120)
    assert out and out[0]["executed"] == []
    assert Runner(cfg, log=lambda *a: None).status(["smooth"]) == [("ingest", []), ("smooth", [])]


def test_lock_file_is_written_as_a_merge(tmp_path):
    a, b = store.load_lock(tmp_path), store.load_lock(tmp_path)   # two processes read the same (empty) lock
    a["stages"]["ingest"] = {"code": "1"}
    store.save_lock(tmp_path, a)
    b["stages"]["smooth"] = {"code": "2"}
    store.save_lock(tmp_path, b)
    assert store.load_lock(tmp_path)["stages"] == {"ingest": {"code": "1"}, "smooth": {"code": "2"}}
    c = store.load_lock(tmp_path)
    a["stages"]["ingest"] = {"code": "3"}                          # a newer entry replaces the older one
    store.save_lock(tmp_path, a)
    c["stages"]["cluster"] = {"code": "4"}                         # c never touched ingest: keeps a's new entry
    store.save_lock(tmp_path, c)
    assert store.load_lock(tmp_path)["stages"] == {"ingest": {"code": "3"}, "smooth": {"code": "2"},
                                                   "cluster": {"code": "4"}}


def test_two_runs_at_once_forget_nothing(synth_raw, tmp_path):
    """A full run and a run of one stage started together on one root (two threads: the run lock is a flock on the
    root, which two open files conflict on as two processes do): afterwards nothing is "never run", nothing ran twice."""
    copy_trials(synth_raw, tmp_path / "raw", n=2)
    cfg = _cfg(tmp_path / "raw", tmp_path)
    runners = [Runner(cfg, log=lambda *a: None), Runner(cfg, log=lambda *a: None)]   # both read the lock first
    out: dict = {}
    threads = [threading.Thread(target=lambda r=r, t=t: out.__setitem__(t, r.run([t])))
               for r, t in zip(runners, ["schema_points", "smooth"])]
    for t in threads:
        t.start()
    for t in threads:
        t.join(300)
    assert set(out) == {"schema_points", "smooth"}
    status = Runner(cfg, log=lambda *a: None).status(["schema_points"])
    assert all(not reasons for _, reasons in status), status
    executed = out["schema_points"]["executed"] + out["smooth"]["executed"]
    assert executed.count("ingest") == 1 and executed.count("smooth") == 1, executed
    lock = store.load_lock(cfg.data)
    assert {s for s, _ in status} <= set(lock["stages"])
