"""Shared fixtures: a synthetic dataset made once per test session, and helpers to run the pipeline."""
from __future__ import annotations

import hashlib
import shutil
from pathlib import Path

import pytest

from stages import reference

REPO = Path(__file__).resolve().parents[1]
REFERENCE = Path(str(reference.path("action_schema_data.csv"))).parent   # the paper's data, shipped in the package


def run_stage(module, tables, params=None, each=False):
    """A stage called as the runner calls it (its defaults and shared values under `params`, the result checked);
    each=True runs it once per fan-out key."""
    from pipeline import invoke
    from pipeline.stage import Stage
    st = Stage.from_module(module.__name__)
    return invoke.call_each(st, tables, params) if each else invoke.call(st, tables, params)


@pytest.fixture(scope="session")
def synth_raw(tmp_path_factory) -> Path:
    """The small synthetic dataset (30 trials, the first half of the default) in the published layout (seed 0)."""
    from stages.common.synth import synthesize
    out = tmp_path_factory.mktemp("synth") / "raw"
    synthesize(out, size="small", seed=0)
    return out


def copy_trials(src: Path, dst: Path, n: int | None = None) -> list[str]:
    """Copy camera_intrinsics.csv and the first n trials (all when None) of a CSV-layout raw dir; their trial ids."""
    dst.mkdir(parents=True, exist_ok=True)
    shutil.copy(src / "camera_intrinsics.csv", dst / "camera_intrinsics.csv")
    ids = []
    for sub in sorted(p for p in src.iterdir() if p.is_dir() and p.name.startswith("subject")):
        for csv in sorted(sub.glob("*_wrenches_poses.csv")):
            trial = csv.name.split("_")[0]
            (dst / sub.name).mkdir(exist_ok=True)
            for f in sub.glob(f"{trial}_*.csv"):
                shutil.copy(f, dst / sub.name / f.name)
            shutil.copytree(sub / trial, dst / sub.name / trial)
            ids.append(f"{sub.name}/{trial}")
            if n is not None and len(ids) >= n:
                return ids
    return ids


def tree_state(root: Path) -> dict[str, tuple[int, str]]:
    """{relative path: (mtime_ns, sha256)} of every file under root."""
    out = {}
    for p in sorted(root.rglob("*")):
        if p.is_file():
            out[str(p.relative_to(root))] = (p.stat().st_mtime_ns, hashlib.sha256(p.read_bytes()).hexdigest())
    return out


def artifact_hashes(root: Path) -> dict[str, str]:
    return {k: v[1] for k, v in tree_state(root).items() if k.endswith(".parquet")}


@pytest.fixture(scope="session")
def paper_actions(tmp_path_factory):
    """The `actions` table the pipeline builds from the paper's 407 schema points (baselines, then its 11 medoids)."""
    from pipeline import catalog
    from pipeline.runner import RunConfig, Runner
    root = tmp_path_factory.mktemp("paper_library")
    cfg = RunConfig(data=root / "data", raw=root / "no-raw", reports=root / "reports", manifests=root / "man",
                    workers=1, schema_csv=REFERENCE / "action_schema_data.csv")
    Runner(cfg, log=lambda *a: None).run(["actions"])
    return catalog.load("actions", cfg.data)
