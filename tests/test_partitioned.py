"""Partitioned tables (issue 27): a fanned-out stage's outputs are written as parts by the worker tasks that made them
and committed by an index (pipeline/datasets.PartitionedTable), so the driver never holds every key's rows. The
catalog loads them as one DataFrame, or one partition; the parts are byte-identical at 1 and 2 workers; a part the
index does not name counts for nothing; an edited part makes its stage stale."""
from __future__ import annotations

import json
import os

import pandas as pd
import pytest

from conftest import copy_trials
from pipeline import catalog, datasets, fs, store
from pipeline.runner import RunConfig, Runner

N_TRIALS = 8
TARGET = "schema_points"


@pytest.fixture(scope="module")
def raw(synth_raw, tmp_path_factory):
    out = tmp_path_factory.mktemp("pt") / "raw"
    copy_trials(synth_raw, out, N_TRIALS)
    return out


def _run(raw, data, workers=1, **kw):
    cfg = RunConfig(data=data, reports=data / "reports", manifests=data / "manifests", raw=raw, workers=workers,
                    use_cache=False, **kw)
    return Runner(cfg, log=lambda *a: None).run([TARGET])


@pytest.fixture(scope="module")
def runs(raw, tmp_path_factory):
    """The same recordings run at 1 and at 2 worker processes; chunks of 1 key, so that every table has parts."""
    root = tmp_path_factory.mktemp("ptruns")
    for w in (1, 2):
        _run(raw, root / f"w{w}", workers=w, chunk_size=1)
    return root


def _artifacts(data) -> dict[str, bytes]:
    out = {}
    for folder, dirs, names in os.walk(data):
        dirs[:] = [d for d in dirs if not d.startswith(".") and d not in ("manifests", "reports")]
        for n in names:
            if not n.startswith(".") and n != store.LOCK_NAME:
                p = os.path.join(folder, n)
                out[os.path.relpath(p, data)] = open(p, "rb").read()
    return out


def test_fanned_out_tables_are_partitioned_and_byte_identical_at_1_and_2_workers(runs):
    one, two = _artifacts(runs / "w1"), _artifacts(runs / "w2")
    assert sorted(one) == sorted(two)
    assert [k for k in one if one[k] != two[k]] == []
    for name in ("poses", "images", "smoothed_poses", "schema_points"):
        index = json.loads(one[f"{name}/{store.PARTS_INDEX}"])
        assert index["key"] == "trial_id" and len(index["parts"]) > 1, name
        assert not (runs / "w1" / f"{name}.parquet").exists()   # no single-file copy of it
        for p in index["parts"]:   # each part is what the index says it is
            assert store.sha256(one[f"{name}/{p['file']}"]) == p["sha256"]


def test_catalog_loads_a_partitioned_table_whole_and_by_partition(runs, monkeypatch):
    data = runs / "w1"
    poses = catalog.load("poses", data)
    assert isinstance(catalog.Catalog(data).dataset("poses"), datasets.PartitionedTable)
    keys = sorted(poses["trial_id"].unique())
    assert len(keys) == N_TRIALS and list(poses["trial_id"]) == sorted(poses["trial_id"])   # key order kept
    assert "poses" in catalog.list(data)
    read = []
    real = store.read_arrow
    monkeypatch.setattr(store, "read_arrow",
                        lambda path, columns=None, **kw: read.append(path) or real(path, columns, **kw))
    one = catalog.load("poses", data, partition=keys[3])
    pd.testing.assert_frame_equal(one, poses[poses["trial_id"] == keys[3]].reset_index(drop=True))
    assert len(read) == 1   # only the part that holds the key
    cols = catalog.load("poses", data, columns=["trial_id"])
    assert list(cols.columns) == ["trial_id"] and len(cols) == len(poses)
    with pytest.raises(catalog.CatalogError, match="not a partitioned table"):
        catalog.load("exclusions", data, partition=keys[0])


def test_partitioned_tables_load_as_the_single_files_did(runs, raw, tmp_path):
    """Joining the parts gives the DataFrame the one-file table gave (same rows, order and dtypes): one chunk of
    every key makes one part per table, the same rows as the whole table."""
    _run(raw, tmp_path / "one", workers=1, chunk_size=10_000, min_tasks=1)
    for name in ("trials", "poses", "wrenches", "images", "surfaces", "food_frames", "segments", "schema_points"):
        whole = datasets.PartitionedTable(tmp_path / "one" / name)
        assert len(whole.index()["parts"]) == 1
        pd.testing.assert_frame_equal(catalog.load(name, runs / "w1"), whole.load())


def test_a_part_the_index_does_not_name_counts_for_nothing(runs, raw, tmp_path):
    """What an interrupted run leaves (parts written, index not yet) is not read, and the next commit removes it;
    an edited part makes the stage stale and the rerun restores it."""
    import shutil
    data = tmp_path / "data"
    shutil.copytree(runs / "w1", data)
    before = catalog.load("smoothed_poses", data)
    stray = data / "smoothed_poses" / "part-00000-0000000000000000.parquet"
    stray.write_bytes(store.parquet_bytes(before.head(3)))
    pd.testing.assert_frame_equal(catalog.load("smoothed_poses", data), before)
    index = json.loads((data / "smoothed_poses" / store.PARTS_INDEX).read_bytes())
    victim = data / "smoothed_poses" / index["parts"][1]["file"]
    victim.write_bytes(store.parquet_bytes(before.head(2)))   # an edit of a committed part
    record = _run(raw, data, workers=1, chunk_size=1)
    assert record["executed"] == ["smooth"]   # stale ("output modified"); its rerun writes the same table again
    assert not stray.exists()
    assert _artifacts(data) == _artifacts(runs / "w1")


