"""Notebook access: catalog.list / catalog.load, root from argument, ACQLIB_DATA, or data/."""
from __future__ import annotations

import pandas as pd
import pytest

from pipeline import catalog, store


def test_load_and_list_follow_the_root_rules(tmp_path, monkeypatch):
    root = tmp_path / "art"
    df = pd.DataFrame({"trial_id": ["a/1", "a/2"], "x": [1.0, 2.0]})
    store.write_atomic(store.table_path(root, "poses"), store.parquet_bytes(df))
    exc = pd.DataFrame([{"trial_id": "a/3", "stage": "ingest", "rule": "missing_file", "file": "f", "value": "",
                         "threshold": "", "reason": "r"}])
    store.write_atomic(store.exclusions_path(root, "ingest"), store.parquet_bytes(exc))
    assert catalog.list(root) == ["exclusions", "poses"]
    pd.testing.assert_frame_equal(catalog.load("poses", root), df)
    assert list(catalog.load("exclusions", root)["rule"]) == ["missing_file"]
    # rows left by a stage the graph no longer has (an older version's) are not counted
    store.write_atomic(store.exclusions_path(root, "surface"), store.parquet_bytes(exc.assign(stage="surface")))
    assert list(catalog.load("exclusions", root)["stage"]) == ["ingest"]
    monkeypatch.setenv("ACQLIB_DATA", str(root))
    assert catalog.list() == ["exclusions", "poses"]
    monkeypatch.delenv("ACQLIB_DATA")
    monkeypatch.chdir(tmp_path)
    assert catalog.root_dir() == catalog.root_dir("data")
    with pytest.raises(FileNotFoundError, match="acqlib run poses"):
        catalog.load("poses")


def test_atomic_write_leaves_old_file_when_interrupted(tmp_path, monkeypatch):
    target = tmp_path / "t.parquet"
    store.write_atomic(target, b"old")

    def boom(*a):
        raise KeyboardInterrupt
    monkeypatch.setattr(store.os, "replace", boom)
    with pytest.raises(KeyboardInterrupt):
        store.write_atomic(target, b"new")
    assert target.read_bytes() == b"old"
    assert not list(tmp_path.glob(".*.tmp"))
