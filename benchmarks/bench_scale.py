"""The scale curve (issue 27): `acqlib run schema_points --workers 2` on synthetic paper-size sets at 1x, 4x and 16x
(524, 2096 and 8384 trials) on the local disk, and the 1x set on moto's S3 server on localhost; per run the wall
time, the peak RSS of the driver and of each worker process, the bytes the processes read (read()/recv() calls, from
/proc/PID/io rchar: files and sockets alike), and the time of the no-op rerun. Prints a Markdown table and writes it
and a PNG plot of the curve to --out.

    python3 benchmarks/bench_scale.py [--out /tmp/acqlib-bench/scale] [--scales 1,4,16] [--no-s3]
    python3 benchmarks/bench_scale.py --noop 16 [--repeat 5]   # only the no-op rerun on an existing data root
    python3 benchmarks/bench_scale.py --s3-only                # only the 1x set local and on S3, with the CPU
                                                               # time of each process and the S3 requests made
    python3 benchmarks/bench_scale.py --s3-only --floor        # then the S3 run's raw GETs again, alone: the part
                                                               # of its cost no change to acqlib's artifacts removes
    python3 benchmarks/bench_scale.py --s3-only --before-ref REF --pairs 2
                                     # REF's code and this checkout's in turn (local, then S3, each), twice; a table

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

    def __init__(self, pid: int, every: float = 0.1, extra=()):
        self.root, self.every, self.extra = pid, every, list(extra)
        self.rss: dict[int, int] = {}
        self.rchar: dict[int, int] = {}
        self.cpu: dict[int, float] = {}   # user + system seconds, as last sampled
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
            for pid in self.extra:
                try:
                    procs.append(psutil.Process(pid))
                except psutil.NoSuchProcess:
                    pass
            for p in procs:
                try:
                    with p.oneshot():
                        self.rss[p.pid] = max(self.rss.get(p.pid, 0), p.memory_info().rss)
                        self.rchar[p.pid] = p.io_counters().read_chars
                        t = p.cpu_times()
                        self.cpu[p.pid] = t.user + t.system
                        self.names.setdefault(p.pid, " ".join(p.cmdline()[:3]))
                except (psutil.NoSuchProcess, psutil.AccessDenied):
                    pass
            self._stop.wait(self.every)

    def stop(self):
        self._stop.set()
        self._t.join()


def run(cmd: list[str], env: dict, server: int | None = None) -> dict:
    """One run: wall time, peak RSS of the driver and its workers, bytes read, and the CPU seconds of the driver,
    of the workers together and (server: its pid) of the S3 server during the run."""
    before = _cpu(server)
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
            "bytes_read": sum(sampler.rchar.values()), "tail": out.strip().splitlines()[-1:],
            "driver_cpu_s": sampler.cpu.get(proc.pid, 0.0), "workers_cpu_s": sum(sampler.cpu.get(p, 0.0) for p in workers),
            **({"server_cpu_s": _cpu(server) - before} if server else {})}


def _cpu(pid: int | None) -> float:
    if not pid:
        return 0.0
    t = psutil.Process(pid).cpu_times()
    return t.user + t.system


def requests(log: Path, start: int) -> dict:
    """The S3 requests the server logged from byte `start` of its log on: {method: count}, and by kind of key."""
    by_method: dict[str, int] = {}
    by_kind: dict[str, int] = {}
    with open(log, "rb") as f:
        f.seek(start)
        for line in f.read().decode(errors="replace").splitlines():
            m = re.search(r'"([A-Z]+) (\S+) HTTP/', line)
            if not m:
                continue
            method, target = m.groups()
            by_method[method] = by_method.get(method, 0) + 1
            key = target.split("?")[0]
            kind = ("list" if "list-type" in target or key.rstrip("/").count("/") <= 1 else
                    "raw" if "/raw/" in key else "lock" if "lock" in key else "manifest" if "/manifests/" in key
                    else "part" if "/part-" in key else "index" if key.endswith("_parts.json") else
                    "cache" if "/.acqlib-cache/" in key else "other")
            by_kind[f"{method} {kind}"] = by_kind.get(f"{method} {kind}", 0) + 1
    return {"by_method": dict(sorted(by_method.items())), "by_kind": dict(sorted(by_kind.items())),
            "total": sum(by_method.values())}


FETCH = """
import json, os, sys
import fsspec
from pipeline.fs import cat
filesystem = fsspec.filesystem("s3")
keys = open(sys.argv[1]).read().split()
t0 = os.times()
for key in keys:
    cat(filesystem, key)   # one plain GET, no HEAD: the call the raw reader fetches a file whole with
