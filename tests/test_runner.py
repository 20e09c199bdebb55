"""The make-style runner: staleness by content hash, no-op reruns, targeted rebuilds, schedulers, interruption."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from conftest import copy_trials, tree_state as _files_state
from pipeline import datasets, store
from pipeline.runner import RunConfig, Runner, UsageError


def tree_state(root):
    """conftest.tree_state, with each partitioned table also as "{name}.parquet": (the newest mtime of its index and
    parts, the sha256 of its joined table's Parquet encoding), so a table compares the same whatever its parts."""
    out = _files_state(root)
    for index in sorted(root.glob(f"*/{store.PARTS_INDEX}")):
        table = datasets.PartitionedTable(index.parent)
        mtime = max(p.stat().st_mtime_ns for p in [index, *table.part_paths()])
        out[f"{index.parent.name}.parquet"] = (mtime, store.sha256(store.parquet_bytes(table.arrow().combine_chunks())))
    return out


def artifact_hashes(root):
    """Every table's content (a partitioned table's joined): the parts depend on how the keys were chunked."""
    return {k: v[1] for k, v in tree_state(root).items() if k.endswith(".parquet") and "/part-" not in k}

TARGET = "schema_points"  # the extraction chain: enough graph to see staleness propagate, quick on 4 trials


@pytest.fixture(scope="module")
def raw4(synth_raw, tmp_path_factory):
    raw = tmp_path_factory.mktemp("raw4") / "raw"
    copy_trials(synth_raw, raw, n=4)
    return raw


def make(tmp_path, raw, **kw):
    cfg = RunConfig(data=tmp_path / "data", raw=raw, reports=tmp_path / "reports", manifests=tmp_path / "man",
                    workers=kw.pop("workers", 1), **kw)
    return Runner(cfg, log=lambda *a: None)


def descendants(runner, stage):
    out, frontier = {stage}, {stage}
    while frontier:
        produced = {o for s in runner.stages if s.name in frontier for o in s.outputs}
        frontier = {s.name for s in runner.stages if set(s.inputs) & produced} - out
        out |= frontier
    return out


def test_second_run_executes_nothing_and_touches_no_file(raw4, tmp_path):
    runner = make(tmp_path, raw4)
    first = runner.run([TARGET])
    assert first["executed"] == [s.name for s in runner.plan([TARGET])] and "smooth" in first["executed"]
    before = tree_state(tmp_path / "data")
    second = make(tmp_path, raw4).run([TARGET])
    assert second["executed"] == []
    assert tree_state(tmp_path / "data") == before
    assert all(not r for _, r in make(tmp_path, raw4).status([TARGET]))
    manifest = json.loads(open(first["path"]).read())
    rec = {s["stage"]: s for s in manifest["stages"]}["ingest"]
    assert rec["outputs"]["trials"]["rows"] == 4 and rec["wall_time_s"] > 0 and "code" in rec


def test_a_no_op_run_reads_no_table_and_remembers_the_exclusion_summary_exactly(raw4, tmp_path, monkeypatch):
    """The exclusion summary is remembered in the lock file with what it was made from (the hook's code hash, every
    exclusion table's hash and every artifact it loaded): a no-op run reads no Parquet file for it, and any change
    to one of those makes the summary be made again."""
    import pandas as pd
    from pipeline import codehash
    first = make(tmp_path, raw4).run([TARGET])
    summary = first["exclusion_summary"]
    assert summary["trials"] == 4
    reads = []
    real = store.read_arrow
    monkeypatch.setattr(store, "read_arrow", lambda path, *a, **kw: reads.append(path) or real(path, *a, **kw))
    second = make(tmp_path, raw4).run([TARGET])
    assert second["executed"] == [] and second["exclusion_summary"] == summary and reads == []
    monkeypatch.setattr(store, "read_arrow", real)

    runner = make(tmp_path, raw4)

    def plant():   # a remembered value the hook would never give: seen again only if the record is trusted
        runner.lock["summary"]["value"] = json.dumps({"remembered": True})
    plant()
    assert runner.exclusion_summary() == {"remembered": True}
    with monkeypatch.context() as m:   # other code for the hook
        m.setattr(codehash, "object_hash", lambda obj: "other code")
        assert runner.exclusion_summary() == summary
    plant()
    # an exclusion table with one more row (another rule for an accepted trial)
    path = store.exclusions_path(tmp_path / "data", "smooth")
    rows = store.read_table(path)
    accepted = runner.catalog.dataset("accepted").load(["trial_id"])["trial_id"].astype(str)
    extra = {c: "" for c in rows.columns}
    extra.update(trial_id=accepted.iloc[0], key=accepted.iloc[0], key_kind="trial_id", rule="a_test_rule",
                 stage="smooth")
    store.write_atomic(path, store.parquet_bytes(pd.concat([rows, pd.DataFrame([extra])[list(rows.columns)]],
                                                           ignore_index=True)))
    assert runner.exclusion_summary()["by_rule"].get("a_test_rule") == 1
    plant()
    # an artifact the hook loaded (trials), edited in place: one more trial
    trials = runner.catalog.dataset("trials")
    part = trials.folder / trials.index()["parts"][0]["file"]
    df = store.read_table(part)
    more = df.iloc[:1].copy()
    more["trial_id"] = "subject99_bagel/1"
    store.write_atomic(part, store.parquet_bytes(pd.concat([df, more], ignore_index=True)))
    assert runner.exclusion_summary()["trials"] == 5


def test_a_file_rehashed_by_a_no_op_run_is_remembered(raw4, tmp_path, monkeypatch):
    """A no-op run that had to rehash a file (its stat changed, its content did not) saves the lock file with the
    new stamp, so the next run does not hash it again; a run that rehashed nothing leaves the lock file alone."""
    import shutil
    raw = tmp_path / "raw"
    shutil.copytree(raw4, raw)
    make(tmp_path, raw).run([TARGET])
    lock_path = tmp_path / "data" / store.LOCK_NAME
    f = sorted(raw.rglob("*_wrenches_poses.csv"))[0]
    st = f.stat()
    os.utime(f, ns=(st.st_atime_ns, st.st_mtime_ns + 10 ** 9))
    before = lock_path.stat().st_mtime_ns
    assert make(tmp_path, raw).run([TARGET])["executed"] == []
    assert lock_path.stat().st_mtime_ns != before
    assert json.loads(lock_path.read_bytes())["files"][os.path.abspath(f)]["mtime_ns"] == st.st_mtime_ns + 10 ** 9
    hashed = []
    real = store.file_hash
    monkeypatch.setattr(store, "file_hash", lambda p: hashed.append(p) or real(p))
    saved = lock_path.stat().st_mtime_ns
    assert make(tmp_path, raw).run([TARGET])["executed"] == []
    assert hashed == [] and lock_path.stat().st_mtime_ns == saved


def test_parameter_change_reruns_that_stage_and_its_descendants_only(raw4, tmp_path):
    runner = make(tmp_path, raw4)
    runner.run([TARGET])
    before = tree_state(tmp_path / "data")
    # the smoothing window: smooth, segment_time (its distance filter) and ingest (its shortest trial) read it
    changed = make(tmp_path, raw4, overrides={"shared": {"window_hz": 4.0}})
    reasons = dict(changed.status([TARGET]))
    assert any("params changed: window_hz" in r for r in reasons["smooth"])
    assert any("params changed: window_hz" in r for r in reasons["ingest"])
    manifest = changed.run([TARGET])
    readers = {"ingest", "smooth", "segment_time"}
    allowed = readers.union(*(descendants(runner, r) for r in readers))
    assert set(manifest["executed"]) <= allowed and {"smooth", "segment_time"} <= set(manifest["executed"])
    assert "first_frame" not in manifest["executed"]   # ingest wrote the same bytes: its other readers stay
    after = tree_state(tmp_path / "data")
    for name in ("trials.parquet", "poses.parquet", "wrenches.parquet"):
        assert after[name] == before[name]  # ingest's artifacts untouched (every trial is longer than the window)
    assert after["smoothed_poses.parquet"][1] != before["smoothed_poses.parquet"][1]


def _artifacts(root):
    return {k: v for k, v in tree_state(root).items() if not k.startswith(".acqlib-cache/")}


@pytest.mark.parametrize("use_cache", [True, False])
def test_deleting_one_artifact_rebuilds_it_alone(raw4, tmp_path, use_cache):
    make(tmp_path, raw4).run([TARGET])
    before = _artifacts(tmp_path / "data")
    import shutil
    shutil.rmtree(tmp_path / "data" / "wrenches")   # a partitioned table: its folder
    status = dict(make(tmp_path, raw4).status([TARGET]))
    assert "output wrenches missing" in status["ingest"]
    manifest = make(tmp_path, raw4, use_cache=use_cache).run([TARGET])
    # restored from the run cache (one file written), or rebuilt; the bytes are identical, so nothing downstream reruns
    assert (manifest["restored"], manifest["executed"]) == ((["ingest"], []) if use_cache else ([], ["ingest"]))
    after = _artifacts(tmp_path / "data")
    assert after["wrenches.parquet"][1] == before["wrenches.parquet"][1]
    unchanged = {k: v for k, v in before.items() if k not in ("wrenches.parquet", "acqlib.lock.json")
                 and not k.startswith("wrenches/")}
    assert {k: after[k] for k in unchanged} == unchanged


def test_code_change_is_detected(raw4, tmp_path, monkeypatch):
    from pipeline import codehash
    make(tmp_path, raw4).run([TARGET])
    real = codehash.code_hash
    monkeypatch.setattr(codehash, "code_hash", lambda st, *a: "edited" if st.name == "smooth" else real(st, *a))
    status = dict(make(tmp_path, raw4).status([TARGET]))
    assert status["ingest"] == [] and status["smooth"] == ["code changed"]
    assert status["segment_time"] == ["upstream smoothed_poses stale (reruns if they change)"]


def test_usage_errors_are_clear(raw4, tmp_path):
    with pytest.raises(UsageError, match="no parameter 'nope'"):
        make(tmp_path, raw4, overrides={"smooth": {"nope": 1}})
    with pytest.raises(UsageError, match="unknown target"):
        make(tmp_path, raw4).plan(["no_such_artifact"])


def test_two_worker_dask_cluster_gives_identical_artifacts(raw4, tmp_path):
    from distributed import LocalCluster
    make(tmp_path / "local", raw4).run([TARGET])
    chunked = {"chunk_size": 3, "min_tasks": 1}  # tasks of 3 trials and 1: chunk boundaries cross the schedulers too
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        make(tmp_path / "cluster", raw4, workers=None, scheduler=cluster.scheduler_address, **chunked).run([TARGET])
    make(tmp_path / "procs", raw4, workers=2, **chunked).run([TARGET])
    local = artifact_hashes(tmp_path / "local" / "data")
    assert local == artifact_hashes(tmp_path / "cluster" / "data")
    assert local == artifact_hashes(tmp_path / "procs" / "data")


def test_chunked_tasks_give_the_same_bytes_as_one_trial_per_task(synth_raw, tmp_path):
    """The runner sends trials to workers in chunks; each stage call still sees one trial, so no artifact may change."""
    one = make(tmp_path / "one", synth_raw, chunk_size=1).run([TARGET])
    chunked = {"chunk_size": 4, "min_tasks": 1}  # 30 trials: 7 tasks of 4 and one of 2
    many = make(tmp_path / "four", synth_raw, **chunked).run([TARGET])
    make(tmp_path / "four2", synth_raw, workers=2, **chunked).run([TARGET])
    rec = {s["stage"]: s for s in many["stages"]}
    assert rec["smooth"]["keys"] == 30 and rec["smooth"]["tasks"] == 8 and rec["ingest"]["tasks"] == 8
    assert {s["stage"]: s["tasks"] for s in one["stages"]}["smooth"] == 30
    hashes = artifact_hashes(tmp_path / "one" / "data")
    assert "schema_points.parquet" in hashes and "exclusions/exclude.parquet" in hashes
    assert sum(s["excluded"]["keys"].get("trial_id", 0) for s in one["stages"] if s.get("ran")) > 0  # exclusion rows are merged too
    assert artifact_hashes(tmp_path / "four" / "data") == hashes
    assert artifact_hashes(tmp_path / "four2" / "data") == hashes


def test_stage_work_runs_with_fewer_collections_and_the_threshold_is_restored():
    """The collector's gen-0 threshold is raised while stage work runs and put back afterwards, also after an error."""
    import gc
    from pipeline import fanout
    before = gc.get_threshold()
    with fanout.fewer_collections():
        assert gc.get_threshold() == (max(before[0], fanout.GC_GEN0_THRESHOLD), *before[1:])
    with pytest.raises(RuntimeError):
        with fanout.fewer_collections():
            raise RuntimeError("a failing stage")
    assert gc.get_threshold() == before


def test_each_key_of_a_chunk_sees_exactly_its_own_rows_whatever_the_table_order():
    """A chunk's cut of a table: one view when the keys' rows are in key order (rows of keys outside the chunk, such
    as excluded trials, left unread between them), rows taken in key order otherwise; each key gets its rows only."""
    import numpy as np
    import pandas as pd
    from pipeline import fanout
    rng = np.random.default_rng(0)
    ordered = pd.DataFrame({"trial_id": np.repeat(["a", "b", "c", "d", "e"], [3, 2, 4, 1, 2]), "v": np.arange(12.0)})
    shuffled = ordered.iloc[rng.permutation(len(ordered))].reset_index(drop=True)
    tables = {"ordered": ordered, "shuffled": shuffled, "whole": pd.DataFrame({"x": [1]})}
    chunk = ["b", "d", "z"]   # c (e.g. an excluded trial) sits between them; z has no rows
    [(keys, part, offsets)] = fanout.chunk_items(tables, "trial_id", [chunk])
    assert offsets["whole"] is None and part["whole"] is tables["whole"]
    assert len(part["ordered"]) == 7    # one view from b's first row (3) to d's (9): c's four rows inside it
    assert len(part["shuffled"]) == 3   # taken: only the chunk's rows
    for name in ("ordered", "shuffled"):
        starts, stops = offsets[name]
        for i, k in enumerate(keys):
            got = part[name].iloc[int(starts[i]):int(stops[i])]
            want = tables[name][tables[name]["trial_id"] == k]
            assert got["v"].tolist() == want["v"].tolist(), (name, k)


def test_interrupted_run_recovers(synth_raw, tmp_path):
    cmd = [sys.executable, "-m", "pipeline.cli", "run", TARGET, "--raw", str(synth_raw), "--workers", "1",
           "--manifests", str(tmp_path / "man"), "--reports", str(tmp_path / "rep")]
    subprocess.run(cmd + ["--data", str(tmp_path / "clean")], check=True, capture_output=True)
    proc = subprocess.Popen(cmd + ["--data", str(tmp_path / "cut")], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    lock = tmp_path / "cut" / "acqlib.lock.json"
    deadline = time.time() + 120
    while time.time() < deadline and not (lock.exists() and '"ingest"' in lock.read_text()):
        time.sleep(0.05)
    interrupted = proc.poll() is None
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert interrupted, "the run finished before it could be interrupted"
    subprocess.run(cmd + ["--data", str(tmp_path / "cut")], check=True, capture_output=True)
    assert artifact_hashes(tmp_path / "cut") == artifact_hashes(tmp_path / "clean")
    assert not [p for p in (tmp_path / "cut").rglob("*.tmp")]


def test_schema_csv_entry_point_builds_the_library_without_recordings(tmp_path):
    from conftest import REFERENCE
    import pandas as pd
    import yaml
    cfg = RunConfig(data=tmp_path / "data", raw=tmp_path / "no-raw", reports=tmp_path / "reports",
                    manifests=tmp_path / "man", workers=1, schema_csv=REFERENCE / "action_schema_data.csv")
    runner = Runner(cfg, log=lambda *a: None)
    planned = {s.name for s in runner.plan(None)}
    assert {"cluster_sweep", "cluster", "library", "rollouts", "coverage"} <= planned
    assert not planned & {"ingest", "fit_schema", "report_extraction"}
    manifest = runner.run(["library"])
    assert manifest["executed"] == ["schema_csv", "cluster_sweep", "cluster", "library"]
    lib = yaml.safe_load((tmp_path / "data" / "library" / "acquisition_library.yaml").read_text())
    assert len(lib["actions"]) == 3 + 11
    medoids = pd.read_parquet(tmp_path / "data" / "medoids.parquet")
    assert sorted(medoids["source_row"]) == [38, 42, 191, 204, 233, 261, 270, 288, 299, 304, 332]


def test_files_a_stage_no_longer_writes_are_removed(raw4, tmp_path):
    """A rerun that samples fewer trials leaves no unlinked PNGs of the old sample behind."""
    make(tmp_path, raw4, overrides={"report_extraction": {"sample": 4}}).run(["report_extraction"])
    before = sorted((tmp_path / "reports" / "extraction").glob("*.png"))
    make(tmp_path, raw4, overrides={"report_extraction": {"sample": 1}}).run(["report_extraction"])
    after = sorted((tmp_path / "reports" / "extraction").glob("*.png"))
    assert 0 < len(after) < len(before)
    index = (tmp_path / "reports" / "extraction" / "index.html").read_text()
    assert all(p.name in index for p in after)


def test_exclusion_rows_carry_their_key_and_kind_and_only_trials_count_as_excluded_trials():
    """A stage that fans out by food (or a plan key) names foods, not trials: the runner fills key and key_kind from
    the row or the stage's fan-out, and trial_id on trial rows only."""
    import pandas as pd

    from pipeline.runner import keyed_exclusions
    from pipeline.stage import Stage, exclusion_columns
    by_plan, by_trial, whole = (Stage.from_module(f"stages.{m}") for m in ("rollouts", "exclude", "food_models"))
    rows = keyed_exclusions(pd.DataFrame([{"key": "rice|A0", "rule": "simulation", "value": float("nan")}]), by_plan)
    assert list(rows.columns) == exclusion_columns()
    assert rows.iloc[0][["trial_id", "key", "key_kind", "stage", "value"]].tolist() == [
        "", "rice|A0", "plan_key", "rollouts", ""]
    rows = keyed_exclusions(pd.DataFrame([{"trial_id": "s1_rice/1", "rule": "x", "value": 1.5}]), by_trial)
    assert rows.iloc[0][["trial_id", "key", "key_kind"]].tolist() == ["s1_rice/1", "s1_rice/1", "trial_id"]
    rows = keyed_exclusions(pd.DataFrame([{"key": "kiwi", "rule": "food_model"},
                                          {"key": "A3", "key_kind": "action", "rule": "action_columns"}]), whole)
    assert rows["key_kind"].tolist() == ["food", "action"] and rows["trial_id"].tolist() == ["", ""]
