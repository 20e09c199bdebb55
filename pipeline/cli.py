"""acqlib: human food-acquisition demonstrations -> a validated robot action library (make-style pipeline).

Commands: init | run | status | params | dag | list | show | gc, and those the stage package adds. Run inside a workspace (a directory with acqlib.toml, found upward
from the current directory, like git); `acqlib init DIR` makes one.
"""
from __future__ import annotations

import argparse
import os
import sys
import traceback
from pathlib import Path

from pipeline import fs, graph, sources, workspace
from pipeline.catalog import CatalogError
from pipeline.datasets import DatasetError
from pipeline.runner import RunConfig, Runner, UsageError, parse_override
from pipeline.stage import StageError


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version
    try:
        return version("acqlib")
    except PackageNotFoundError:
        return "unknown (not installed)"


def _path(text):
    return fs.path(text) if text else None   # a local path or an fsspec URL (s3://bucket/prefix)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--workspace", metavar="DIR",
                   help="the workspace to use (default: the nearest directory with acqlib.toml, upward from here)")
    p.add_argument("--data", metavar="DIR", default=os.environ.get("ACQLIB_DATA"),
                   help="artifact root (default: $ACQLIB_DATA, else <workspace>/data)")
    p.add_argument("--reports", metavar="DIR",
                   help="where HTML reports go (default: <workspace>/reports; with --data DIR, DIR/reports)")
    p.add_argument("--manifests", metavar="DIR",
                   help="where run manifests go (default: <workspace>/manifests/runs; with --data DIR, "
                        "DIR/manifests/runs)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="STAGE.PARAM=VALUE",
                   help="override a stage parameter for this run, over the workspace file's [parameters] (value "
                        "read as JSON when it parses, else a string; checked against the parameter's type and range "
                        "before anything runs)")
    sources.add_flags(p)   # one option per input the stage package declares (its SOURCES)


def _overrides(args) -> dict:
    """{stage: {param: value}} from the --set options."""
    overrides: dict = {}
    for text in args.overrides:
        stage, param, value = parse_override(text)
        overrides.setdefault(stage, {})[param] = value
    return overrides


