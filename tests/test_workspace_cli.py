"""A workspace a researcher lives in (issue 25), each item through the real `acqlib` command in a fresh workspace:
parameters that stick, the run cache (restores after a --set, resumes an interrupted rollouts stage), loud partial
and bad data, progress in a log, and the CLI habits (show, --dry-run, status, dag, params, gc)."""
from __future__ import annotations

import hashlib
import io
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import REFERENCE, copy_trials
from pipeline import workspace

SCHEMA_CSV = REFERENCE / "action_schema_data.csv"
# The simulated grid kept small: the paper's schema points (no extraction), k from the workspace file, one rollout
# a pair, a short elbow sweep.
SMALL = """
[parameters.cluster_sweep]
k_max = 8
[parameters.cluster]
k = 1
[parameters.shared]
sim_trials = 1
"""


def acqlib(*args, cwd, env=None):
    e = {**os.environ, **(env or {})}
    e.pop("ACQLIB_DATA", None)
    return subprocess.run([sys.executable, "-m", "pipeline.cli", *map(str, args)], cwd=cwd, env=e,
                          capture_output=True, text=True, timeout=900)


def new_workspace(path: Path, params: str = "") -> Path:
    workspace.init(path)
    if params:
        marker = path / workspace.MARKER
        marker.write_text(marker.read_text().replace("[parameters]\n", "[parameters]\n" + params.strip() + "\n"))
    return path


def hashes(root: Path, pattern="*.parquet") -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.glob(pattern))}


def errors(err: str) -> list[str]:
    return [ln for ln in err.splitlines() if ln.strip() and not ln.startswith("pybullet build time")
            and not re.match(r"\s+\S+ \(\d+ \w+, \d+ tasks\): ", ln)]


# ---------------------------------------------------------------- parameters that stick

def test_a_parameter_in_the_workspace_file_changes_the_output_and_is_recorded_with_its_source(tmp_path):
    ws = new_workspace(tmp_path / "ws", "[parameters.cluster_sweep]\nk_max = 8\n[parameters.cluster]\nk = 5\n")
    line = next(i for i, ln in enumerate((ws / "acqlib.toml").read_text().splitlines(), 1) if ln == "k = 5")
    out = acqlib("run", "library", "--schema-csv", SCHEMA_CSV, "--workers", "1", cwd=ws)
    assert out.returncode == 0, out.stderr
    import pandas as pd
    assert len(pd.read_parquet(ws / "data" / "medoids.parquet")) == 5
    manifest = json.loads(Path(out.stdout.split("manifest ")[-1].strip()).read_text())
    rec = {s["stage"]: s for s in manifest["stages"]}["cluster"]
    assert rec["params"]["k"] == 5 and rec["param_sources"] == {"k": f"{ws / 'acqlib.toml'} line {line}"}
    assert manifest["parameters"]["values"]["cluster"] == {"k": 5}
    shown = acqlib("params", "--set", "shared.export_profile=paper", cwd=ws)
    assert shown.returncode == 0, shown.stderr
    assert f"cluster.k = 5  ({ws / 'acqlib.toml'} line {line})" in shown.stdout
    assert "shared.export_profile = 'paper'  (--set)" in shown.stdout and "shared.k_min = 4  (default)" in shown.stdout
    # --set wins over the file for one run
    over = acqlib("run", "library", "--schema-csv", SCHEMA_CSV, "--workers", "1", "--set", "cluster.k=3", cwd=ws)
    assert over.returncode == 0, over.stderr
    assert len(pd.read_parquet(ws / "data" / "medoids.parquet")) == 3


@pytest.mark.parametrize("text, expected", [
    ('[parameters.cluster]\nk = "five"\n', r"acqlib.toml line \d+: parameters.cluster.k: expected a number "
                                          r"\(default None\), got 'five'"),
    ("[parameters.clustr]\nk = 5\n", r"acqlib.toml line \d+: parameters.clustr: unknown stage 'clustr'; did you mean "
                                     r"cluster"),
    ("[parameters.rollouts]\nhold_time = 2.0\n", r"line \d+: parameters.rollouts.hold_time: stage rollouts has no "
                                                 r"parameter 'hold_time'; it reads the shared value sim_hold_time: "
                                                 r"\[parameters.shared\] sim_hold_time = 2.0"),
    ("[parameters.cluster]\nk = 1\nk_typo = [1\n", r"acqlib.toml is not valid TOML"),
])
def test_a_bad_value_in_the_workspace_file_is_refused_naming_the_file_and_line(tmp_path, text, expected):
    ws = new_workspace(tmp_path / "ws", text)
    bad = text.strip().splitlines()[1]
    line_no = next(i for i, ln in enumerate((ws / "acqlib.toml").read_text().splitlines(), 1) if ln == bad)
    before = sorted(p for p in ws.rglob("*"))
    for cmd in (["run"], ["status"], ["params"], ["dag"]) if "five" in text else (["run"],):
        out = acqlib(*cmd, cwd=ws)
        assert out.returncode == 2, (cmd, out.stdout, out.stderr)
        [line] = errors(out.stderr)
        assert re.search(expected, line), line
        # (tomllib names the line where parsing failed, here the end of the file)
        assert f"line {line_no}:" in line if "TOML" not in expected else "at line" in line
        assert "Traceback" not in out.stderr
    assert sorted(p for p in ws.rglob("*")) == before   # nothing written, nothing synthesised


