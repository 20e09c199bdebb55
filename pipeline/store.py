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
import functools
import hashlib
import io
import json
import os
import stat
import tempfile
from pathlib import Path

import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline import fs

LOCK_NAME = "acqlib.lock.json"


@functools.lru_cache(maxsize=1)
def _umask() -> int:
    """The process umask, read once when first needed (never changed at import: Linux reports it in /proc)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except OSError:
        pass
    bits = os.umask(0o022)  # elsewhere the only way to read it is to set it, briefly
    os.umask(bits)
    return bits


def table_path(root: Path, name: str) -> Path:
    return fs.path(root) / f"{name}.parquet"


PARTS_INDEX = "_parts.json"   # a partitioned table's index (pyarrow's datasets skip names starting with "_")


def parts_dir(root: Path, name: str) -> Path:
    """The folder of a partitioned table: {root}/{name}/ with its parts and their index (datasets.PartitionedTable)."""
    return fs.path(root) / name


def part_name(i: int, digest: str) -> str:
    """A part's file name: its position and its content hash, so a part is never overwritten with other bytes (an
    interrupted rewrite leaves the committed parts intact; the index names which ones count)."""
    return f"part-{i:05d}-{digest[:16]}.parquet"


def write_part(folder: Path, i: int, df: pd.DataFrame, key: str | None) -> dict:
    """Write one part of a partitioned table (on the worker that made it) if not there already; what the index
    records of it: file, sha256, rows, and the distinct values of the key column it holds, sorted."""
    table = arrow_table(df)
    data = parquet_bytes(table)
    digest = sha256(data)
    name = part_name(i, digest)
    write_if_changed(fs.path(folder) / name, data)
    keys = sorted(df[key].dropna().unique().tolist()) if key and key in df.columns else None
    return {"file": name, "sha256": digest, "rows": len(df), "keys": keys}


def index_bytes(parts: list[dict], key: str | None) -> bytes:
    """A partitioned table's index, deterministically encoded."""
    return json.dumps({"format": 1, "key": key, "parts": parts}, sort_keys=True, separators=(",", ":")).encode()


def exclusions_path(root: Path, stage: str) -> Path:
    return fs.path(root) / "exclusions" / f"{stage}.parquet"


def arrow_table(df: pd.DataFrame) -> pa.Table:
    """The Arrow table a DataFrame is stored as (no index)."""
    return pa.Table.from_pandas(df.reset_index(drop=True), preserve_index=False)


def parquet_bytes(df: pd.DataFrame | pa.Table) -> bytes:
    """Deterministic Parquet encoding of a DataFrame or its arrow_table (no index, fixed writer options)."""
    table = df if isinstance(df, pa.Table) else arrow_table(df)
    buf = io.BytesIO()
    pq.write_table(table, buf, compression="zstd", write_statistics=True)
    return buf.getvalue()


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def file_hash(path: Path) -> str:
    h = hashlib.sha256()
    with fs.path(path).open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def write_atomic(path: Path, data: bytes) -> None:
    """Write to a temporary file in the same directory, fsync, then rename: a reader sees the old file or the new one.
    An object store has no rename: the object is put whole in one request, which is just as atomic for a reader
    (pipeline/fs.py), and what it holds counts only once the lock file records its hash."""
    if fs.is_url(path) or fs.is_remote(path):
        fs.write_whole(path, data)
        return
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; artifacts get the usual permissions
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
    if fs.is_url(path) or fs.is_remote(path):
        # An object whose single-part ETag is the MD5 of these bytes holds them: no download to compare.
        found = fs.info(path)
        if found and found.get("type") == "file" and found.get("size") == len(data) and (
                hashlib.md5(data).hexdigest() == fs.md5_etag(found) if fs.md5_etag(found)
                else file_hash(path) == digest):
            return digest, False
        write_atomic(path, data)
        return digest, True
    if Path(path).exists() and Path(path).stat().st_size == len(data) and file_hash(path) == digest:
        return digest, False
    write_atomic(path, data)
    return digest, True


def read_table(path: Path, columns: list[str] | None = None) -> pd.DataFrame:
    """The table, or those of `columns` it has (a column an older version did not write comes back empty). A URL is
    read through its fsspec filesystem, only the column chunks asked for."""
    table = read_arrow(path, columns)
    return table.to_pandas() if not columns else table.to_pandas().reindex(columns=columns)


