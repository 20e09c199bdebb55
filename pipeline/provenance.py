"""What environment made the artifacts: recorded in every run manifest.

Versions come from the installed distributions' metadata (importlib.metadata), so recording them imports none of the
libraries. The git commit (with a dirty flag) is the project checkout's, when acqlib runs from one.
"""
from __future__ import annotations

import platform
import subprocess
import sys
from functools import lru_cache
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path



@lru_cache(maxsize=None)   # read once per process: every stage's code hash asks for the same few
def dist_version(name: str) -> str | None:
    try:
        return version(name)
    except PackageNotFoundError:
        return None


@lru_cache(maxsize=1)
def git_state() -> dict | None:
    """{"commit", "dirty"} of the checkout acqlib's code is in, or None when it is not one (an installed copy)."""
    here = Path(__file__).resolve().parent.parent
    if not (here / ".git").exists():
        return None
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=10)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=here,
                               capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    if commit.returncode != 0:
        return None
    return {"commit": commit.stdout.strip(), "dirty": bool(dirty.stdout.strip())}


def environment() -> dict:
    return {
        "acqlib": dist_version("acqlib"),
        "git": git_state(),
        "python": sys.version.split()[0],
        "implementation": platform.python_implementation(),
        "platform": platform.platform(),
        "machine": platform.machine(),
        # the libraries whose versions decide the numbers, as the stage package declares them
        "libraries": {name: dist_version(name) for name in _declared_libraries()},
    }


def _declared_libraries() -> tuple[str, ...]:
    from pipeline import graph
    return tuple(graph.declared("LIBRARIES", ()))
