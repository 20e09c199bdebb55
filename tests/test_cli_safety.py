"""Commands a user can type that must never destroy results: each gives its exit code and a one-line message, and
leaves every existing artifact, manifest and report as it was. Through the real `acqlib` command."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import REFERENCE, copy_trials, tree_state
from pipeline import workspace
from stages import reference

REPO = Path(__file__).resolve().parents[1]


def acqlib(*args, cwd):
    env = {**os.environ}
    env.pop("ACQLIB_DATA", None)
    return subprocess.run([sys.executable, "-m", "pipeline.cli", *map(str, args)], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=600)


def one_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip() and not ln.startswith("pybullet build time")]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


@pytest.fixture(scope="module")
def built(synth_raw, tmp_path_factory):
    """A workspace with a finished extraction run on 4 trials."""
    ws = tmp_path_factory.mktemp("ws")
    workspace.init(ws)
    copy_trials(synth_raw, ws / "data" / "raw", n=4)
    out = acqlib("run", "schema_points", "--workers", "1", cwd=ws)
    assert out.returncode == 0, out.stderr
    assert "of 4 trials excluded" in out.stdout
    return ws


def state(ws: Path) -> dict:
    return {k: v for k, v in tree_state(ws).items() if not k.startswith("data/raw/")}


def test_empty_raw_directory_is_refused_before_anything_is_written(built, tmp_path):
    before = state(built)
    (tmp_path / "empty").mkdir()
    out = acqlib("run", "--raw", tmp_path / "empty", cwd=built)
    assert out.returncode == 2
    assert "no recordings found under" in one_line(out.stderr)
    assert state(built) == before


def test_bad_set_value_names_the_parameter_and_the_type(built):
    before = state(built)
    out = acqlib("run", "--set", "shared.window_hz=abc", cwd=built)
    assert out.returncode == 2
    line = one_line(out.stderr)
    assert "window_hz" in line and "expected a number" in line
    for bad, words in [("shared.window_hz=-1", "[0.01, inf]"), ("shared.export_profile=robt", "one of"),
                       ("shared.window=3", "did you mean window_hz"), ("cluster.kk=3", "did you mean k"),
                       ("nosuch.x=1", "unknown stage"),
                       ("smooth.window_hz=4", "is a shared value")]:
        out = acqlib("run", "--set", bad, cwd=built)
        assert out.returncode == 2 and words in one_line(out.stderr), (bad, out.stderr)
    assert state(built) == before


def test_unknown_target_suggests_the_closest_names(built):
    out = acqlib("run", "schema_pointz", cwd=built)
    assert out.returncode == 2 and "did you mean schema_points" in one_line(out.stderr)


def test_a_failing_stage_is_one_line_and_recorded_in_the_manifest(tmp_path):
    workspace.init(tmp_path)
    args = ["run", "library", "--schema-csv", REFERENCE / "action_schema_data.csv", "--workers", "1"]
    assert acqlib(*args, cwd=tmp_path).returncode == 0
    before = state(tmp_path)
    out = acqlib(*args, "--set", "cluster.k=500", cwd=tmp_path)  # more clusters than the 407 points
    assert out.returncode == 1
    line = one_line(out.stderr)
    assert line.startswith("acqlib: stage cluster failed") and "--debug" in line
    runs = sorted((tmp_path / "manifests" / "runs").glob("*.json"))
    manifest = json.loads(runs[-1].read_text())
    assert manifest["status"] == "failed" and manifest["failed"]["stage"] == "cluster"
    assert manifest["failed"]["error"]
    # the artifacts are those of the good run; only a new manifest was added
    after = state(tmp_path)
    assert {k: v for k, v in after.items() if k in before} == before
    assert set(after) - set(before) == {str(runs[-1].relative_to(tmp_path))}
    debug = acqlib(*args, "--set", "cluster.k=500", "--debug", cwd=tmp_path)
    assert debug.returncode == 1 and "Traceback" in debug.stderr


def test_outside_a_workspace_nothing_is_scattered(tmp_path):
    out = acqlib("run", "--data", tmp_path / "x", cwd=tmp_path)
    assert out.returncode == 2
    assert "not inside an acqlib workspace" in one_line(out.stderr) and "acqlib init" in out.stderr
    assert list(tmp_path.iterdir()) == []
    out = acqlib("list", cwd=tmp_path)
    assert out.returncode == 2 and "not inside an acqlib workspace" in one_line(out.stderr)


def test_workspace_is_found_upward_and_init_makes_one(tmp_path):
    workspace.init(tmp_path / "ws")
    assert (tmp_path / "ws" / "manifests" / "manual_exclusions.csv").read_bytes() == \
        reference.path("manual_exclusions.csv").read_bytes()
    sub = tmp_path / "ws" / "notebooks" / "deep"
    sub.mkdir(parents=True)
    assert workspace.find(sub) == (tmp_path / "ws").resolve()
    out = acqlib("init", tmp_path / "other", cwd=tmp_path)
    assert out.returncode == 0 and (tmp_path / "other" / "acqlib.toml").is_file()


def test_missing_manual_exclusion_list_is_an_error(built, tmp_path):
    ws = tmp_path / "ws"
    workspace.init(ws)
    copy_trials(built / "data" / "raw", ws / "data" / "raw", n=1)
    (ws / "manifests" / "manual_exclusions.csv").unlink()
    out = acqlib("run", "schema_points", "--workers", "1", cwd=ws)
    assert out.returncode == 2 and "manual exclusion list" in one_line(out.stderr)
    assert not (ws / "data" / "trials.parquet").exists()


def test_version_and_help_text_for_every_option():
    out = acqlib("--version", cwd=REPO)
    assert out.returncode == 0 and out.stdout.startswith("acqlib ")
    from pipeline.cli import build_parser
    parser = build_parser()
    subparsers = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    for name, sub in subparsers.choices.items():
        for action in sub._actions:
            assert action.help, f"acqlib {name} {action.dest} has no help text"


def test_repository_copy_of_manual_exclusions_is_the_packaged_one():
    assert (REPO / "manifests" / "manual_exclusions.csv").read_bytes() == \
        reference.path("manual_exclusions.csv").read_bytes()


def test_nothing_refers_to_a_shared_folder_beside_the_checkout():
    """A user's clone has no shared folder beside it: code, tests, scripts, README and CI must not point there."""
    files = subprocess.run(["git", "ls-files"], cwd=REPO, capture_output=True, text=True).stdout.split()
    if not files:
        pytest.skip("not a git checkout")
    needle = "../" + "shared"  # split so this file does not match itself
    hits = []
    for rel in files:
        path = REPO / rel
        if not path.is_file() or path.suffix in {".png", ".jpg", ".parquet", ".mcap"}:
            continue
        text = path.read_text(errors="ignore")
        if needle in text or ('parent / "shared"' in text and rel != "tests/test_cli_safety.py"):
            hits.append(rel)
    assert hits == []
