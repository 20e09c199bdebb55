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


# ---------------------------------------------------------------- dataset kinds: load, save, hash

def test_table_round_trips_and_saves_only_changed_bytes(tmp_path):
    from pipeline import datasets
    t = datasets.Table(tmp_path / "t.parquet")
    assert not t.exists() and t.hash() is None
    df = pd.DataFrame({"trial_id": ["a/1", "a/2"], "x": [1.5, 2.5]})
    digest = t.save(df)
    assert digest == store.file_hash(t.path) == t.hash() == t.hash(store.HashCache({}))
    pd.testing.assert_frame_equal(t.load(), df)
    mtime = t.path.stat().st_mtime_ns
    assert t.save(df.copy()) == digest and t.path.stat().st_mtime_ns == mtime  # same bytes: file left alone
    assert t.save(df.assign(x=[1.5, 3.0])) != digest


def test_a_table_saved_in_the_run_loads_as_a_fresh_read_would(tmp_path, monkeypatch):
    """A table saved through a catalog is loaded from the Arrow table it was encoded from (no read-back): the same
    DataFrame as a fresh Parquet read, dtypes included (strings, bytes, lists, an empty table); once the file is
    replaced by another, the file is read."""
    import numpy as np
    from pipeline import datasets
    cat = catalog.Catalog(tmp_path)
    frames = {
        "mixed": pd.DataFrame({"trial_id": ["a/1", "a/2"], "n": [1, 2], "x": [1.5, np.nan], "ok": [True, False],
                               "png": [b"\x89PNG", b""], "trace": [np.array([1.0, 2.0]), np.array([])]}),
        "empty": pd.DataFrame(columns=["trial_id", "rule"]),
    }
    for name, df in frames.items():
        t = cat.dataset(name)
        t.save(df)
        fresh = store.read_table(t.path)
        monkeypatch.setattr(store, "read_table", lambda p: (_ for _ in ()).throw(AssertionError("read back")))
        got = cat.dataset(name).load()
        monkeypatch.undo()
        pd.testing.assert_frame_equal(got, fresh, check_exact=True)
        assert list(got.dtypes) == list(fresh.dtypes)
        assert store.parquet_bytes(got) == t.path.read_bytes()
    other = pd.DataFrame({"trial_id": ["b/1"], "n": [3], "x": [0.0], "ok": [True], "png": [b""],
                          "trace": [np.array([3.0])]})
    store.write_atomic(cat.dataset("mixed").path, store.parquet_bytes(other))   # replaced behind the catalog's back
    pd.testing.assert_frame_equal(cat.dataset("mixed").load(), store.read_table(cat.dataset("mixed").path))
    assert cat.dataset("mixed").load()["trial_id"].tolist() == ["b/1"]
    assert datasets.Table(cat.dataset("mixed").path).written is None   # a notebook's table: always from the file


def test_hash_cache_remembers_a_written_file_without_reading_it(tmp_path, monkeypatch):
    path = tmp_path / "f.bin"
    digest, _ = store.write_if_changed(path, b"abc")
    cache = store.HashCache({})
    cache.remember(path, digest)
    monkeypatch.setattr(store, "file_hash", lambda p: (_ for _ in ()).throw(AssertionError("read")))
    assert cache(path) == digest
    monkeypatch.undo()
    store.write_atomic(path, b"abd")    # changed since: hashed from its bytes again
    assert cache(path) == store.sha256(b"abd")


def test_exclusions_join_stage_tables_in_the_order_given(tmp_path):
    from pipeline import datasets
    from pipeline.stage import exclusion_columns
    cat = catalog.Catalog(tmp_path)
    row = {c: "" for c in exclusion_columns()}
    cat.exclusions("b").save(pd.DataFrame([{**row, "trial_id": "t2", "stage": "b"}]))
    cat.exclusions("a").save(pd.DataFrame([{**row, "trial_id": "t1", "stage": "a"}]))
    joined = cat.joined_exclusions(["a", "b", "never_ran"])
    assert isinstance(joined, datasets.Exclusions) and joined.exists()
    out = joined.load()
    assert list(out.columns) == exclusion_columns() and list(out["stage"]) == ["a", "b"]
    assert list(cat.joined_exclusions(["b", "a"]).load()["stage"]) == ["b", "a"]
    before = joined.hash()
    cat.exclusions("never_ran").save(pd.DataFrame([{**row, "trial_id": "t3", "stage": "never_ran"}]))
    assert joined.hash() != before and len(joined.load()) == 3


def test_files_route_by_prefix_and_remove_only_what_they_wrote(tmp_path):
    from pipeline import datasets
    files = catalog.Catalog(tmp_path / "data", tmp_path / "rep").files
    written = files.save({"library/a.yaml": b"a: 1\n", "reports/x/index.html": b"<html>"})
    assert (tmp_path / "data" / "library" / "a.yaml").read_bytes() == b"a: 1\n"
    assert (tmp_path / "rep" / "x" / "index.html").read_bytes() == b"<html>"
    assert written == {"library/a.yaml": store.sha256(b"a: 1\n"), "reports/x/index.html": store.sha256(b"<html>")}
    assert files.load(written) == {"library/a.yaml": b"a: 1\n", "reports/x/index.html": b"<html>"}
    assert all(files.hash(rel) == digest for rel, digest in written.items())
    (tmp_path / "rep" / "x" / "index.html").write_bytes(b"edited by hand")
    assert not files.remove("reports/x/index.html", written["reports/x/index.html"])  # someone's edit is kept
    assert files.remove("library/a.yaml", written["library/a.yaml"]) and files.hash("library/a.yaml") is None
    (tmp_path / "rep" / "x" / ".index.html.123.tmp").write_bytes(b"half")
    assert files.leftovers() == [tmp_path / "rep" / "x" / ".index.html.123.tmp"]
    with pytest.raises(datasets.DatasetError, match="no root"):
        datasets.Files({"reports/": tmp_path}).path("library/a.yaml")


