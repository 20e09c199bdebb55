"""The scale curve (issue 27): `acqlib run schema_points --workers 2` on synthetic paper-size sets at 1x, 4x and 16x
(524, 2096 and 8384 trials) on the local disk, and the 1x set on moto's S3 server on localhost; per run the wall
time, the peak RSS of the driver and of each worker process, the bytes the processes read (read()/recv() calls, from
/proc/PID/io rchar: files and sockets alike), and the time of the no-op rerun. Prints a Markdown table and writes it
and a PNG plot of the curve to --out.

    python3 benchmarks/bench_scale.py [--out /tmp/acqlib-bench/scale] [--scales 1,4,16] [--no-s3]

The 1x set is synthesised once (`acqlib synth --size paper --scene clean`, not timed). The 4x and 16x sets are the
1x trials again under other participant numbers (subject{N + 9k}_{food}: another trial to discovery, ingest and every
stage), hard-linked, so making them costs no synthesis and no disk.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import psutil

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))
PARTICIPANTS = 9   # of the paper-size set: subject1..subject9


def make_sets(out: Path, scales: list[int]) -> dict[int, Path]:
    base = out / "x1" / "raw"
    if not (base / "camera_intrinsics.csv").exists():
        subprocess.run(["nice", "-n", "10", "acqlib", "synth", str(base), "--size", "paper", "--scene", "clean"],
                       check=True, stdout=subprocess.DEVNULL)
    sets = {1: base}
    for k in scales:
        if k == 1:
            continue
        raw = out / f"x{k}" / "raw"
        if not (raw / "camera_intrinsics.csv").exists():
            shutil.rmtree(raw, ignore_errors=True)
            raw.mkdir(parents=True)
            os.link(base / "camera_intrinsics.csv", raw / "camera_intrinsics.csv")
            for copy in range(k):
                for sub in sorted(base.glob("subject*_*")):
                    n, food = re.match(r"subject(\d+)_(.+)", sub.name).groups()
                    dst = raw / f"subject{int(n) + PARTICIPANTS * copy}_{food}"
                    shutil.copytree(sub, dst, copy_function=os.link)
        sets[k] = raw
    return sets


class Sampler:
    """Peak RSS and last rchar of a process and its descendants, sampled every `every` s while it runs."""

    def __init__(self, pid: int, every: float = 0.1):
        self.root, self.every = pid, every
        self.rss: dict[int, int] = {}
        self.rchar: dict[int, int] = {}
        self.names: dict[int, str] = {}
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._loop, daemon=True)
        self._t.start()

    def _loop(self):
        while not self._stop.is_set():
            try:
                top = psutil.Process(self.root)
                procs = [top, *top.children(recursive=True)]
            except psutil.NoSuchProcess:
                procs = []
            for p in procs:
                try:
                    with p.oneshot():
                        self.rss[p.pid] = max(self.rss.get(p.pid, 0), p.memory_info().rss)
                        self.rchar[p.pid] = p.io_counters().read_chars
                        self.names.setdefault(p.pid, " ".join(p.cmdline()[:3]))
                except (psutil.NoSuchProcess, psutil.AccessDenied):
                    pass
            self._stop.wait(self.every)

    def stop(self):
        self._stop.set()
        self._t.join()


def run(cmd: list[str], env: dict) -> dict:
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    sampler = Sampler(proc.pid)
    out, _ = proc.communicate()
    wall = time.perf_counter() - t0
    sampler.stop()
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{out[-3000:]}")
    workers = [pid for pid in sampler.rss if pid != proc.pid]   # the worker processes (and multiprocessing's helper)
    return {"wall_s": wall, "driver_rss": sampler.rss.get(proc.pid, 0),
            "worker_rss": sorted((sampler.rss[p] for p in workers), reverse=True),
            "bytes_read": sum(sampler.rchar.values()), "tail": out.strip().splitlines()[-1:]}


def acqlib(raw: str, data: str, extra=()) -> list[str]:
    exe = Path(sys.executable).with_name("acqlib")
    return [str(exe) if exe.exists() else "acqlib", "run", "schema_points", "--raw", raw, "--data", data,
            "--reports", f"{data}/reports", "--manifests", f"{data}/manifests", "--workers", "2", *extra]


def measure(label: str, trials: int, raw: str, data: str, env: dict, fresh) -> dict:
    fresh()
    first = run(acqlib(raw, data), env)
    noop = min(run(acqlib(raw, data), env)["wall_s"] for _ in range(2))
    row = {"what": label, "trials": trials, **first, "noop_s": noop}
    print(json.dumps({k: v for k, v in row.items() if k != "tail"}), flush=True)
    return row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("/tmp/acqlib-bench/scale"))
    ap.add_argument("--scales", default="1,4,16")
    ap.add_argument("--no-s3", action="store_true", help="skip the 1x run on the local S3 server")
    ap.add_argument("--prepare", action="store_true", help="only make the data sets (and time nothing)")
    args = ap.parse_args()
    scales = [int(s) for s in args.scales.split(",")]
    sets = make_sets(args.out, scales)
    if args.prepare:
        return 0
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}   # bytecode cached, as users run
    rows = []
    for k in scales:
        data = args.out / f"x{k}" / "data"
        rows.append(measure(f"local {k}x", 524 * k, str(sets[k]), str(data), env,
                            lambda d=data: shutil.rmtree(d, ignore_errors=True)))
    if not args.no_s3:
        from objectstore import moto_server, upload
        with moto_server() as s3env:
            os.environ.update(s3env)
            import fsspec
            fs = fsspec.filesystem("s3")
            fs.mkdir("bench")
            upload(fs, sets[1], "bench/raw")
            rows.append(measure("S3 (moto, localhost) 1x", 524, "s3://bench/raw", "s3://bench/data", {**env, **s3env},
                                lambda: fs.rm("bench/data", recursive=True) if fs.exists("bench/data") else None))
    gib = 1024 ** 3
    lines = ["| run | trials | wall s | driver peak RSS GiB | worker peak RSS GiB (each) | bytes read GiB | no-op s |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        lines.append(f"| {r['what']} | {r['trials']} | {r['wall_s']:.1f} | {r['driver_rss'] / gib:.2f} | "
                     f"{', '.join(f'{w / gib:.2f}' for w in r['worker_rss'][:4])} | {r['bytes_read'] / gib:.2f} | "
                     f"{r['noop_s']:.2f} |")
    local = [r for r in rows if r["what"].startswith("local")]
    base = local[0]
    lines.append("")
    for r in local[1:]:
        lines.append(f"{r['what']}: {r['wall_s'] / base['wall_s']:.2f}x the 1x time for {r['trials'] // 524}x "
                     f"the trials")
    for r in rows:
        if r["what"].startswith("S3"):
            lines.append(f"{r['what']}: {r['wall_s'] / base['wall_s']:.2f}x the local 1x time")
    table = "\n".join(lines)
    print(table)
    (args.out / "scale.md").write_text(table + "\n")
    (args.out / "scale.json").write_text(json.dumps(rows, indent=1))
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    n = [r["trials"] for r in local]
    ax[0].plot(n, [r["wall_s"] for r in local], "o-", label="schema_points, 2 workers")
    ax[0].plot(n, [base["wall_s"] * t / base["trials"] for t in n], "--", color="grey", label="linear from 1x")
    ax[0].plot(n, [r["noop_s"] for r in local], "s-", label="no-op rerun")
    for r in rows:
        if r["what"].startswith("S3"):
            ax[0].plot([r["trials"]], [r["wall_s"]], "^", label="S3 (moto) 1x")
    ax[0].set(xlabel="trials", ylabel="wall time (s)", title="time")
    ax[0].legend()
    ax[1].plot(n, [r["driver_rss"] / gib for r in local], "o-", label="driver")
    ax[1].plot(n, [max(r["worker_rss"] or [0]) / gib for r in local], "o-", label="largest worker")
    ax[1].axhline(4, color="red", ls=":", label="4 GiB")
    ax[1].set(xlabel="trials", ylabel="peak RSS (GiB)", title="memory")
    ax[1].legend()
    fig.tight_layout()
    fig.savefig(args.out / "scale.png", dpi=110)
    print(f"wrote {args.out / 'scale.md'} and {args.out / 'scale.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