def read_arrow(path: Path, columns: list[str] | None = None) -> pa.Table:
    """The Arrow table of a Parquet file, or those of `columns` it has."""
    opts = {}
    if fs.is_url(path) or fs.is_remote(path):
        filesystem, path = fs.parts(path)
        opts = {"filesystem": filesystem}
    if not columns:
        return pq.read_table(path, **opts)
    have = set(pq.read_schema(path, **opts).names)
    return pq.read_table(path, columns=[c for c in columns if c in have], **opts)


class Lock(dict):
    """The lock file's content, with the snapshot it was read as (`base`): save_lock merges against it."""

    def __init__(self, *args, base: dict | None = None, **kw):
        super().__init__(*args, **kw)
        self.base = base if base is not None else json.loads(json.dumps(self))


def _read_lock(p: Path, copies: int = 1) -> list[dict]:
    """The lock file's content, parsed `copies` times (independent copies: parsing twice is cheaper than a deep
    copy of a large lock)."""
    empty = [{"stages": {}, "files": {}} for _ in range(copies)]
    try:
        text = fs.fresh(p).read_bytes()   # read anew (never a cached listing): another run may commit
        locks = [json.loads(text) for _ in range(copies)]
    except (FileNotFoundError, NotADirectoryError):
        return empty
    except (json.JSONDecodeError, UnicodeDecodeError):  # a lock is always written atomically, but never trust it
        return empty
    lock = locks[0]
    if not isinstance(lock, dict) or not isinstance(lock.get("stages", {}), dict) \
            or not isinstance(lock.get("files", {}), dict):
        return empty
    for x in locks:
        x.setdefault("stages", {})
        x.setdefault("files", {})
    return locks


def load_lock(root: Path) -> Lock:
    lock, base = _read_lock(fs.path(root) / LOCK_NAME, copies=2)
    return Lock(lock, base=base)


def save_lock(root: Path, lock: dict) -> None:
    """Write the lock file as a merge: the stage entries (and cached file hashes) this process changed since it read
    the lock replace those on disk; every other entry on disk is kept, so a run never forgets what another run
    recorded. (Runs on one root are serialised by run_lock; the merge also covers a process that read the lock
    before another run finished.)"""
    p = fs.path(root) / LOCK_NAME
    base = getattr(lock, "base", None)
    disk = _read_lock(p)[0] if base is not None else {"stages": {}, "files": {}}
    merged = {k: v for k, v in disk.items()}
    for section in ("stages", "files"):
        mine, old = lock.get(section, {}), (base or {}).get(section, {})
        out = dict(disk.get(section, {}))
        out.update({k: v for k, v in mine.items() if base is None or old.get(k) != v or k not in out})
        merged[section] = out
    for k, v in lock.items():
        if k not in ("stages", "files"):
            merged[k] = v
    # compact: a lock holding a large dataset's file hashes is tens of MB, and indenting it costs seconds
    write_atomic(p, json.dumps(merged, sort_keys=True, separators=(",", ":")).encode())
    if base is not None:  # what is on disk now is the new base; keep what others wrote in memory too
        for section in ("stages", "files"):
            lock.setdefault(section, {}).update({k: v for k, v in merged[section].items()
                                                 if k not in lock[section]})
        lock.base = json.loads(json.dumps(merged))


def stamp(path: Path) -> dict | None:
    """What says a file is unchanged without reading it (as git's index): size, mtime, ctime, inode, device; None
    when it does not exist or is not a regular file. An object's stamp is its size and the store's checksum (its
    mtime where the store keeps none)."""
    if fs.is_url(path) or fs.is_remote(path):
        return _object_stamp(fs.info(path))
    try:
        st = Path(path).stat()
    except OSError:
        return None
    if not stat.S_ISREG(st.st_mode):
        return None
    return _stat_stamp(st)


def _stat_stamp(st: os.stat_result) -> dict:
    return {"size": st.st_size, "mtime_ns": st.st_mtime_ns, "ctime_ns": st.st_ctime_ns, "inode": st.st_ino,
            "device": st.st_dev}


def _object_stamp(found: dict | None) -> dict | None:
    if not found or found.get("type") != "file":
        return None
    tag = fs.checksum(found)
    return {"size": found.get("size"), **({"checksum": tag} if tag else {"mtime": str(found.get("mtime") or
                                                                                  found.get("LastModified") or
                                                                                  found.get("created"))})}


def _key(path) -> str:
    """A local file's key in the hash cache: its absolute path, made without a system call (resolve() stats every
    component, 8 calls a file on a 50,000-file dataset). Only a key: what is exact is the stat stamp it is checked
    against, so two spellings of one file cost a rehash, never a wrong hash."""
    return os.path.abspath(path)


