"""Helpers for the object-store tests and bench_scale.py: moto's standalone S3 server on a free localhost port, the
environment s3fs reads (dummy credentials, the endpoint), artifacts compared across roots.

A run's tables that name the recordings (trials.file, the exclusion rows' file) hold the raw root as given, so a
run on s3://b/raw and one on /tmp/x/raw differ exactly there: `same_artifacts` compares every other artifact byte for
byte, and those after the one substitution of the raw root, re-encoded with the store's deterministic encoding and
compared byte for byte again.
"""
from __future__ import annotations

import contextlib
import io
import os
import socket
import subprocess
import sys
import time

import pyarrow as pa
import pyarrow.parquet as pq

DUMMY = {"AWS_ACCESS_KEY_ID": "acqlib-test-key", "AWS_SECRET_ACCESS_KEY": "acqlib-test-secret-do-not-store",
         "AWS_DEFAULT_REGION": "us-east-1", "AWS_EC2_METADATA_DISABLED": "true"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def moto_server(timeout: float = 30.0, log=None):
    """moto's standalone S3 server as its own process on a free localhost port; yields the environment that points
    s3fs (and boto) at it (and, under MOTO_PID, the server's pid: not an environment variable to pass on). log: a
    file for the server's request log (one line a request), else it is discarded. Stopped (terminate, then kill)
    on the way out."""
    port = free_port()
    env = {**os.environ, **DUMMY}
    sink = open(log, "ab") if log else subprocess.DEVNULL
    proc = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
                            stdout=sink, stderr=sink, env=env)
    try:
        deadline = time.monotonic() + timeout
        while True:
            try:
                with socket.create_connection(("127.0.0.1", port), timeout=1):
                    break
            except OSError:
                if proc.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError(f"moto server did not start on port {port}")
                time.sleep(0.1)
        yield {**DUMMY, "AWS_ENDPOINT_URL": f"http://127.0.0.1:{port}", **({"MOTO_PID": proc.pid} if log else {})}
    finally:
        stop(proc)
        if log:
            sink.close()


def stop(proc, timeout: float = 10.0) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout)


def artifact_names(local_data) -> list[str]:
    """Every artifact of a local data root (relative posix paths): tables, exclusion tables, declared files; not
    the lock, the run cache or the manifests (those name where and when)."""
    out = []
    for folder, dirs, names in os.walk(local_data):
        dirs[:] = [d for d in dirs if not d.startswith(".") and d not in ("manifests", "reports")]
        for n in names:
            rel = os.path.relpath(os.path.join(folder, n), local_data).replace(os.sep, "/")
            if not n.startswith(".") and n != "acqlib.lock.json":
                out.append(rel)
    return sorted(out)


def _substituted(data: bytes, old: str, new: str) -> bytes:
    """The Parquet table with `old` replaced by `new` at the start of every string cell, re-encoded as the store
    encodes tables (store.parquet_bytes)."""
    from pipeline import store
    table = pq.read_table(io.BytesIO(data))
    cols = []
    for col in table.columns:
        if pa.types.is_string(col.type) or pa.types.is_large_string(col.type):
            py = [None if v is None else (new + v[len(old):] if v.startswith(old) else v) for v in col.to_pylist()]
            col = pa.array(py, type=col.type)
        cols.append(col)
    return store.parquet_bytes(pa.Table.from_arrays(cols, schema=table.schema))


def differences(local_data, read_other, local_raw: str, other_raw: str) -> list[str]:
    """The artifacts of local_data that differ in the other root (read_other(rel) -> bytes or None). A partitioned
    table's parts are named by their content hash, so a table naming the raw root (trials) has other part names
    on the other root: its parts are compared in index order (each after the root's substitution), and its index
    with the part names and hashes taken out."""
    import json
    bad = []
    names = artifact_names(local_data)
    assert len(names) >= 20, names   # every table and exclusion table of the extraction stages
    assert any(n.endswith("/_parts.json") for n in names), names   # the fanned-out tables are partitioned
    for rel in names:
        if "/part-" in rel:
            continue   # compared through their index
        mine = open(os.path.join(local_data, rel), "rb").read()
        theirs = read_other(rel)
        if theirs is None:
            bad.append(f"{rel}: missing")
        elif rel.endswith("/_parts.json"):
            if mine == theirs:
                continue
            folder = rel.rpartition("/")[0]
            a, b = json.loads(mine), json.loads(theirs)
            strip = [{k: v for k, v in p.items() if k not in ("file", "sha256")} for p in a["parts"]]
            if strip != [{k: v for k, v in p.items() if k not in ("file", "sha256")} for p in b["parts"]] or \
                    a["key"] != b["key"]:
                bad.append(f"{rel}: differs")
                continue
            for pa_, pb in zip(a["parts"], b["parts"]):
                part_a = open(os.path.join(local_data, folder, pa_["file"]), "rb").read()
                part_b = read_other(f"{folder}/{pb['file']}")
                if part_b is None or _substituted(part_b, other_raw, local_raw) != part_a:
                    bad.append(f"{folder}/{pb['file']}: differs")
        elif mine != theirs and not (rel.endswith(".parquet") and _substituted(theirs, other_raw, local_raw) == mine):
            bad.append(f"{rel}: differs")
    return bad


def upload(fs, local_dir, url_path: str) -> None:
    """Every file of local_dir to the store under url_path (one put per file; no folder objects)."""
    for folder, _, names in os.walk(local_dir):
        for n in names:
            src = os.path.join(folder, n)
            rel = os.path.relpath(src, local_dir).replace(os.sep, "/")
            fs.put_file(src, f"{url_path}/{rel}")