def test_a_deleted_or_edited_part_is_found_by_a_no_op_check(runs, raw, tmp_path):
    """The no-op check of a partitioned table stats every part the index names (string paths, the stamp compared
    field by field): a deleted part, or one edited in place with its size and mtime restored, makes the stage
    stale, also when the catalog's table object (and its parsed index) is the one an earlier check used."""
    import shutil
    data = tmp_path / "data"
    shutil.copytree(runs / "w1", data)
    cfg = RunConfig(data=data, reports=data / "reports", manifests=data / "manifests", raw=raw, use_cache=False,
                    chunk_size=1)
    runner = Runner(cfg, log=lambda *a: None)
    assert dict(runner.status([TARGET]))["smooth"] == []
    table = runner.catalog.table("smoothed_poses")
    assert runner.catalog.table("smoothed_poses") is table   # one object a name: the index parsed once
    index = table.index()
    victim = data / "smoothed_poses" / index["parts"][-1]["file"]
    original = victim.read_bytes()
    victim.unlink()
    assert dict(runner.status([TARGET]))["smooth"] == ["output smoothed_poses modified"]
    victim.write_bytes(original)   # back, as another file: a rehash finds the same bytes
    assert dict(runner.status([TARGET]))["smooth"] == []
    st = victim.stat()
    edited = bytearray(original)
    edited[len(edited) // 2] ^= 0x01   # same size, one bit, mtime restored: the ctime still moves
    victim.write_bytes(bytes(edited))
    os.utime(victim, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert dict(Runner(cfg, log=lambda *a: None).status([TARGET]))["smooth"] == ["output smoothed_poses modified"]
    assert dict(runner.status([TARGET]))["smooth"] == ["output smoothed_poses modified"]
    record = _run(raw, data, workers=1, chunk_size=1)
    assert record["executed"] == ["smooth"] and victim.read_bytes() == original


def test_an_edited_index_is_read_again(runs, raw, tmp_path):
    """The catalog keeps a partitioned table's parsed index only while the index file keeps its stat stamp."""
    import shutil
    data = tmp_path / "data"
    shutil.copytree(runs / "w1", data)
    cat = catalog.Catalog(data)
    table = cat.table("smoothed_poses")
    index = table.index()
    path = data / "smoothed_poses" / store.PARTS_INDEX
    fewer = {**index, "parts": index["parts"][:1]}
    store.write_atomic(path, store.index_bytes(fewer["parts"], fewer["key"]))
    assert cat.table("smoothed_poses").index()["parts"] == index["parts"][:1]


def test_a_part_on_a_store_is_read_back_from_the_process_that_wrote_it(monkeypatch):
    """A part is named by its content hash, so the process that wrote (or read) it keeps its bytes and reads it
    again without a request; the memo is bounded, oldest out first."""
    import fsspec
    folder = f"memory://memo-{os.getpid()}/poses"
    df = pd.DataFrame({"trial": ["a", "a", "b"], "x": [1.0, 2.0, 3.0]})
    part = store.write_part(folder, 0, df, "trial")
    gets = []
    memory = fsspec.filesystem("memory")
    real = type(memory).cat_file
    monkeypatch.setattr(type(memory), "cat_file", lambda self, path, *a, **k: gets.append(path) or real(self, path, *a, **k))
    table = datasets.PartitionedTable(folder, {"format": 1, "key": "trial", "parts": [part]})
    pd.testing.assert_frame_equal(table.load(), df)
    assert gets == []                                      # written here: no GET
    store.PART_MEMO.clear()
    pd.testing.assert_frame_equal(table.load(partition="b"), df.iloc[[2]].reset_index(drop=True))
    assert len(gets) == 1                                  # read once from the store, then kept
    table.load()
    assert len(gets) == 1
    monkeypatch.setattr(store.PART_MEMO, "limit", 1)       # a bound below one part: only the newest is kept
    store.write_part(folder, 1, df.iloc[:1], "trial")
    newest = store.part_name(1, store.sha256(store.parquet_bytes(store.arrow_table(df.iloc[:1]))))
    assert len(store.PART_MEMO) == 1 and store.PART_MEMO.urls()[0].endswith(newest)


def test_a_table_a_run_committed_on_a_store_is_not_listed_again_within_the_run(monkeypatch):
    """On a store, the run's hash cache takes a table it committed (and an object it wrote) as written for the rest
    of the run, without a listing or a HEAD; a new run's cache asks the store again and finds the same hash, and a
    part changed behind the index is seen by it."""
    import fsspec
    folder = f"memory://written-{os.getpid()}/poses"
    df = pd.DataFrame({"trial": ["a", "b"], "x": [1.0, 2.0]})
    table = datasets.PartitionedTable(folder, None)
    digest = table.commit([store.write_part(folder, 0, df, "trial")], "trial")
    run_cache = store.HashCache({})
    run_cache.wrote_table(table.folder, digest)
    memory = fsspec.filesystem("memory")
    asked = []
    for name in ("ls", "info", "cat_file"):
        real = getattr(type(memory), name)
        monkeypatch.setattr(type(memory), name, lambda self, *a, _r=real, _n=name, **k: asked.append(_n) or _r(self, *a, **k))
    assert table.hash(run_cache) == digest and asked == []
    fresh = store.HashCache({})
    assert table.hash(fresh) == digest and "ls" in asked   # the next run lists it
    part = table.folder / table.index()["parts"][0]["file"]
    memory.pipe_file(fs.parts(part)[1], store.parquet_bytes(df.iloc[:1]))   # changed behind the index
    assert table.hash(store.HashCache({})) == f"modified:{digest}"
    assert table.hash(run_cache) == digest   # (only this run's own cache trusts it: nobody writes during a run)
