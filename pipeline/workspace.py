"""The workspace: the directory that holds a run's data/, manifests/ and reports/, found the way git finds .git.

A workspace is any directory with an `acqlib.toml` file in it (the repository is one; `acqlib init DIR` makes a new
one). Commands look for the nearest one upward from the current directory, so `acqlib run` behaves the same from any
folder inside it, and never scatters data/, manifests/ or reports/ into whatever directory it was typed in.

    <root>/acqlib.toml                       the marker
    <root>/data/                             artifacts (raw recordings in data/raw)
    <root>/manifests/manual_exclusions.csv   trials excluded by hand (init copies the paper's two)
    <root>/manifests/runs/                   one JSON manifest per run
    <root>/reports/                          HTML reports
"""
from __future__ import annotations

import os
import shutil
import tomllib
from pathlib import Path

MARKER = "acqlib.toml"
MARKER_TEXT = """\
# This directory is an acqlib workspace: acqlib commands run anywhere below it keep their artifacts in data/,
# their run manifests in manifests/runs/ and their reports in reports/ here (options such as --data override that).
[workspace]
format = 1
"""


class WorkspaceError(Exception):
    """No workspace where one is needed, or a broken one."""


def find(start: Path | None = None) -> Path | None:
    """The nearest directory at or above `start` (default: the current directory) holding the marker, else None."""
    here = Path(start or os.getcwd()).resolve()
    for d in (here, *here.parents):
        if (d / MARKER).is_file():
            return d
    return None


def require(start: Path | None = None, what: str = "this command") -> Path:
    root = find(start)
    if root is None:
        here = Path(start or os.getcwd()).resolve()
        raise WorkspaceError(
            f"{here} is not inside an acqlib workspace (no {MARKER} here or above), so {what} has nowhere to write; "
            f"run `acqlib init DIR` and work inside DIR, or pass --data, --reports and --manifests explicitly")
    try:
        tomllib.loads((root / MARKER).read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise WorkspaceError(f"{root / MARKER} is not valid TOML ({exc}); fix or delete it") from None
    return root


def init(root: Path) -> list[Path]:
    """Make `root` a workspace: the marker, data/, manifests/ with the paper's manual exclusion list, reports/.
    Existing files are never overwritten. Returns the paths created."""
    from pipeline import graph
    root = Path(root)
    created = []
    root.mkdir(parents=True, exist_ok=True)
    for sub in ("data", "manifests", "reports"):
        if not (root / sub).exists():
            (root / sub).mkdir()
            created.append(root / sub)
    marker = root / MARKER
    if not marker.exists():
        marker.write_text(MARKER_TEXT)
        created.append(marker)
    manual = root / "manifests" / "manual_exclusions.csv"
    if not manual.exists():
        shutil.copyfile(graph.hook("manual_exclusions")(), manual)  # the paper's list, shipped with its data
        created.append(manual)
    return created