def _workers(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number of worker processes, got {text!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"expected at least 1 worker process (1 runs in this process), got {n}")
    return n


def _config(args) -> RunConfig:
    overrides = _overrides(args)
    return RunConfig(data=_path(args.data), reports=_path(args.reports),
                     manifests=_path(args.manifests), workspace=_path(args.workspace),
                     scheduler=getattr(args, "scheduler", None), workers=getattr(args, "workers", None),
                     overrides=overrides, force=set(getattr(args, "force", []) or []),
                     use_cache=getattr(args, "use_cache", True), **sources.given(args))


def _fill_empty_sources(runner: Runner, args) -> None:
    """The embedded default: a source the plan reads, left at its default location and empty, is filled by its
    declared "when_empty" (the synthetic default dataset)."""
    read = {i for s in runner.plan(args.targets) for i in s.inputs}
    for name in sorted(read & set(runner.catalog.sources)):
        if name not in runner.cfg.given and runner.cfg.sources.get(name) is not None:
            sources.fill_empty(name, fs.path(runner.cfg.sources[name]), progress=_progress)


def cmd_run(args) -> int:
    cfg = _config(args)
    # checks every --set and the workspace file's parameters, and plan() the targets, first: a typo must not
    # synthesise or write
    runner = Runner(cfg, verbose=args.verbose)
    runner.plan(args.targets)
    if args.dry_run:
        return _dry_run(runner, args.targets)
    _fill_empty_sources(runner, args)
    manifest = runner.run(args.targets)
    ran, restored = manifest["executed"], manifest.get("restored", [])
    stages_ran = [s for s in ran if s in runner.by_name]   # (an import such as --schema-csv is read every run)
    if not stages_ran and not restored and not args.verbose:   # a no-op run: one line
        print(f"nothing to do: all {manifest['planned']} stage(s) up to date (-v lists them); "
              f"manifest {manifest['path']}")
        return 0
    line = (manifest.get("exclusion_summary") or {}).get("line")
    if line:
        print(line)
    print(f"{len(ran)} stage(s) executed{': ' + ', '.join(ran) if ran else ''}"
          f"{f'; {len(restored)} restored from the run cache' if restored else ''}; manifest {manifest['path']}")
    return 0


def _dry_run(runner: Runner, targets) -> int:
    """What `acqlib run` would do and why, changing nothing (the lock, artifacts and cache are only read)."""
    runner.preflight(targets)
    status = runner.status(targets)
    n_run = n_restore = 0
    for name, reasons in status:
        if not reasons:
            continue
        stage = runner.by_name[name]
        direct = runner.stale_reasons(stage)
        hit = runner.cached(stage) if direct else None
        if hit:
            n_restore += 1
            what = "would restore from the run cache"
        else:
            n_run += 1
            what = "would run"
        print(f"{name:18s} {what} ({'; '.join(reasons)})")
    up = len(status) - n_run - n_restore
    print(f"dry run: {n_run} stage(s) would run, {n_restore} would be restored from the run cache, {up} up to date; "
          f"nothing was changed")
    return 0


_COMMAND: list[str] = []


def cmd_init(args) -> int:
    root = Path(args.dir)
    existing = workspace.find(root) if root.exists() else None
    created = workspace.init(root)
    if existing and existing != root.resolve():
        print(f"note: {root} is inside the workspace {existing}; commands run below {root} now use {root}")
    inputs = [str(p) for p in created if p.is_dir() and p.is_relative_to(root / "data") and p != root / "data"]
    print(f"{root} is an acqlib workspace ({len(created)} path(s) created)"
          f"{'; put your inputs in ' + ', '.join(inputs) + ' (or leave it empty for the default)' if inputs else ''}"
          f"; run `acqlib run` there")
    return 0


def cmd_status(args) -> int:
    runner = Runner(_config(args))
    status = runner.status(args.targets)
    stale = [(n, r) for n, r in status if r]
    for name, reasons in (status if args.verbose else stale):
        print(f"{name:18s} {'up to date' if not reasons else 'stale: ' + '; '.join(reasons)}")
    print(f"{len(stale)} of {len(status)} stage(s) stale{'; `acqlib run` builds them' if stale else ''}"
          f"{'' if args.verbose or not len(status) - len(stale) else ' (-v lists the up-to-date ones too)'}")
    return 0


def _value(v) -> str:
    text = repr(v)
    return text if len(text) <= 60 else text[:57] + "..."


def cmd_params(args) -> int:
    """Each parameter's effective value and where it came from: default, the workspace file (and line), --set."""
    runner = Runner(_config(args))
    stages = runner.plan(args.targets) if args.targets else list(runner.all_stages.values())
    shared_seen = {}
    for st in stages:
        if st.name not in runner.by_name:
            continue
        values, sources = runner.params(st), runner.param_sources(st)
        for name in st.params:
            if args.changed and sources[name] == "default":
                continue
            print(f"{st.name}.{name} = {_value(values[name])}  ({sources[name]})")
        for name in st.shared:
            shared_seen.setdefault(name, (values[name], sources[name]))
    for name, (value, source) in shared_seen.items():
        if args.changed and source == "default":
            continue
        print(f"shared.{name} = {_value(value)}  ({source})")
    path = runner.cfg.settings.path
    print(f"sources: default < {path or 'no workspace file'} [parameters] < --set")
    return 0


def cmd_dag(args) -> int:
    from pipeline import describe
    cfg_args = _config(args) if _inside_or_explicit(args) else None
    overrides = _overrides(args)
    if cfg_args is not None:
        runner = Runner(cfg_args)   # --set checked exactly as `acqlib run` checks it
        stages = list(runner.all_stages.values())
        values = {st.name: runner.params(st) for st in stages}
    else:
        stages = graph.load_stages()
        from pipeline.values import check_values
        check_values(overrides, {st.name: st for st in stages}, graph.shared_declarations())
        values = {st.name: {**st.full_params(), **{s: overrides.get("shared", {})[s] for s in st.shared
                                                     if s in overrides.get("shared", {})},
                            **overrides.get(st.name, {})} for st in stages}
    if args.dot:
        print(describe.dot(stages), end="")
        return 0
    docs = describe.param_docs(stages)
    for st in stages:
        kind = f"per {st.fan_out_by}" if st.fans_out else "whole tables"
        print(f"{st.name}  [{kind}{'; on demand: acqlib run ' + st.name if st.on_demand else ''}]")
        print(f"    in:  {', '.join(i + (' (optional)' if i in st.optional_inputs else '') for i in st.inputs) or '-'}")
        print(f"    out: {', '.join(st.outputs) or '-'}{' + files' if st.files else ''}")
        for name in st.params:
            print(f"    {name} = {_value(values[st.name][name])}  {docs.get((st.name, name), '')}".rstrip())
        if st.shared:
            print(f"    shared: {', '.join(st.shared)}")
    print("shared values (--set shared.NAME=VALUE changes them for every stage that uses them):")
    for name, decl in graph.shared_declarations().items():
        users = [st.name for st in stages if name in st.shared]
        value = next((values[u][name] for u in users), decl["default"])
        print(f"  {name} = {_value(value)}  {decl.get('doc', '')}  [{', '.join(users) or 'no stage'}]")
    return 0


def _inside_or_explicit(args) -> bool:
    """Whether a workspace (or --workspace) is there to read the parameters file from."""
    return bool(getattr(args, "workspace", None)) or workspace.find() is not None


def _root(args) -> Path | None:
    if args.data:
        return fs.path(args.data)
    if args.workspace:
        return Path(args.workspace) / "data"
    ws = workspace.find()
    if ws is None:
        raise workspace.WorkspaceError(
            f"{Path.cwd()} is not inside an acqlib workspace (no {workspace.MARKER} here or above): run it inside one, "
            f"or pass --data DIR (or --workspace DIR, or set ACQLIB_DATA)")
    return ws / "data"


def cmd_list(args) -> int:
    from pipeline import catalog
    for name in catalog.list(_root(args)):
        print(name)
    return 0


def cmd_show(args) -> int:
    """An artifact as a table: its rows (--head N, --where COL=VALUE), with its size."""
    import pandas as pd
    from pipeline import catalog
    df = catalog.load(args.name, _root(args))
    total = len(df)
    for cond in args.where:
        if "=" not in cond:
            raise UsageError(f"--where expects COLUMN=VALUE, got {cond!r}")
        col, value = cond.split("=", 1)
        if col not in df.columns:
            from pipeline.values import suggest as _suggest
            raise UsageError(f"--where: {args.name} has no column {col!r}{_suggest(col, map(str, df.columns))}")
        df = df[df[col].astype(str) == value]
    shown = df.head(args.head) if args.head else df
    cols = [c for c in shown.columns if not shown[c].map(lambda v: isinstance(v, (bytes, list))).any()] \
        if len(shown) else list(shown.columns)
    hidden = [c for c in shown.columns if c not in cols]
    with pd.option_context("display.max_columns", None, "display.width", 200, "display.max_colwidth", 60):
        print(shown[cols].to_string(index=False) if len(shown) else "(no rows)")
    print(f"{len(shown)} of {len(df)} row(s) shown{f' (of {total} before --where)' if args.where else ''}"
          f"{f'; not shown (bytes or lists): {chr(44).join(hidden)}' if hidden else ''}")
    return 0


def cmd_gc(args) -> int:
    """Trim the run cache to its size limit (or --max-size-mb); --all empties it."""
    from pipeline import cache as run_cache
    root = _root(args)
    settings = workspace.settings(workspace.find(root))
    limit = 0 if args.all else (int(args.max_size_mb * 1024 ** 2) if args.max_size_mb is not None
                                else settings.cache_max_bytes)
    rc = run_cache.RunCache(root, settings.cache_max_bytes or run_cache.DEFAULT_MAX_BYTES)
    out = rc.gc(limit)
    print(f"run cache {rc.root}: {out['removed_runs']} run(s) removed, {out['freed_bytes'] / 1e6:.1f} MB freed, "
          f"{out['bytes'] / 1e6:.1f} MB kept (limit {(rc.max_bytes if limit is None else limit) / 1e6:.0f} MB)")
    return 0


def _progress(label: str, total: int):
    """A progress line (done/total, rate, ETA) for the stage package's own commands and fillers."""
    from pipeline.execute import Progress
    return Progress(label, total)


def build_parser() -> argparse.ArgumentParser:
    debug = argparse.ArgumentParser(add_help=False)
    debug.add_argument("--debug", action="store_true", help="show the full traceback when something fails")
    parser = argparse.ArgumentParser(prog="acqlib", description=__doc__, parents=[debug],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"acqlib {_version()}", help="print the version")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    p = sub.add_parser("init", parents=[debug], help="make DIR an acqlib workspace (acqlib.toml, data/, manifests/, "
                                                     "reports/); existing files are kept")
    p.add_argument("dir", metavar="DIR", help="the directory to make a workspace (created if missing)")
    p.set_defaults(func=cmd_init)
    p = sub.add_parser("run", parents=[debug],
                       help="build targets (stages or artifacts) and whatever they need; only stale stages run")
    p.add_argument("targets", nargs="*", metavar="TARGET",
                   help="stage or artifact names (default: everything); `acqlib dag` lists them")
    _common(p)
    p.add_argument("--force", action="append", default=[], metavar="STAGE", help="rerun this stage even if up to date")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="address of a running dask.distributed scheduler (default: local processes)")
    p.add_argument("--workers", type=_workers, metavar="N",
                   help="local worker processes, at least 1 (default: one per core; 1 = in-process)")
    p.add_argument("--dry-run", action="store_true",
                   help="say what would run (or be restored from the run cache) and why; change nothing")
    p.add_argument("--no-cache", dest="use_cache", action="store_false",
                   help="compute every stale stage, without restoring outputs from the run cache")
    p.add_argument("-v", "--verbose", action="store_true", help="also list the stages that are up to date")
    p.set_defaults(func=cmd_run)
    p = sub.add_parser("status", parents=[debug], help="list the stages that are stale and why, and count them")
    p.add_argument("targets", nargs="*", metavar="TARGET", help="stage or artifact names (default: everything)")
    _common(p)
    p.add_argument("-v", "--verbose", action="store_true", help="also list the stages that are up to date")
    p.set_defaults(func=cmd_status)
    p = sub.add_parser("params", parents=[debug],
                       help="each parameter's value as a run would use it, and where it came from (default, the "
                            "workspace file and line, or --set)")
    p.add_argument("targets", nargs="*", metavar="TARGET", help="only the stages these targets need")
    _common(p)
    p.add_argument("--changed", action="store_true", help="only the values that differ from the defaults")
    p.set_defaults(func=cmd_params)
    p = sub.add_parser("dag", parents=[debug], help="print the stage graph with each parameter and a line on it")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="STAGE.PARAM=VALUE",
                   help="show the parameters as this override would set them (checked as `acqlib run` checks it)")
    p.add_argument("--workspace", metavar="DIR", help="the workspace whose [parameters] to show")
    p.add_argument("--dot", action="store_true", help="write the graph in Graphviz dot (acqlib dag --dot | dot -Tsvg)")
    p.set_defaults(func=cmd_dag, data=None, reports=None, manifests=None, **dict.fromkeys(sources.declarations()))
    p = sub.add_parser("list", parents=[debug], help="name the artifacts that exist")
    p.add_argument("--workspace", metavar="DIR", help="the workspace (default: found upward from here)")
    p.add_argument("--data", metavar="DIR", default=os.environ.get("ACQLIB_DATA"),
                   help="artifact root (default: $ACQLIB_DATA, else <workspace>/data)")
    p.set_defaults(func=cmd_list)
    p = sub.add_parser("show", parents=[debug], help="print an artifact as a table (e.g. acqlib show exclusions)")
    p.add_argument("name", metavar="NAME", help="an artifact name (`acqlib list` names them), e.g. exclusions")
    p.add_argument("--head", type=int, metavar="N", help="only the first N rows")
    p.add_argument("--where", action="append", default=[], metavar="COL=VALUE",
                   help="only rows whose column COL reads VALUE (repeatable: all must hold)")
    p.add_argument("--workspace", metavar="DIR", help="the workspace (default: found upward from here)")
    p.add_argument("--data", metavar="DIR", default=os.environ.get("ACQLIB_DATA"),
                   help="artifact root (default: $ACQLIB_DATA, else <workspace>/data)")
    p.set_defaults(func=cmd_show)
    p = sub.add_parser("gc", parents=[debug],
                       help="trim the run cache (DATA/.acqlib-cache) to its limit, least recently used first")
    p.add_argument("--max-size-mb", type=float, metavar="MB",
                   help="the size to trim to (default: the workspace file's [cache] max_size_mb, else 2048)")
    p.add_argument("--all", action="store_true", help="empty the run cache")
    p.add_argument("--workspace", metavar="DIR", help="the workspace (default: found upward from here)")
    p.add_argument("--data", metavar="DIR", default=os.environ.get("ACQLIB_DATA"),
                   help="artifact root (default: $ACQLIB_DATA, else <workspace>/data)")
    p.set_defaults(func=cmd_gc)
    for name, decl in graph.declared("COMMANDS", {}).items():   # the stage package's own commands
        p = sub.add_parser(name, parents=[debug], help=decl.get("help"))
        for flags, kwargs in decl.get("arguments", []):
            p.add_argument(*flags, **kwargs)
        p.set_defaults(func=lambda args, ref=decl["run"]: graph.resolve(ref)(args, progress=_progress))
    return parser


