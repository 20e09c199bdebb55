"""The run manifest: what a run read (locations, parameters, the environment), what each stage did (ran, restored,
up to date, failed, with its reasons, hashes and row counts) and how the run ended; one JSON file per run."""
from __future__ import annotations

import json
import os
from datetime import datetime, timezone

from pipeline import fs, provenance, store


def start(cfg, targets: list[str] | None) -> dict:
    """A new run's manifest: when, where, with which parameters and environment; its stages appended as they go."""
    return {"started": datetime.now(timezone.utc).isoformat(), **cfg.where(), "targets": targets or [],
            "overrides": cfg.overrides,
            "parameters": {"file": str(cfg.settings.path) if cfg.settings.path else None,
                           "values": cfg.settings.parameters},
            "forced": sorted(cfg.force), "environment": provenance.environment(), "stages": []}


def finish(manifest: dict, planned: set[str], failed: bool, completed: bool, summary) -> dict:
    """The run's end: which stages ran or were restored, how many were planned, its status, the exclusion summary."""
    manifest["finished"] = datetime.now(timezone.utc).isoformat()
    manifest["executed"] = [s["stage"] for s in manifest["stages"] if s.get("ran")]
    manifest["restored"] = [s["stage"] for s in manifest["stages"] if s.get("restored")]
    manifest["planned"] = sum(1 for s in manifest["stages"] if s.get("stage") in planned)
    manifest["status"] = "failed" if failed else "ok" if completed else "interrupted"
    manifest["exclusion_summary"] = summary
    return manifest


def write(folder, manifest: dict):
    """The manifest written atomically as run-<started>-<pid>.json in `folder`; its path (also under "path")."""
    folder = fs.path(folder)
    if not fs.is_remote(folder):   # an object store has no folders to make
        folder.mkdir(parents=True, exist_ok=True)
    started = datetime.fromisoformat(manifest["started"])
    path = folder / f"run-{started.strftime('%Y%m%dT%H%M%S%fZ')}-{os.getpid()}.json"
    store.write_atomic(path, json.dumps(manifest, indent=1, default=str).encode())
    manifest["path"] = str(path)
    return path