# ---------------------------------------------------------------- the run cache

@pytest.fixture(scope="module")
def grid(tmp_path_factory):
    """A workspace that built `coverage` once, uninterrupted, with the SMALL grid."""
    ws = new_workspace(tmp_path_factory.mktemp("grid") / "ws", SMALL)
    out = acqlib("run", "coverage", "--schema-csv", SCHEMA_CSV, cwd=ws)
    assert out.returncode == 0, out.stderr
    return ws, out


def test_progress_lines_appear_in_a_log(grid):
    _, out = grid
    lines = [ln for ln in out.stderr.splitlines() if ln.strip().startswith("rollouts (56 plan_keys, 56 tasks): ")]
    assert len(lines) >= 3, out.stderr
    assert all(re.search(r": \d+/56 \(\d+%\), [\d.]+/s, \d+:\d\d elapsed", ln) for ln in lines)
    assert any("ETA" in ln for ln in lines) and lines[-1].split(": ")[1].startswith("56/56 (100%)")


def test_set_then_a_plain_run_restores_the_artifacts_byte_identical_without_rerunning_rollouts(grid, tmp_path):
    ws, _ = grid
    first = {**hashes(ws / "data"), **hashes(ws / "data", "library/*")}
    changed = acqlib("run", "coverage", "--schema-csv", SCHEMA_CSV, "--set", "cluster.k=2", cwd=ws)
    assert changed.returncode == 0, changed.stderr
    assert hashes(ws / "data")["medoids.parquet"] != first["medoids.parquet"]
    t0 = time.perf_counter()
    back = acqlib("run", "coverage", "--schema-csv", SCHEMA_CSV, cwd=ws)
    took = time.perf_counter() - t0
    assert back.returncode == 0, back.stderr
    manifest = json.loads(Path(back.stdout.split("manifest ")[-1].strip()).read_text())
    assert "rollouts" in manifest["restored"] and "rollouts" not in manifest["executed"]
    assert {"cluster", "library", "rollout_plan", "rollouts", "coverage"} <= set(manifest["restored"])
    assert {**hashes(ws / "data"), **hashes(ws / "data", "library/*")} == first
    assert "restored from the run cache" in back.stdout and took < 60
    again = acqlib("run", "coverage", "--schema-csv", SCHEMA_CSV, cwd=ws)   # and that state is up to date
    assert again.returncode == 0 and again.stdout.startswith("nothing to do"), again.stdout
    # the cache has a limit: gc trims it, and a trimmed cache still leaves every artifact in place
    gc = acqlib("gc", "--max-size-mb", "0", cwd=ws)
    assert gc.returncode == 0 and re.search(r"\d+ run\(s\) removed", gc.stdout), gc.stdout
    assert {**hashes(ws / "data"), **hashes(ws / "data", "library/*")} == first
    assert not list((ws / "data" / ".acqlib-cache" / "runs").glob("*.json"))


