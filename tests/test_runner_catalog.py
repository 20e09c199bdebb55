"""The runner goes through the catalog: every name is a dataset (pipeline/datasets.py), an import stands in for a
stage's output whatever it is, and a whole-table stage is called and checked by invoke.call."""
from __future__ import annotations

import ast
import importlib
import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pandas as pd
import pytest

import stages
from conftest import REFERENCE, REPO
from pipeline import catalog, datasets, graph, runner as runner_mod
from pipeline.runner import RunConfig, Runner, run_catalog
from pipeline.stage import Stage, StageDeclarationError, StageError


def _cfg(tmp_path, **kw) -> RunConfig:
    return RunConfig(data=tmp_path / "data", raw=tmp_path / "no-raw", reports=tmp_path / "reports",
                     manifests=tmp_path / "man", workers=1, **kw)


def test_runner_names_no_domain_dataset():
    """Only run_catalog (the wiring of a run's datasets) names the recordings, the schema CSV or the reports root:
    the Runner class itself asks the catalog."""
    tree = ast.parse((REPO / "pipeline" / "runner.py").read_text())
    [cls] = [n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "Runner"]
    names = {"raw", "schema_points", "schema_csv", "instance_masks", "manual_exclusions", "reports"}
    found = [(n.lineno, n.value) for n in ast.walk(cls) if isinstance(n, ast.Constant) and isinstance(n.value, str)
             and (n.value in names or n.value.startswith("reports/"))]
    found += [(n.lineno, n.attr) for n in ast.walk(cls) if isinstance(n, ast.Attribute) and n.attr in names]
    assert found == []


def test_run_catalog_supplies_every_source_of_the_graph(tmp_path):
    cat = run_catalog(_cfg(tmp_path))
    assert set(cat.sources) == graph.source_names() and cat.imports == {}
    assert isinstance(cat.dataset("raw"), datasets.DirectorySource)
    assert isinstance(cat.dataset("poses"), datasets.Table) and cat.dataset("poses").path == tmp_path / "data" / "poses.parquet"
    assert cat.files.path("reports/library.html") == tmp_path / "reports" / "library.html"
    assert cat.files.path("library/acquisition_library.yaml") == tmp_path / "data" / "library" / "acquisition_library.yaml"
    with_csv = run_catalog(_cfg(tmp_path, schema_csv=REFERENCE / "action_schema_data.csv"))
    assert isinstance(with_csv.imports["schema_points"], datasets.CsvImport)


def test_a_source_declared_by_the_stage_package_is_a_flag_a_keyword_and_a_dataset(tmp_path, monkeypatch):
    """Adding an external input is one row of the stage package's SOURCES: the CLI option, RunConfig's keyword, the
    run's catalog and `acqlib init` follow from it, with no edit to pipeline/."""
    from pipeline import cli
    extra = {"kind": "csv", "columns": ["a", "b"], "location": "{workspace}/manifests/extra.csv", "init": "copy",
             "shipped": "conftest:extra_csv_file", "flag": "--extra-list", "metavar": "FILE", "help": "an extra list"}
    monkeypatch.setattr(stages, "SOURCES", {**stages.SOURCES, "extra_list": extra})
    shipped = tmp_path / "shipped.csv"
    shipped.write_text("a,b\n1,2\n")
    import conftest
    monkeypatch.setattr(conftest, "extra_csv_file", lambda: shipped, raising=False)
    assert "extra_list" in graph.source_names()
    args = cli.build_parser().parse_args(["run", "--extra-list", str(shipped), "--data", str(tmp_path / "d")])
    assert args.extra_list == str(shipped)
    cfg = _cfg(tmp_path, extra_list=shipped)
    assert cfg.extra_list == shipped and cfg.where()["extra_list"] == str(shipped.resolve())
    cat = run_catalog(cfg)
    assert isinstance(cat.dataset("extra_list"), datasets.CsvTable)
    assert cat.dataset("extra_list").load().to_dict("records") == [{"a": "1", "b": "2"}]
    created = workspace_init(tmp_path / "ws")
    assert (tmp_path / "ws" / "manifests" / "extra.csv").read_text() == shipped.read_text()
    assert tmp_path / "ws" / "manifests" / "extra.csv" in created
    with pytest.raises(ValueError, match="no source 'extra_lsit'; did you mean extra_list"):
        _cfg(tmp_path, extra_lsit=shipped)


