"""Byte-identical artifacts across a code change, and the fixed costs a user feels, in one run.

    python3 benchmarks/bench_identical.py --before REF [--raw DIR] [--workers 1,2] [--targets T ...] [--schema-csv F]

Checks out REF (a git commit, branch or tag) into a temporary worktree, runs the same targets on the same recordings
with REF's code and with this checkout's code (1 and 2 workers by default), and compares the sha256 of every artifact
and report file (the lock file and manifests, which record code hashes and times, excepted). Then it times, for this
checkout, a no-op `acqlib run` and a notebook's `catalog.load("exclusions")`. Without --raw it synthesises the default
dataset once (with this checkout's generator) and uses it for both sides. --schema-csv FILE runs both sides on the
regression entry point (schema points from the paper-format CSV), e.g. with --targets coverage.
"""
from __future__ import annotations

import argparse
import hashlib
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run(code: Path, raw: Path, out: Path, workers: int, targets: list[str], extra: list[str]) -> float:
    env = {**os.environ, "PYTHONPATH": str(code)}
    cmd = [sys.executable, "-m", "pipeline.cli", "run", *targets, "--raw", str(raw), "--data", str(out / "data"),
           "--reports", str(out / "reports"), "--manifests", str(out / "man"), "--workers", str(workers), *extra]
    t0 = time.perf_counter()
    subprocess.run(cmd, cwd=code, env=env, check=True, capture_output=True)
    return time.perf_counter() - t0


def hashes(out: Path) -> dict[str, str]:
    # the artifacts: not the lock, not the run cache (its keys are hashes of the code, which differs by design)
    files = [p for d in ("data", "reports") for p in (out / d).rglob("*")
             if p.is_file() and p.name != "acqlib.lock.json" and not p.name.startswith(".")
             and ".acqlib-cache" not in p.relative_to(out).parts]
    return {str(p.relative_to(out)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(files)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", required=True, help="git ref of the code to compare against")
    ap.add_argument("--raw", help="recordings to run on (default: the synthetic default dataset)")
    ap.add_argument("--workers", default="1,2", help="comma-separated worker counts (default 1,2)")
    ap.add_argument("--targets", nargs="*", default=[], help="targets (default: everything)")
    ap.add_argument("--set", dest="extra", action="append", default=["shared.sim_trials=1"],
                    help="--set overrides for both sides (default shared.sim_trials=1, to keep it short)")
    ap.add_argument("--before-set", dest="before_extra", action="append", default=None,
                    help="--set overrides for the before side instead (a parameter renamed since REF: "
                         "--before-set rollouts.trials=1 for code before sim_trials was shared)")
    ap.add_argument("--schema-csv", help="both sides take schema points from this paper-format CSV")
    args = ap.parse_args()
    extra = [x for s in args.extra for x in ("--set", s)]
    before_extra = list(extra) if args.before_extra is None else [x for s in args.before_extra for x in ("--set", s)]
    if args.schema_csv:
        extra += ["--schema-csv", str(Path(args.schema_csv).resolve())]
        before_extra += ["--schema-csv", str(Path(args.schema_csv).resolve())]
    with tempfile.TemporaryDirectory(prefix="acqlib-identical-") as tmp:
        tmp = Path(tmp)
        before = tmp / "before-code"
        subprocess.run(["git", "worktree", "add", "--detach", str(before), args.before], cwd=ROOT, check=True,
                       capture_output=True)
        try:
            raw = Path(args.raw) if args.raw else tmp / "raw"
            if not args.raw:
                subprocess.run([sys.executable, "-m", "pipeline.cli", "synth", str(raw)], cwd=ROOT, check=True,
                               capture_output=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
            all_same = True
            for w in map(int, args.workers.split(",")):
                sides = {}
                for name, code in (("before", before), ("after", ROOT)):
                    out = tmp / f"{name}-{w}"
                    wall = run(code, raw, out, w, args.targets, before_extra if name == "before" else extra)
                    sides[name] = (hashes(out), wall)
                (hb, wb), (ha, wa) = sides["before"], sides["after"]
                differ = sorted(k for k in hb.keys() | ha.keys() if hb.get(k) != ha.get(k))
                all_same &= not differ
                print(f"{w} worker(s): {len(ha)} files; {'identical' if not differ else f'{len(differ)} differ'} "
                      f"(run {wb:.1f} s before, {wa:.1f} s after)")
                for k in differ[:60]:
                    print(f"    differs: {k}")
            out = tmp / f"after-{args.workers.split(',')[-1]}"
            noop = min(run(ROOT, raw, out, 1, args.targets, extra) for _ in range(3))
            code = f"from pipeline import catalog; catalog.load('exclusions', {str(out / 'data')!r})"
            loads = []
            for _ in range(3):
                t0 = time.perf_counter()
                subprocess.run([sys.executable, "-c", code], check=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
                loads.append(time.perf_counter() - t0)
            print(f"no-op acqlib run (best of 3): {noop:.2f} s; catalog.load('exclusions') in a new process: "
                  f"{min(loads):.2f} s")
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(before)], cwd=ROOT, capture_output=True)
    return 0 if all_same else 1


if __name__ == "__main__":
    sys.exit(main())