t1 = os.times()
print(json.dumps({"cpu_s": (t1.user + t1.system) - (t0.user + t0.system), "gets": len(keys)}))
"""


def raw_floor(log: Path, start: int, env: dict, server: int, tmp: Path) -> dict:
    """The raw GETs an S3 run made (the server's log from byte `start` on), made again alone, split between two
    processes as between the run's two workers: the part of an S3 run's cost that no change to acqlib's own
    artifacts or stages can remove (a trial's two CSVs and its first RGB and depth image have to be fetched)."""
    with open(log, "rb") as f:
        f.seek(start)
        text = f.read().decode(errors="replace")
    keys = re.findall(r'"GET /(bench/raw/[^ ?]+) HTTP/', text)
    files = []
    for i in range(2):
        files.append(tmp / f"keys{i}.txt")
        files[-1].write_text("\n".join(keys[i::2]))
    before = _cpu(server)
    t0 = time.perf_counter()
    env = {**env, "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH")]))}
    procs = [subprocess.Popen([sys.executable, "-c", FETCH, str(f)], env=env, stdout=subprocess.PIPE, text=True)
             for f in files]
    outs = [json.loads(p.communicate()[0].strip().splitlines()[-1]) for p in procs]
    return {"gets": len(keys), "wall_s": time.perf_counter() - t0, "clients_cpu_s": sum(o["cpu_s"] for o in outs),
            "server_cpu_s": _cpu(server) - before}


def acqlib(raw: str, data: str, extra=()) -> list[str]:
    exe = Path(sys.executable).with_name("acqlib")
    return [str(exe) if exe.exists() else "acqlib", "run", "schema_points", "--raw", raw, "--data", data,
            "--reports", f"{data}/reports", "--manifests", f"{data}/manifests", "--workers", "2", *extra]


def exported(ref: str) -> Path:
    """The source tree of git ref `ref` (or ref itself, if it is a directory), to run with PYTHONPATH."""
    if Path(ref).is_dir():
        return Path(ref).resolve()
    import tempfile
    tree = Path(tempfile.mkdtemp(prefix="acqlib-bench-ref-"))
    archive = subprocess.run(["git", "-C", str(REPO), "archive", ref], check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(tree)], input=archive, check=True)
    return tree


def measure(label: str, trials: int, raw: str, data: str, env: dict, fresh, server=None, log=None) -> dict:
    fresh()
    start = log.stat().st_size if log else 0
    first = run(acqlib(raw, data), env, server)
    if log:
        first["requests"] = requests(log, start)
    noop = min(run(acqlib(raw, data), env)["wall_s"] for _ in range(2))
    row = {"what": label, "trials": trials, **first, "noop_s": noop}
    print(json.dumps({k: v for k, v in row.items() if k != "tail"}), flush=True)
    return row


def noop_only(out: Path, scale: int, repeat: int, env: dict) -> int:
    """The no-op rerun alone on the data root a full run left (out/x{scale}/data), `repeat` times after one
    warm-up: each wall time, the min and the median."""
    import statistics
    raw, data = out / f"x{scale}" / "raw", out / f"x{scale}" / "data"
    if not (data / "acqlib.lock.json").exists():
        raise SystemExit(f"{data} has no lock file: run the full benchmark for {scale}x first")
    run(acqlib(str(raw), str(data)), env)   # warm-up (bytecode, page cache); must be a no-op too
    times = []
    for _ in range(repeat):
        r = run(acqlib(str(raw), str(data)), env)
        if "nothing to do" not in " ".join(r["tail"]):
            raise SystemExit(f"not a no-op: {r['tail']}")
        times.append(r["wall_s"])
    print(json.dumps({"scale": scale, "trials": 524 * scale, "runs_s": [round(t, 3) for t in times],
                      "min_s": round(min(times), 3), "median_s": round(statistics.median(times), 3)}))
    return 0