def test_an_interrupted_rollouts_stage_resumes_at_its_first_unfinished_task(grid, tmp_path):
    ws = new_workspace(tmp_path / "ws", SMALL)
    cmd = [sys.executable, "-m", "pipeline.cli", "run", "rollouts", "--schema-csv", str(SCHEMA_CSV), "--workers", "1"]
    env = {k: v for k, v in os.environ.items() if k != "ACQLIB_DATA"}
    # SIGINT as a terminal delivers it: a suite started in the background by a non-interactive shell (`... &`)
    # inherits SIGINT ignored, and so would the run, which then never sees the Ctrl-C
    proc = subprocess.Popen(cmd, cwd=ws, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    tasks = ws / "data" / ".acqlib-cache" / "tasks"
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None and len(list(tasks.glob("*/*.pkl"))) < 5:
        time.sleep(0.05)
    assert proc.poll() is None, "rollouts finished before it could be interrupted"
    os.killpg(proc.pid, signal.SIGINT)   # Ctrl-C
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "`acqlib run rollouts --schema-csv" in err and "resumes" in err
    done = len(list(tasks.glob("*/*.pkl")))
    assert 5 <= done < 56
    out = acqlib("run", "rollouts", "--schema-csv", SCHEMA_CSV, "--workers", "1", cwd=ws)
    assert out.returncode == 0, out.stderr
    m = re.search(r"rollouts: resuming: (\d+) of 56 tasks finished by an earlier run", out.stdout)
    assert m and int(m.group(1)) == done, out.stdout
    manifest = json.loads(Path(out.stdout.split("manifest ")[-1].strip()).read_text())
    assert {s["stage"]: s for s in manifest["stages"]}["rollouts"]["tasks_resumed"] == done
    grid_ws, _ = grid   # the same rows as the uninterrupted run, byte for byte
    assert hashes(ws / "data")["rollouts.parquet"] == hashes(grid_ws / "data")["rollouts.parquet"]
    assert not list(tasks.glob("*/*.pkl"))   # kept as a whole run now


# ---------------------------------------------------------------- partial and bad data are loud

@pytest.fixture(scope="module")
def built(synth_raw, tmp_path_factory):
    """A workspace whose library was built from 10 recorded trials."""
    ws = new_workspace(tmp_path_factory.mktemp("built") / "ws")
    copy_trials(synth_raw, ws / "data" / "raw", n=10)
    out = acqlib("run", "library", "--workers", "1", cwd=ws)
    assert out.returncode == 0, out.stderr
    return ws


def test_an_all_excluded_dataset_exits_non_zero_and_leaves_the_library_untouched(built, tmp_path):
    import shutil
    ws = tmp_path / "ws"
    shutil.copytree(built, ws)
    lib = ws / "data" / "library" / "acquisition_library.yaml"
    before = (lib.read_bytes(), lib.stat().st_mtime_ns)
    for f in (ws / "data" / "raw").glob("subject*/*_static_transforms.csv"):
        f.unlink()
    (ws / "data" / "raw" / "camera_intrinsics.csv").unlink()
    out = acqlib("run", "library", "--workers", "1", cwd=ws)
    assert out.returncode == 1, out.stdout + out.stderr
    [line] = errors(out.stderr)
    assert "stage ingest failed: no trial was accepted by ingest: 10 excluded (missing_file 10)" in line
    # the dataset-wide missing file is named once, up front, before any trial's exclusion
    assert out.stdout.count("camera_intrinsics.csv is missing") == 1
    assert (lib.read_bytes(), lib.stat().st_mtime_ns) == before
    show = acqlib("show", "exclusions", "--where", "stage=ingest", cwd=ws)
    assert show.returncode == 0 and "missing_file: ;" not in show.stdout and "static_transforms.csv not found" in show.stdout
    assert "10 of 10 row(s) shown" in show.stdout


def test_too_few_schema_points_is_an_error_naming_the_count_and_keeps_the_library(built, tmp_path):
    import shutil
    ws = tmp_path / "ws"
    shutil.copytree(built, ws)
    lib = ws / "data" / "library" / "acquisition_library.yaml"
    before = lib.read_bytes()
    out = acqlib("run", "library", "--workers", "1", "--set", "shared.k_min=40", cwd=ws)
    assert out.returncode == 1
    [line] = errors(out.stderr)
    assert re.search(r"stage cluster_sweep failed: .*needs at least 41 clusterable schema points; there are \d+", line)
    assert lib.read_bytes() == before


def test_a_repackaged_layout_is_explained(tmp_path, synth_raw):
    ws = new_workspace(tmp_path / "ws")
    src = next(synth_raw.glob("subject*_*"))
    bad = ws / "data" / "raw" / "subject_1_bagel" / "wrenches_poses_transforms"
    bad.mkdir(parents=True)
    for f in list(src.glob("*.csv"))[:2]:
        (bad / f.name).write_bytes(f.read_bytes())
    (ws / "data" / "raw" / "notes").mkdir()
    out = acqlib("run", cwd=ws)
    assert out.returncode == 2
    lines = errors(out.stderr)
    assert lines[0].startswith("acqlib: no recordings found under") and lines[0].endswith("Found:")
    empty = new_workspace(tmp_path / "empty")
    (empty / "data" / "raw" / "x.txt").write_text("")   # not empty, so no synthesis: one entry, explained
    one = errors(acqlib("run", cwd=empty).stderr)
    assert len(one) == 2 and one[1].strip().startswith("x.txt: not camera_intrinsics.csv")
    assert any("subject_1_bagel/: folder named like a subject but not subject{N}_{food}" in ln
               and "did you mean subject1_bagel?" in ln for ln in lines[1:])
    assert any(ln.strip().startswith("notes/: not a subject{N}_{food} folder") for ln in lines[1:])
    assert len(lines) <= 11
    assert not (ws / "data" / "raw" / "subject1_bagel").exists() and not list((ws / "data").glob("*.parquet"))


# ---------------------------------------------------------------- CLI habits

def test_show_prints_rows(built):
    out = acqlib("show", "trials", "--head", "3", cwd=built)
    assert out.returncode == 0, out.stderr
    assert out.stdout.splitlines()[0].split()[0] == "trial_id" and "3 of 10 row(s) shown" in out.stdout
    assert len([ln for ln in out.stdout.splitlines() if ln.lstrip().startswith("subject")]) == 3
    one = acqlib("show", "schema_points", "--where", "Participant=1", "--head", "1", cwd=built)
    assert one.returncode == 0 and "1 of" in one.stdout and "before --where" in one.stdout
    bad = acqlib("show", "trials", "--where", "participnt=1", cwd=built)
    assert bad.returncode == 2 and "did you mean participant" in bad.stderr


def test_no_op_run_dry_run_status_and_verbose(built):
    out = acqlib("run", "library", cwd=built)
    assert out.returncode == 0 and len(out.stdout.strip().splitlines()) == 1, out.stdout
    assert out.stdout.startswith("nothing to do: all 10 stage(s) up to date")
    verbose = acqlib("run", "library", "-v", cwd=built)
    assert verbose.stdout.count(": up to date") == 10
    status = acqlib("status", cwd=built)
    lines = status.stdout.strip().splitlines()
    assert all("stale" in ln for ln in lines) and not any("up to date" in ln for ln in lines[:-1])
    assert re.match(r"\d+ of 27 stage\(s\) stale", lines[-1])
    before = sorted((p, p.stat().st_mtime_ns) for p in built.rglob("*") if p.is_file())
    dry = acqlib("run", "library", "--dry-run", "--set", "cluster.k=2", cwd=built)
    assert dry.returncode == 0, dry.stderr
    assert re.search(r"^cluster\s+would run \(params changed: k\)", dry.stdout, re.M)
    assert "nothing was changed" in dry.stdout
    assert sorted((p, p.stat().st_mtime_ns) for p in built.rglob("*") if p.is_file()) == before


def test_dag_and_status_check_set_like_run_and_workers_zero_is_refused(built):
    for cmd in (["run"], ["status"], ["dag"], ["params"]):
        out = acqlib(*cmd, "--set", "shared.window_hz=abc", cwd=built)
        assert out.returncode == 2 and "--set shared.window_hz: expected a number" in out.stderr, (cmd, out.stderr)
    out = acqlib("run", "--workers", "0", cwd=built)
    assert out.returncode == 2 and "expected at least 1 worker process" in out.stderr


def test_init_dag_and_messages_outside_a_workspace(tmp_path):
    out = acqlib("init", tmp_path / "ws", cwd=tmp_path)
    assert out.returncode == 0 and (tmp_path / "ws" / "data" / "raw").is_dir()
    dag = acqlib("dag", cwd=tmp_path / "ws")
    shared = dag.stdout.split("shared values")[1]
    names = re.findall(r"^  (\w+) = ", shared, re.M)
    assert len(names) == len(set(names)) and "kmedoids_method" in names
    assert re.search(r"^    k = None  None = the elbow's chosen k$", dag.stdout, re.M)
    assert "    in:  calibration (optional)\n" in dag.stdout   # food_models reads it when calibrate ran
    dot = acqlib("dag", "--dot", cwd=tmp_path / "ws")
    assert dot.stdout.startswith("digraph acqlib {") and '"s:cluster" -> "a:medoids";' in dot.stdout
    assert '"a:calibration" -> "s:food_models" [style=dashed];' in dot.stdout
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    for cmd in (["list"], ["show", "trials"]):
        out = acqlib(*cmd, cwd=outside)
        assert out.returncode == 2 and "--data DIR" in out.stderr and "root=" not in out.stderr, out.stderr


def test_every_parameter_and_shared_value_has_a_description_in_dag():
    """What `acqlib dag` prints beside each value, found as it finds it: a stage parameter's comment in STAGE["params"]
    (or in a dict spread into it), a shared value's "doc"."""
    from pipeline import describe, graph
    stages = graph.load_stages()
    docs = describe.param_docs(stages)
    missing = [f"{st.name}.{name}" for st in stages for name in st.params if not docs.get((st.name, name), "").strip()]
    missing += [f"shared.{name}" for name, decl in graph.shared_declarations().items()
                if not str(decl.get("doc", "")).strip()]
    assert not missing, ("no description (a comment on the parameter's line in STAGE['params'] or right above it; "
                         f"a shared value's 'doc'): {', '.join(missing)}")


def test_no_value_is_declared_twice():
    """A value several stages use is one shared value (stages/__init__.py SHARED), never the same parameter name with
    the same default in two stages' STAGE["params"] (which one --set would then change without the other), nor a stage
    parameter that shadows a shared value."""
    import json

    from pipeline import graph
    stages = graph.load_stages()
    shared = graph.shared_declarations()
    seen: dict[tuple, list] = {}
    for st in stages:
        for name, value in st.params.items():
            if name in st.shared:
                continue
            seen.setdefault((name, json.dumps(value, sort_keys=True, default=str)), []).append(st.name)
    twice = [f"{name} = {value} in {', '.join(names)}" for (name, value), names in sorted(seen.items()) if len(names) > 1]
    shadow = [f"{st.name}.{name}" for st in stages for name in st.params if name in shared and name not in st.shared]
    assert not twice and not shadow, f"declared twice: {twice}; stage parameters named as shared values: {shadow}"


def test_reports_and_manifests_follow_the_data_root(tmp_path):
    ws = new_workspace(tmp_path / "ws", "[parameters.cluster_sweep]\nk_max = 8\n")
    for root in ("one", "two"):
        out = acqlib("run", "report_library", "--schema-csv", SCHEMA_CSV, "--data", root, "--workers", "1",
                     "--set", f"cluster.k={2 if root == 'one' else 3}", cwd=ws)
        assert out.returncode == 0, out.stderr
    one, two = (ws / "one" / "reports" / "library.html").read_text(), (ws / "two" / "reports" / "library.html").read_text()
    assert one != two and not (ws / "reports" / "library.html").exists()
    # every page opens with what it was made from
    line = re.search(r'<p class="provenance">Made from: (.*?)</p>', one).group(1)
    assert f"data root <code>{(ws / 'one').resolve()}</code>" in line and "schema points imported from" in line
    assert "407 schema points" in line and "3 rollouts per (food, action) pair" in line
    assert "<code>cluster.k=2</code> (--set), <code>cluster_sweep.k_max=8</code> (workspace file)" in line
    assert re.search(r"commit <code>[0-9a-f]{10}</code>", line)
    assert one.index('class="provenance"') < one.index("<h2>")
    assert list((ws / "one" / "manifests" / "runs").glob("run-*.json")) and not list((ws / "manifests" / "runs").glob("*"))


def test_progress_in_a_log_prints_a_line_every_tenth_or_30_seconds():
    from pipeline.execute import Progress
    now = [0.0]
    out = io.StringIO()
    bar = Progress("rollouts", 50, stream=out, clock=lambda: now[0])
    for _ in range(50):
        now[0] += 0.5
        bar.step()
    lines = out.getvalue().splitlines()
    # quiet for the first 3 s, then a line at every further 10% (and the last)
    assert [ln.split(": ")[1].split(" ")[0] for ln in lines] == ["6/50", "10/50", "15/50", "20/50", "25/50",
                                                                   "30/50", "35/50", "40/50", "45/50", "50/50"]
    assert "ETA 0:22" in lines[0] and "ETA" not in lines[-1]
    out, now[0] = io.StringIO(), 0.0
    bar = Progress("slow", 1000, stream=out, clock=lambda: now[0])
    for _ in range(3):
        now[0] += 31.0
        bar.step()
    assert len(out.getvalue().splitlines()) == 3   # a line every 30 s although far less than 10% is done
    # a task that runs for minutes with nothing finishing: the heartbeat still writes a line every 30 s
    out, now[0] = io.StringIO(), 0.0
    bar = Progress("long", 14, stream=out, clock=lambda: now[0])
    bar.step(12)   # quiet: within the first 3 s
    for t in (20.0, 31.0, 45.0, 62.0):
        now[0] = t
        bar.beat()
    lines = out.getvalue().splitlines()
    assert len(lines) == 2 and all("12/14" in ln for ln in lines), lines   # at 31 s and 62 s
    bar.start_heartbeat(every=0.01)   # the thread stops with close()
    bar.close()
    assert not bar._beats.is_alive()