def workspace_init(root):
    from pipeline import workspace
    return workspace.init(root)


class ParquetImport(datasets.Dataset):
    """A test import of another kind than the schema CSV: a Parquet file from elsewhere."""
    name = "actions_file"

    def __init__(self, path):
        self.path = Path(path)

    def load(self):
        return pd.read_parquet(self.path)

    def hash(self, cache=None):
        return datasets.Table(self.path).hash(cache)


def test_any_import_stands_in_for_its_stage_and_whole_stages_go_through_stage_call(paper_actions, tmp_path,
                                                                                  monkeypatch):
    """Importing `actions` (not the schema CSV) drops the library stage, plans only what needs no recordings, and
    the whole-table stages are called through invoke.call."""
    src = tmp_path / "elsewhere" / "actions.parquet"
    src.parent.mkdir()
    paper_actions.to_parquet(src)
    real = run_catalog

    def with_import(cfg):
        cat = real(cfg)
        cat.imports["actions"] = ParquetImport(src)
        return cat
    monkeypatch.setattr(runner_mod, "run_catalog", with_import)
    called = []
    from pipeline import invoke
    real_call = invoke.call
    monkeypatch.setattr(invoke, "call", lambda st, *a, **k: called.append(st.name) or real_call(st, *a, **k))
    r = Runner(_cfg(tmp_path), log=lambda *a: None)
    assert "library" not in r.by_name and r.bypassed == {"raw", "manual_exclusions", "instance_masks"}
    planned = {s.name for s in r.plan(None)}
    assert {"rollout_plan", "rollouts", "coverage", "report_validation", "food_models"} <= planned
    assert not planned & {"ingest", "library", "templates", "template_rollouts", "report_extraction"}
    manifest = r.run(["rollout_plan"])
    assert manifest["executed"] == ["actions_file", "food_models", "rollout_plan"]
    assert manifest["stages"][0]["outputs"]["actions"]["rows"] == len(paper_actions)
    assert called == ["food_models", "rollout_plan"]
    pd.testing.assert_frame_equal(catalog.load("actions", tmp_path / "data"), pd.read_parquet(src))
    assert len(catalog.load("rollout_plan", tmp_path / "data")) > 0


@pytest.fixture()
def probe_stage(tmp_path, monkeypatch):
    """A stage module written under tmp_path, found by the graph as stages.probe_catalog."""
    folder = tmp_path / "pkg"
    folder.mkdir()
    monkeypatch.setattr(stages, "__path__", [*stages.__path__, str(folder)])

    def write(body: str):
        (folder / "probe_catalog.py").write_text(textwrap.dedent(body))
        sys.modules.pop("stages.probe_catalog", None)
        importlib.invalidate_caches()
    yield write
    sys.modules.pop("stages.probe_catalog", None)


def test_a_whole_table_result_is_checked_once_by_stage_call(probe_stage, tmp_path):
    probe_stage("""
        import pandas as pd
        STAGE = {"name": "probe_catalog", "inputs": [], "outputs": ["probe_out"], "files": ["reports/probe.html"]}

        def run(tables, params):
            return {"probe_out": pd.DataFrame({"x": [1]}), "surprise": pd.DataFrame(), "files": {"reports/probe.html": b"p"}}
    """)
    with pytest.raises(StageError, match="'surprise', which is not a declared output") as err:
        Runner(_cfg(tmp_path), log=lambda *a: None).run(["probe_catalog"])
    manifest = json.loads(Path(err.value.manifest).read_text())
    assert manifest["status"] == "failed" and manifest["failed"]["stage"] == "probe_catalog"
    assert not (tmp_path / "data" / "probe_out.parquet").exists()
    probe_stage("""
        import pandas as pd
        STAGE = {"name": "probe_catalog", "inputs": [], "outputs": ["probe_out"], "files": ["reports/probe.html"]}

        def run(tables, params):
            return {"probe_out": pd.DataFrame({"x": [1]}), "files": {"reports/probe.html": b"p"}}
    """)
    manifest = Runner(_cfg(tmp_path), log=lambda *a: None).run(["probe_catalog"])
    assert manifest["executed"] == ["probe_catalog"]
    assert (tmp_path / "reports" / "probe.html").read_bytes() == b"p"  # routed by the catalog's files


