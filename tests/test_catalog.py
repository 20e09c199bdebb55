"""Notebook access: catalog.list / catalog.load, root from argument, ACQLIB_DATA, or data/."""
from __future__ import annotations

import pandas as pd
import pytest

from pipeline import catalog, store, workspace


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
    # outside any workspace: an error that says so, never an empty list
    monkeypatch.chdir(tmp_path)
    with pytest.raises(catalog.CatalogError, match="not inside an acqlib workspace"):
        catalog.list()
    # inside a workspace (found upward from a subfolder): its data/
    workspace.init(tmp_path / "ws")
    (tmp_path / "ws" / "notebooks").mkdir()
    monkeypatch.chdir(tmp_path / "ws" / "notebooks")
    assert catalog.root_dir() == (tmp_path / "ws" / "data").resolve()
    with pytest.raises(catalog.CatalogError, match=r"no artifacts under .*ws/data"):
        catalog.list()
    with pytest.raises(FileNotFoundError, match="acqlib run poses"):
        catalog.load("poses")
    with pytest.raises(catalog.CatalogError, match="does not exist"):
        catalog.load("poses", tmp_path / "nowhere")


def test_loading_a_table_imports_no_stage_code(tmp_path):
    """A notebook's catalog.load reads Parquet: no stage, pybullet or scikit-learn-extra import."""
    import subprocess
    import sys
    root = tmp_path / "art"
    store.write_atomic(store.exclusions_path(root, "ingest"), store.parquet_bytes(pd.DataFrame({"trial_id": ["a"]})))
    code = ("import sys; from pipeline import catalog; catalog.load('exclusions', %r); "
            "bad = [m for m in sys.modules if m.split('.')[0] in ('stages', 'pybullet', 'sklearn_extra')]; "
            "print(bad); sys.exit(1 if bad else 0)" % str(root))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr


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