def before_and_after(args, raw: Path, env: dict) -> int:
    """--s3-only --before-ref: REF's code and this checkout's in turn, `pairs` times, each a local 1x run then an
    S3 one on a server of its own (a new moto, so no run lists objects another left); a Markdown table."""
    from objectstore import moto_server, upload
    codes = {f"before ({args.before_ref})": exported(args.before_ref), "this checkout": REPO}
    rows = []
    for turn in range(args.pairs):
        for label, tree in codes.items():
            code_env = {**env, "PYTHONPATH": str(tree)}
            data = args.out / "x1" / "data"
            local = measure(f"local 1x, {label}", 524, str(raw), str(data), code_env,
                            lambda d=data: shutil.rmtree(d, ignore_errors=True))
            log = args.out / "moto.log"
            with moto_server(log=log) as s3env:
                server = s3env.pop("MOTO_PID")
                os.environ.update(s3env)
                import fsspec
                fs = fsspec.filesystem("s3", skip_instance_cache=True)
                fs.mkdir("bench")
                upload(fs, raw, "bench/raw")
                s3 = measure(f"S3 1x, {label}", 524, "s3://bench/raw", "s3://bench/data", {**code_env, **s3env},
                             lambda: None, server=server, log=log)
            rows.append((turn + 1, label, local, s3))
    lines = ["| turn | code | local s | S3 s | S3 / local | S3 CPU s: driver, workers, moto | requests |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for turn, label, local, s3 in rows:
        lines.append(f"| {turn} | {label} | {local['wall_s']:.1f} | {s3['wall_s']:.1f} | "
                     f"{s3['wall_s'] / local['wall_s']:.2f} | {s3['driver_cpu_s']:.1f}, {s3['workers_cpu_s']:.1f}, "
                     f"{s3['server_cpu_s']:.1f} | {s3['requests']['total']} |")
    print("\n".join(lines))
    (args.out / "s3_pairs.md").write_text("\n".join(lines) + "\n")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("/tmp/acqlib-bench/scale"))
    ap.add_argument("--scales", default="1,4,16")
    ap.add_argument("--no-s3", action="store_true", help="skip the 1x run on the local S3 server")
    ap.add_argument("--prepare", action="store_true", help="only make the data sets (and time nothing)")
    ap.add_argument("--noop", type=int, metavar="SCALE", help="only time the no-op rerun on that scale's data root")
    ap.add_argument("--repeat", type=int, default=5, help="with --noop: how many timed runs")
    ap.add_argument("--s3-only", action="store_true", help="only the 1x set, local and on S3 (no table or plot)")
    ap.add_argument("--floor", action="store_true",
                    help="with --s3-only: then make the S3 run's raw GETs again alone (the floor of its cost)")
    ap.add_argument("--before-ref", default="",
                    help="with --s3-only: also run git ref REF's code (or a source folder's), in turn with this one")
    ap.add_argument("--pairs", type=int, default=1, help="with --before-ref: how many turns of the two codes")
    args = ap.parse_args()
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}   # bytecode cached, as users run
    if args.noop:
        return noop_only(args.out, args.noop, args.repeat, env)
    if args.s3_only:
        args.scales = "1"
    scales = [int(s) for s in args.scales.split(",")]
    sets = make_sets(args.out, scales)
    if args.prepare:
        return 0
    if args.before_ref:
        return before_and_after(args, sets[1], env)
    rows = []
    for k in scales:
        data = args.out / f"x{k}" / "data"
        rows.append(measure(f"local {k}x", 524 * k, str(sets[k]), str(data), env,
                            lambda d=data: shutil.rmtree(d, ignore_errors=True)))
    if not args.no_s3:
        from objectstore import moto_server, upload
        log = args.out / "moto.log"
        with moto_server(log=log) as s3env:
            server = s3env.pop("MOTO_PID")
            os.environ.update(s3env)
            import fsspec
            fs = fsspec.filesystem("s3")
            fs.mkdir("bench")
            upload(fs, sets[1], "bench/raw")
            start = log.stat().st_size if log.exists() else 0
            rows.append(measure("S3 (moto, localhost) 1x", 524, "s3://bench/raw", "s3://bench/data", {**env, **s3env},
                                lambda: fs.rm("bench/data", recursive=True) if fs.exists("bench/data") else None,
                                server=server, log=log))
            if args.floor:
                floor = raw_floor(log, start, {**env, **s3env}, server, args.out)
                local = rows[0]
                cpu = local["driver_cpu_s"] + local["workers_cpu_s"]
                bound = max(local["wall_s"], (cpu + floor["clients_cpu_s"] + floor["server_cpu_s"]) / 2)
                floor.update(local_cpu_s=cpu, bound_wall_s=bound, bound_ratio=bound / local["wall_s"])
                print(json.dumps({"floor": floor}), flush=True)
                rows.append({"what": "raw GETs alone", **floor})
    if args.s3_only:
        for r in rows:
            print(json.dumps({k: r.get(k) for k in ("what", "wall_s", "driver_cpu_s", "workers_cpu_s",
                                                     "server_cpu_s", "requests", "noop_s")}))
        (args.out / "s3.json").write_text(json.dumps(rows, indent=1))
        return 0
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