def test_schema_csv_entry_point_end_to_end_through_the_cli(tmp_path):
    """`acqlib run report_library --schema-csv FILE`, outside any recordings: the library and its report are built;
    a second run only re-reads the CSV; the manifest records the import like a stage."""
    cmd = [sys.executable, "-m", "pipeline.cli", "run", "report_library", "--schema-csv",
           str(REFERENCE / "action_schema_data.csv"), "--data", str(tmp_path / "data"), "--reports",
           str(tmp_path / "reports"), "--manifests", str(tmp_path / "man"), "--workers", "1"]
    out = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path, timeout=600)
    assert out.returncode == 0, out.stderr
    assert "schema_csv, cluster_sweep, cluster, report_library" in out.stdout
    assert (tmp_path / "reports" / "library.html").stat().st_size > 1000
    assert len(catalog.load("schema_points", tmp_path / "data")) == 407
    again = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path, timeout=600)
    # the import is read again, and no stage reruns: one line
    assert again.returncode == 0 and again.stdout.startswith("nothing to do: all 3 stage(s) up to date"), again.stdout
    [first, _] = sorted((tmp_path / "man").glob("run-*.json"))
    rec = json.loads(first.read_text())["stages"][0]
    assert rec["stage"] == "schema_csv" and rec["inputs"] == {"schema_csv": str(REFERENCE / "action_schema_data.csv")}
    assert rec["outputs"]["schema_points"]["rows"] == 407
    missing = subprocess.run([*cmd[:6], str(tmp_path / "nope.csv"), *cmd[7:]], capture_output=True, text=True,
                             cwd=tmp_path, timeout=600)
    assert missing.returncode == 2 and "nope.csv not found" in missing.stderr


def test_keys_per_task_sets_the_task_size_and_is_checked(probe_stage, tmp_path):
    """rollouts takes one (food, action) pair a task (a pair costs 0.1-8 s: chunks of 6 left one long chunk running
    alone at the end of the grid); a stage without keys_per_task gets the runner's chunks. A keys_per_task on a
    stage that does not fan out, or one below 1, is a declaration error."""
    runner = Runner(_cfg(tmp_path), log=lambda *a: None)
    keys = [f"food/{i:03d}" for i in range(196)]
    rollouts, first_frame = Stage.from_module("stages.rollouts"), Stage.from_module("stages.first_frame")
    assert rollouts.keys_per_task == 1 and first_frame.keys_per_task is None
    assert runner._chunks(keys, rollouts) == [[k] for k in keys]
    chunks = runner._chunks(keys, first_frame)
    assert len(chunks) == 9 and max(map(len, chunks)) == 24 and sum(chunks, []) == keys   # 196 // 8
    for bad in ('"keys_per_task": 1', '"fan_out_by": "trial_id", "keys_per_task": 0'):
        probe_stage(f"""
            STAGE = {{"name": "probe_catalog", "inputs": ["x"], "outputs": ["probe_out"], {bad}}}

            def run(tables, params):
                return {{}}
        """)
        with pytest.raises(StageDeclarationError, match="keys_per_task must be a positive int"):
            Stage.from_module("stages.probe_catalog")


def test_a_stage_is_named_as_its_module(probe_stage):
    """The catalog lists stages by module name without importing them, so a STAGE name that is not the module's is a
    declaration error naming both."""
    probe_stage("""
        STAGE = {"name": "probe", "inputs": [], "outputs": ["probe_out"]}

        def run(tables, params):
            return {}
    """)
    with pytest.raises(StageDeclarationError, match="STAGE name 'probe' must be the module's name 'probe_catalog'"):
        Stage.from_module("stages.probe_catalog")