def main(argv=None) -> int:
    _COMMAND[:] = ["acqlib", *(sys.argv[1:] if argv is None else argv)]
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (UsageError, DatasetError, workspace.WorkspaceError, CatalogError) as exc:
        _fail(args, exc, f"acqlib: {exc}")
        return 2
    except StageError as exc:
        where = f" (manifest {exc.manifest})" if getattr(exc, "manifest", None) else ""
        _fail(args, exc, f"acqlib: {exc}{where}; rerun with --debug for the traceback")
        return 1
    except KeyboardInterrupt:
        import shlex
        again = shlex.join(_COMMAND) if _COMMAND else "the same command"
        print(f"acqlib: interrupted; finished stages and finished tasks are kept: `{again}` resumes where this "
              f"stopped", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - one line for the user, the traceback with --debug
        _fail(args, exc, f"acqlib: {type(exc).__name__}: {exc}; rerun with --debug for the traceback")
        return 1


def _fail(args, exc: BaseException, line: str) -> None:
    if getattr(args, "debug", False):
        traceback.print_exception(exc.__cause__ or exc)
    print(" ".join(line.split()), file=sys.stderr)  # one line, whatever the error text holds
    for detail in getattr(exc, "details", [])[:10]:   # then what was found instead, a line each
        print(f"  {' '.join(str(detail).split())}", file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())
