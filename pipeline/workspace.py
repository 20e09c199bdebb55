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
import re
import tomllib
from pathlib import Path

MARKER = "acqlib.toml"
MARKER_TEXT = """\
# This directory is an acqlib workspace: acqlib commands run anywhere below it keep their artifacts in data/,
# their run manifests in manifests/runs/ and their reports in reports/ here (options such as --data override that).
[workspace]
format = 1

# Parameters that stick: every `acqlib run` here uses them, `--set STAGE.PARAM=VALUE` overrides one for a run, and
# `acqlib params` shows each value with where it came from. One table per stage (`acqlib dag` lists the parameters),
# and [parameters.shared] for the values several stages share:
#   [parameters.STAGE]
#   PARAM = VALUE          # a TOML value: 8, 2.0, "text", true, [1, 2]
#   [parameters.shared]
#   NAME = VALUE
[parameters]

# The run cache under the artifact root (data/.acqlib-cache): stage outputs kept by what made them, so going back to
# parameters already run restores their outputs. `acqlib gc` trims it to this size.
[cache]
max_size_mb = 2048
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


class Settings:
    """What a workspace file says beyond marking the workspace: parameters ({stage: {param: value}}, "shared" for the
    shared values), the line each was set on, and the run cache's size limit."""

    def __init__(self, path: Path | None = None, parameters: dict | None = None, lines: dict | None = None,
                 cache_max_bytes: int | None = None):
        self.path, self.parameters, self.lines = path, parameters or {}, lines or {}
        self.cache_max_bytes = cache_max_bytes

    def where(self, stage: str, param: str) -> str:
        """'acqlib.toml line 7' for a parameter the file sets."""
        line = self.lines.get((stage, param))
        return f"{self.path}{f' line {line}' if line else ''}"


_HEADER = re.compile(r"^\s*\[\s*([^\[\]]+?)\s*\]\s*(#.*)?$")
_KEY = re.compile(r"""^\s*("[^"]*"|'[^']*'|[A-Za-z0-9_.\- ]+?)\s*=""")


def _key_lines(text: str) -> dict[tuple[str, ...], int]:
    """{(table..., key...): line number} of every `key = value` line (a line scan: tomllib keeps no positions)."""
    out, table = {}, ()
    for n, line in enumerate(text.splitlines(), start=1):
        if (h := _HEADER.match(line)) and not line.lstrip().startswith("[["):
            table = tuple(part.strip().strip('"\'') for part in h.group(1).split("."))
        elif (k := _KEY.match(line)):
            out[table + tuple(part.strip().strip('"\'') for part in k.group(1).split("."))] = n
    return out


def settings(root: Path | None) -> Settings:
    """The workspace file's parameters and cache limit (empty without a workspace). A malformed file, or a
    parameters section that is not one table per stage, is a WorkspaceError naming the file and the line."""
    if root is None or not (Path(root) / MARKER).is_file():
        return Settings()
    path = Path(root) / MARKER
    text = path.read_text()
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise WorkspaceError(f"{path} is not valid TOML ({exc}); fix it") from None
    lines = _key_lines(text)
    section = doc.get("parameters", {})
    if not isinstance(section, dict):
        raise WorkspaceError(f"{path} line {lines.get(('parameters',), '?')}: parameters must be a table, "
                             f"[parameters.STAGE] with PARAM = VALUE lines")
    params, where = {}, {}
    for stage, values in section.items():
        if not isinstance(values, dict):
            raise WorkspaceError(f"{path} line {lines.get(('parameters', stage), '?')}: parameters.{stage} must be a "
                                 f"table ([parameters.{stage}] with PARAM = VALUE lines), got {values!r}")
        params[stage] = dict(values)
        for name in values:
            where[(stage, name)] = lines.get(("parameters", stage, name))
    cache = doc.get("cache", {})
    limit = cache.get("max_size_mb") if isinstance(cache, dict) else None
    if limit is not None and (isinstance(limit, bool) or not isinstance(limit, (int, float)) or limit < 0):
        raise WorkspaceError(f"{path} line {lines.get(('cache', 'max_size_mb'), '?')}: cache.max_size_mb: expected "
                             f"a number of megabytes >= 0, got {limit!r}")
    return Settings(path, params, where, None if limit is None else int(limit * 1024 ** 2))


def init(root: Path) -> list[Path]:
    """Make `root` a workspace: the marker, data/, manifests/, reports/, and what each source the stage package
    declares puts there (pipeline/sources.py: an empty folder for inputs, a copy of a shipped file). Existing files
    are never overwritten. Returns the paths created."""
    from pipeline import sources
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
    return created + sources.init(root, root / "data")
