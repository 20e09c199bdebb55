"""The `acqlib` command: run | status | dag | synth | list."""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from pipeline.runner import RunConfig, Runner, UsageError, parse_override


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", default=os.environ.get("ACQLIB_DATA", "data"),
                   help="artifact root (default: data/ or $ACQLIB_DATA)")
    p.add_argument("--raw", help="raw recordings directory (default: <data>/raw)")
    p.add_argument("--reports", default="reports", help="where HTML reports go (default: reports/)")
    p.add_argument("--manifests", default=str(Path("manifests") / "runs"),
                   help="where run manifests go (default: manifests/runs/)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="STAGE.PARAM=VALUE",
                   help="override a stage parameter for this run (value parsed as JSON when it can be)")
    p.add_argument("--schema-csv", help="take schema points from a CSV in the paper's format instead of extraction")
    p.add_argument("--masks", help="directory of external instance masks: subject{N}_{food}/{trial}.png label images")
    p.add_argument("--manual-exclusions", help="CSV of manual exclusions (default: manifests/manual_exclusions.csv)")


def _config(args) -> RunConfig:
    overrides: dict = {}
    for text in args.overrides:
        stage, param, value = parse_override(text)
        overrides.setdefault(stage, {})[param] = value
    cfg = RunConfig(data=Path(args.data), raw=args.raw, reports=Path(args.reports), manifests=Path(args.manifests),
                    scheduler=getattr(args, "scheduler", None), workers=getattr(args, "workers", None),
                    overrides=overrides, force=set(getattr(args, "force", []) or []),
                    schema_csv=Path(args.schema_csv) if args.schema_csv else None,
                    masks=Path(args.masks) if args.masks else None)
    if args.manual_exclusions:
        cfg.manual_exclusions = Path(args.manual_exclusions)
    return cfg


def _ensure_raw(cfg: RunConfig, explicit_raw: bool) -> None:
    """The embedded default: with no recordings in the default raw directory, synthesise the default dataset."""
    if cfg.schema_csv or explicit_raw:
        return
    if cfg.raw.is_dir() and any(cfg.raw.iterdir()):
        return
    from pipeline.synth import synthesize
    print(f"{cfg.raw} is empty: synthesising the default dataset there (acqlib synth {cfg.raw})")
    summary = synthesize(cfg.raw, progress=_synth_progress())
    print(f"  wrote {summary.get('trials', '?')} trials")


def cmd_run(args) -> int:
    cfg = _config(args)
    _ensure_raw(cfg, explicit_raw=bool(args.raw))
    runner = Runner(cfg)
    manifest = runner.run(args.targets)
    ran = manifest["executed"]
    print(f"{len(ran)} stage(s) executed{': ' + ', '.join(ran) if ran else ''}; manifest {manifest['path']}")
    return 0


def cmd_status(args) -> int:
    runner = Runner(_config(args))
    for name, reasons in runner.status(args.targets):
        print(f"{name:18s} {'up to date' if not reasons else 'stale: ' + '; '.join(reasons)}")
    return 0


def cmd_dag(args) -> int:
    runner = Runner(_config(args))
    for st in runner.stages:
        kind = f"per {st.partition_by}" if st.per_trial else "whole tables"
        print(f"{st.name}  [{kind}]")
        print(f"    in:  {', '.join(st.inputs) or '-'}")
        print(f"    out: {', '.join(st.outputs) or '-'}{' + files' if st.files else ''}")
        shown = {k: v for k, v in runner.params(st).items() if not isinstance(v, dict) or len(str(v)) < 80}
        if shown:
            print(f"    params: {', '.join(f'{k}={v!r}' for k, v in shown.items())}")
    return 0


def cmd_list(args) -> int:
    from pipeline import catalog
    for name in catalog.list(args.data):
        print(name)
    return 0


def _synth_progress():
    """A progress callback for synthesize(): one terminal line, like the stages' fan-out."""
    from pipeline.execute import Progress
    state = {}

    def step(done: int, total: int, trial_id: str) -> None:
        if "bar" not in state:
            state["bar"] = Progress("synth", total)
        state["bar"].step()
        if done == total:
            state["bar"].close()
    return step


def cmd_synth(args) -> int:
    from pipeline.synth import synthesize
    summary = synthesize(Path(args.dir), size=args.size, seed=args.seed, fmt=args.format, progress=_synth_progress())
    print(f"wrote {summary.get('trials', '?')} synthetic trials to {args.dir} ({args.format})")
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="acqlib", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("run", help="build targets (stages or artifacts) and whatever they need; only stale stages run")
    p.add_argument("targets", nargs="*")
    _common(p)
    p.add_argument("--force", action="append", default=[], metavar="STAGE", help="rerun this stage even if up to date")
    p.add_argument("--scheduler", help="address of a running dask.distributed scheduler (default: local processes)")
    p.add_argument("--workers", type=int, help="local worker processes (default: one per core; 1 = in-process)")
    p.set_defaults(func=cmd_run)
    p = sub.add_parser("status", help="say for each stage whether it is up to date and, if not, why")
    p.add_argument("targets", nargs="*")
    _common(p)
    p.set_defaults(func=cmd_status)
    p = sub.add_parser("dag", help="print the stage graph")
    _common(p)
    p.set_defaults(func=cmd_dag)
    p = sub.add_parser("list", help="name the artifacts that exist")
    _common(p)
    p.set_defaults(func=cmd_list)
    p = sub.add_parser("synth", help="write a synthetic dataset in the published layout (or as MCAP)")
    p.add_argument("dir")
    p.add_argument("--size", choices=["default", "paper"], default="default")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--format", choices=["csv", "mcap"], default="csv")
    p.set_defaults(func=cmd_synth)
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except UsageError as exc:
        print(f"acqlib: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