class HashCache:
    """Content hashes of files, remembered by (size, mtime, ctime, inode, device) as git's index does: an edit that
    keeps the size and restores the mtime still changes the ctime (which no user call can set back), and a file
    replaced by another has a new inode. A path that is not a regular file is never opened (a FIFO would block):
    its hash names what it is."""

    def __init__(self, lock: dict):
        self.entries = lock.setdefault("files", {})

    def __call__(self, path: Path) -> str | None:
        if fs.is_url(path) or fs.is_remote(path):
            return self._object(fs.path(path))
        return self.local(os.fspath(path))

    def local(self, path: str) -> str | None:
        """__call__ for a local file named by a string: no pathlib on the way (the raw hash of a large dataset
        asks for every one of its files, 50,000 at 16 times the paper's size)."""
        try:
            st = os.stat(path)
        except OSError:
            return None
        if not stat.S_ISREG(st.st_mode):
            return f"not-a-regular-file:{stat.S_IFMT(st.st_mode):o}"
        key, now = _key(path), _stat_stamp(st)
        hit = self.entries.get(key)
        if hit and all(hit.get(k) == v for k, v in now.items()):
            return hit["sha256"]
        digest = file_hash(Path(path))
        self.entries[key] = {**now, "sha256": digest}
        return digest

    def _object(self, path) -> str | None:
        """An object in a store: its sha256 remembered by (size, the store's checksum), as a file's by its stat."""
        found = fs.info(path)
        if found is None:
            return None
        if found.get("type") != "file":
            return "not-a-regular-file:directory"
        key, stamp_ = str(path), _object_stamp(found)
        hit = self.entries.get(key)
        if hit and all(hit.get(k) == v for k, v in stamp_.items()) and set(hit) == {*stamp_, "sha256"}:
            return hit["sha256"]
        digest = file_hash(path)
        self.entries[key] = {**stamp_, "sha256": digest}
        return digest

    def identity(self, path) -> str | None:
        """What tells the content of an input apart, without reading it where the store can say: an object's own
        checksum and size (exact: a different content has a different checksum, see fs.checksum); a local file's
        sha256 (remembered by stat). Different stores may name the same bytes differently (a rerun, never a missed
        change)."""
        if fs.is_url(path) or fs.is_remote(path):
            found = fs.info(path)
            if found is None:
                return None
            if found.get("type") != "file":
                return "not-a-regular-file:directory"
            tag = fs.checksum(found)
            return f"{tag}:{found.get('size')}" if tag else self._object(fs.path(path))
        return self(path)

    def remember(self, path: Path, digest: str) -> None:
        """The hash of a file this process has just written from bytes it hashed (write_if_changed's digest), so it
        is not read back to hash it. (Runs on one root are serialised by run_lock, so nobody writes in between.)"""
        found = stamp(path)
        if found is not None:
            self.entries[_key(path) if not (fs.is_url(path) or fs.is_remote(path)) else str(fs.resolve(path))] = {
                **found, "sha256": digest}


@contextlib.contextmanager
def run_lock(root: Path):
    """Hold an exclusive lock on the artifact root for the length of a run; a second run waits for the first. On an
    object store the lock is an object created only if absent (a conditional put: S3's If-None-Match), deleted at
    the end; a run killed meanwhile leaves it, and the next run says which object to delete."""
    if fs.is_url(root) or fs.is_remote(root):
        with _object_lock(fs.path(root) / ".acqlib.run.lock"):
            yield
        return
    Path(root).mkdir(parents=True, exist_ok=True)
    with open(Path(root) / ".acqlib.run.lock", "a") as f:  # "a": opening must not touch the file
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


@contextlib.contextmanager
def _object_lock(lock, poll: float = 1.0):
    import os as _os
    import socket
    import sys
    import time
    said = False
    while True:
        try:
            with lock.fs.open(lock.path, "xb") as f:
                f.write(json.dumps({"host": socket.gethostname(), "pid": _os.getpid(), "since": time.time()}).encode())
            break
        except FileExistsError:
            if not said:
                print(f"waiting for the run lock {lock} (another run holds it; if none is running, delete it)",
                      file=sys.stderr)
                said = True
            time.sleep(poll)
    try:
        yield
    finally:
        lock.fs.rm(lock.path)
        lock.fs.invalidate_cache(lock.path)