def test_file_table_is_one_row_per_file(tmp_path):
    from pipeline import datasets
    masks = datasets.FileTable(tmp_path / "masks", "*.png", key="trial_id", column="png")
    df = pd.DataFrame({"trial_id": ["subject1_apple/1", "subject2_kiwi/3"], "png": [b"\x89PNG-a", b"\x89PNG-b"]})
    digest = masks.save(df)
    assert (tmp_path / "masks" / "subject2_kiwi" / "3.png").read_bytes() == b"\x89PNG-b"
    pd.testing.assert_frame_equal(masks.load(), df)
    assert digest == datasets.tree_hash(tmp_path / "masks")
    none = datasets.FileTable(None, "*.png", key="trial_id", column="png")
    assert none.hash() == "none" and list(none.load().columns) == ["trial_id", "png"] and none.load().empty


def test_raw_source_reads_through_its_reader_and_is_never_written(synth_raw, tmp_path):
    from pipeline import datasets, graph
    reader = graph.declared("SOURCES")["raw"]["reader"]
    src = datasets.DirectorySource(synth_raw, reader, name="raw")
    found = src.load()
    assert len(found) == 30 and found == graph.resolve(reader).discover(synth_raw)
    src.check()
    files = graph.resolve(reader).input_files(synth_raw)
    assert src.hash() == datasets.tree_hash(synth_raw, None, files)
    assert "stages.common.raw" in src.code_modules() and len(src.code_modules()) > 1
    with pytest.raises(datasets.DatasetError, match="never written"):
        src.save(pd.DataFrame())
    missing = datasets.DirectorySource(tmp_path / "nowhere", reader, name="raw")
    assert missing.hash() == "missing"
    with pytest.raises(datasets.DatasetError, match="raw directory .* does not exist"):
        missing.load()
    (tmp_path / "empty").mkdir()
    with pytest.raises(datasets.DatasetError, match="no recordings found under"):
        datasets.DirectorySource(tmp_path / "empty", reader, name="raw").check()


def test_csv_table_round_trips_as_stripped_strings(tmp_path):
    from pipeline import datasets
    cols = ["participant", "food", "trial", "reason"]
    path = tmp_path / "manual.csv"
    path.write_text("# a comment\nparticipant,food,trial,reason,extra\n 2 ,kiwi,2, hand ,x\n")
    t = datasets.CsvTable(path, cols, what="manual exclusion list")
    df = t.load()
    assert df.to_dict("records") == [{"participant": "2", "food": "kiwi", "trial": "2", "reason": "hand"}]
    assert t.hash() == store.file_hash(path)
    again = datasets.CsvTable(tmp_path / "copy.csv", cols)
    assert again.save(df) == store.file_hash(tmp_path / "copy.csv")
    pd.testing.assert_frame_equal(again.load(), df)
    with pytest.raises(datasets.DatasetError, match="manual exclusion list .*gone.csv not found"):
        datasets.CsvTable(tmp_path / "gone.csv", cols, what="manual exclusion list").check()
    path.write_text("participant,food\n1,kiwi\n")
    with pytest.raises(datasets.DatasetError, match="lacks column"):
        datasets.CsvTable(path, cols).load()


def test_csv_import_converts_the_papers_csv_and_is_never_written(tmp_path):
    from pipeline import datasets
    from stages import reference
    path = reference.path("action_schema_data.csv")
    convert = "stages.common.schema:from_paper_csv"   # as the stage package's SOURCES declares it
    imp = datasets.CsvImport(path, convert, name="schema_csv")
    df = imp.load()
    assert len(df) == 407 and "Food" in df.columns and imp.name == "schema_csv"
    assert imp.hash() == store.file_hash(path)
    with pytest.raises(datasets.DatasetError, match="schema_csv import .* is read, never written"):
        imp.save(df)
    with pytest.raises(datasets.DatasetError, match="not found"):
        datasets.CsvImport(tmp_path / "none.csv", convert, name="schema_csv").check()


def test_reading_some_columns_tolerates_a_table_written_without_them(tmp_path):
    """The exclusion summary reads key_kind, which exclusion tables of earlier versions lack: those come back empty
    (and count as trial rows), the run's summary is not lost."""
    import pandas as pd

    from pipeline import store
    path = tmp_path / "old.parquet"
    pd.DataFrame({"trial_id": ["s1_kiwi/1"], "rule": ["too_short"]}).to_parquet(path)
    out = store.read_table(path, ["trial_id", "key_kind", "rule"])
    assert list(out.columns) == ["trial_id", "key_kind", "rule"] and out["key_kind"].isna().all()
    assert out["trial_id"].tolist() == ["s1_kiwi/1"]
