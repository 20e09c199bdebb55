"""The artifact store: Parquet tables and files under the artifact root, written atomically, and content hashes.

Layout under the root (default data/):
    {name}.parquet              one table per artifact
    exclusions/{stage}.parquet  the exclusion rows each stage produced (catalog.load("exclusions") joins them)
    {relative path}             non-table files a stage declares (e.g. library/acquisition_library.yaml)
    acqlib.lock.json            what produced every artifact: input hashes, params, code hash, output hashes
"""
from __future__ import annotations

import contextlib
import fcntl
import hashlib
import io
import json
import os
import tempfile
from pathlib import Path

import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

LOCK_NAME = "acqlib.lock.json"
_UMASK = os.umask(0)
os.umask(_UMASK)


def table_path(root: Path, name: str) -> Path:
    return Path(root) / f"{name}.parquet"


def exclusions_path(root: Path, stage: str) -> Path:
    return Path(root) / "exclusions" / f"{stage}.parquet"


def parquet_bytes(df: pd.DataFrame) -> bytes:
    """Deterministic Parquet encoding of a DataFrame (no index, fixed writer options)."""
    table = pa.Table.from_pandas(df.reset_index(drop=True), preserve_index=False)
    buf = io.BytesIO()
    pq.write_table(table, buf, compression="zstd", write_statistics=True)
    return buf.getvalue()


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def file_hash(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def write_atomic(path: Path, data: bytes) -> None:
    """Write to a temporary file in the same directory, fsync, then rename: a reader sees the old file or the new one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; artifacts get the usual permissions
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_if_changed(path: Path, data: bytes) -> tuple[str, bool]:
    """Write data unless the file already holds exactly it (keeps mtimes of unchanged artifacts); (hash, written)."""
    digest = sha256(data)
    if Path(path).exists() and Path(path).stat().st_size == len(data) and file_hash(path) == digest:
        return digest, False
    write_atomic(path, data)
    return digest, True


def read_table(path: Path) -> pd.DataFrame:
    return pq.read_table(path).to_pandas()


def load_lock(root: Path) -> dict:
    p = Path(root) / LOCK_NAME
    if not p.exists():
        return {"stages": {}, "files": {}}
    try:
        return json.loads(p.read_text())
    except json.JSONDecodeError:  # a lock is always written atomically, but never trust it blindly
        return {"stages": {}, "files": {}}


def save_lock(root: Path, lock: dict) -> None:
    write_atomic(Path(root) / LOCK_NAME, json.dumps(lock, indent=1, sort_keys=True).encode())


class HashCache:
    """Content hashes of files, remembered by (size, mtime) so an unchanged file is not read again."""

    def __init__(self, lock: dict):
        self.entries = lock.setdefault("files", {})

    def __call__(self, path: Path) -> str | None:
        path = Path(path)
        if not path.exists():
            return None
        st = path.stat()
        key = str(path.resolve())
        hit = self.entries.get(key)
        if hit and hit["size"] == st.st_size and hit["mtime_ns"] == st.st_mtime_ns:
            return hit["sha256"]
        digest = file_hash(path)
        self.entries[key] = {"size": st.st_size, "mtime_ns": st.st_mtime_ns, "sha256": digest}
        return digest


@contextlib.contextmanager
def run_lock(root: Path):
    """Hold an exclusive lock on the artifact root for the length of a run; a second run waits for the first."""
    Path(root).mkdir(parents=True, exist_ok=True)
    with open(Path(root) / ".acqlib.run.lock", "a") as f:  # "a": opening must not touch the file
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)
