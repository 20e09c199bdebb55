"""The inputs no stage makes, as the stage package declares them (its SOURCES table): from that one table come the
run's source datasets (runner.run_catalog), the locations RunConfig takes as keywords, the CLI's flags and what
`acqlib init` puts in a new workspace. Adding an external input is adding a row there; nothing here changes.

A row's keys:
    kind        "directory": a folder read through a reader module ("reader"; datasets.DirectorySource);
                "csv": a CSV of required "columns", read as text (datasets.CsvTable);
                "files": a folder of files as one table, "pattern", "key" and "column" (datasets.FileTable);
                "import": a CSV turned into a table by "convert" ("module:function"; datasets.CsvImport)
    location    a path template, "{data}/..." or "{workspace}/...", used when the run does not name the source
    shipped     "module:function" -> the file used where the template cannot apply (no workspace) or there is none
    stands_for  (imports) the stage output it replaces when given; not given, it is not part of the run
    init        what `acqlib init` makes at the location: "mkdir" a folder, "copy" the shipped file
    when_empty  "module:function"(path, log, progress): fills a directory left at its default location and empty
                (the synthetic default dataset)
    flag, metavar, help     the CLI option (its destination is the source's name)
    what, missing, comment  how messages name it, what to do when it is missing, a CSV's comment character
"""
from __future__ import annotations

import shutil
from pathlib import Path

from pipeline import datasets, fs, graph


class SourceError(ValueError):
    """A location given for a source the stage package does not declare."""


def declarations() -> dict:
    return dict(graph.declared("SOURCES", {}))


def check_names(given: dict) -> None:
    """Refuse a location keyword that names no declared source."""
    decl = declarations()
    for name in given:
        if name not in decl:
            import difflib
            near = difflib.get_close_matches(name, decl, n=2, cutoff=0.6)
            raise SourceError(f"no source {name!r}{'; did you mean ' + ' or '.join(near) + '?' if near else ''} "
                              f"(declared: {', '.join(decl)})")


def location(name: str, given: dict, data: Path, ws: Path | None) -> Path | None:
    """Where the source is read from: as given, else its template (a {workspace} one only in a workspace), else the
    shipped file, else None (an optional source left out, or an import not asked for)."""
    d = declarations()[name]
    if given.get(name) is not None:
        return fs.path(given[name])
    pattern = d.get("location")
    if pattern and ("{workspace}" not in pattern or ws is not None):
        return fs.path(pattern.format(data=data, workspace=ws))
    if d.get("shipped"):
        return Path(graph.resolve(d["shipped"])())
    return None


def dataset(name: str, path: Path | None):
    """The dataset of a declared source at `path`."""
    d = declarations()[name]
    kind, what = d["kind"], d.get("what", name)
    if kind == "directory":
        return datasets.DirectorySource(path, d["reader"], name=name)
    if kind == "csv":
        return datasets.CsvTable(path, d["columns"], what=what, missing=d.get("missing", ""))
    if kind == "files":
        return datasets.FileTable(path, d.get("pattern", "*"), key=d.get("key", "key"), column=d.get("column", "data"))
    if kind == "import":
        return datasets.CsvImport(path, d["convert"], name=d.get("what", name), comment=d.get("comment"))
    raise SourceError(f"source {name!r} has unknown kind {kind!r} (directory, csv, files, import)")


def add_flags(parser) -> None:
    """One CLI option per declared source (its value lands under the source's name)."""
    for name, d in declarations().items():
        if d.get("flag"):
            parser.add_argument(d["flag"], dest=name, metavar=d.get("metavar", "PATH"), help=d.get("help"))


def given(args) -> dict:
    """{source: path} of the options a command line set."""
    return {name: fs.path(v) for name in declarations() if (v := getattr(args, name, None))}


def init(root: Path, data: Path) -> list[Path]:
    """Make each source's "init" at its default location in the new workspace `root`; the paths created (an existing
    file or folder is kept)."""
    created = []
    for name, d in declarations().items():
        if not d.get("init"):
            continue
        where = location(name, {}, data, root)
        if where is None or where.exists():
            continue
        if d["init"] == "mkdir":
            where.mkdir(parents=True)
        elif d["init"] == "copy":
            where.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(graph.resolve(d["shipped"])(), where)
        created.append(where)
    return created


def fill_empty(name: str, path: Path, log=print, progress=None) -> bool:
    """Run the source's "when_empty" on a folder that holds nothing; whether it did."""
    d = declarations()[name]
    if not d.get("when_empty") or (path.is_dir() and any(path.iterdir())):
        return False
    graph.resolve(d["when_empty"])(path, log=log, progress=progress)
    return True
