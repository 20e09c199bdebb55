"""The code hash that makes a stage stale: its module, the stages.* modules it imports (found by walking the AST, so
an imported constant counts), the data files they declare (DATA_FILES), and the versions of the libraries it
declares."""
from __future__ import annotations

import importlib
import sys
import textwrap

import pytest

import stages
from pipeline import codehash, provenance
from pipeline.stage import Stage


@pytest.fixture()
def temp_stages(tmp_path, monkeypatch):
    """Modules written under tmp_path become importable as stages.<name> (the real code path, no monkeypatched hash)."""
    monkeypatch.setattr(stages, "__path__", [*stages.__path__, str(tmp_path)])
    written = []

    def write(name: str, source: str):
        (tmp_path / f"{name}.py").write_text(textwrap.dedent(source))
        written.append(f"stages.{name}")
        for mod in written:
            sys.modules.pop(mod, None)
        importlib.invalidate_caches()
    yield write
    for mod in written:
        sys.modules.pop(mod, None)


STAGE_SOURCE = """
    from stages.probe_shared import LIMIT

    STAGE = {"name": "probe_stage", "inputs": [], "outputs": [], "params": {}, "versions": ["kneed"]}

    def run(tables, params):
        return {"limit": LIMIT}
"""


def _hash(module="stages.probe_stage"):
    return codehash.code_hash(Stage.from_module(module))


def test_imported_constant_and_data_file_and_version_change_the_hash(temp_stages, tmp_path, monkeypatch):
    temp_stages("probe_shared", "LIMIT = 1\n")
    temp_stages("probe_stage", STAGE_SOURCE)
    first = _hash()
    assert _hash() == first  # stable
    temp_stages("probe_shared", "LIMIT = 2\n")  # only the imported module's constant changes
    second = _hash()
    assert second != first
    (tmp_path / "probe_table.csv").write_text("a,b\n1,2\n")  # a data file beside the modules, declared by none
    assert _hash() == second
    temp_stages("probe_shared", "LIMIT = 2\nDATA_FILES = ('probe_table.csv',)\n")   # now declared
    declared = _hash()
    (tmp_path / "probe_table.csv").write_text("a,b\n1,3\n")  # its content counts
    third = _hash()
    assert third != declared != second
    real = provenance.dist_version
    monkeypatch.setattr(provenance, "dist_version", lambda d: "0.0.0-other" if d == "kneed" else real(d))
    assert _hash() != third  # a declared library's version
    monkeypatch.setattr(provenance, "dist_version", lambda d: "0.0.0-other" if d == "pybullet" else real(d))
    assert _hash() == third  # an undeclared one does not count


def test_unrelated_module_does_not_change_the_hash(temp_stages):
    temp_stages("probe_shared", "LIMIT = 1\n")
    temp_stages("probe_other", "X = 1\n")
    temp_stages("probe_stage", STAGE_SOURCE)
    first = _hash()
    temp_stages("probe_other", "X = 2\n")
    assert _hash() == first


def test_manifest_records_the_environment(tmp_path):
    from pipeline.runner import RunConfig, Runner
    from stages import reference
    cfg = RunConfig(data=tmp_path / "d", raw=tmp_path / "none", reports=tmp_path / "r", manifests=tmp_path / "m",
                    workers=1, schema_csv=reference.path("action_schema_data.csv"))
    manifest = Runner(cfg, log=lambda *a: None).run(["elbow"])
    env = manifest["environment"]
    assert env["python"].startswith("3.") and env["acqlib"]
    assert env["libraries"]["numpy"] and env["libraries"]["scikit-learn-extra"] and env["libraries"]["pybullet"]
    assert env["git"] is None or set(env["git"]) == {"commit", "dirty"}


def test_an_import_nested_in_functions_and_blocks_counts(temp_stages):
    """The walk visits every statement block (function bodies, try/except, if, with, match): a module imported only
    inside them is part of the hash, as one imported at the top is."""
    temp_stages("probe_lazy", "LIMIT = 1\n")
    temp_stages("probe_nested", """
        STAGE = {"name": "probe_nested", "inputs": [], "outputs": [], "params": {}}

        def run(tables, params):
            try:
                pass
            except ImportError:
                pass
            else:
                if params:
                    with open(__file__):
                        match params:
                            case {"lazy": True}:
                                from stages.probe_lazy import LIMIT
                                return {"limit": LIMIT}
            return {}
    """)
    import stages.probe_lazy  # noqa: F401  (loaded, as it would be once run() has run)
    first = _hash("stages.probe_nested")
    temp_stages("probe_lazy", "LIMIT = 2\n")
    import stages.probe_lazy  # noqa: F401,F811
    assert _hash("stages.probe_nested") != first
