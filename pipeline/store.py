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
import threading
from collections import OrderedDict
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


class _PartMemo:
    """The bytes of parts on an object store that this process wrote or read, by URL. A part is named by its content
    hash and never overwritten, so what is kept under a name cannot go stale: a worker's next stage reads a part it
    made or read before from here instead of the store (on moto at 1x, the trials table alone was fetched 227 times
    for its 33 parts). Oldest out first beyond `limit` bytes; a lock, for a dask worker's threads. Local parts are
    not kept: the OS caches them."""

    def __init__(self, limit: int):
        self.limit, self.size = limit, 0
        self._bytes: OrderedDict[str, bytes] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, url: str) -> bytes | None:
        with self._lock:
            data = self._bytes.get(url)
            if data is not None:
                self._bytes.move_to_end(url)
            return data

    def put(self, url: str, data: bytes) -> None:
        with self._lock:
            self.size += len(data) - len(self._bytes.pop(url, b""))
            self._bytes[url] = data
            while self.size > self.limit and len(self._bytes) > 1:
                self.size -= len(self._bytes.popitem(last=False)[1])

    def __len__(self) -> int:
        return len(self._bytes)

    def urls(self) -> list[str]:
        with self._lock:
            return list(self._bytes)

    def clear(self) -> None:
        with self._lock:
            self._bytes.clear()
            self.size = 0


PART_MEMO = _PartMemo(256 << 20)


def _part_bytes(path) -> bytes:
    """A remote part's bytes: from this process's memo, else one GET (then kept)."""
    url = str(path)
    data = PART_MEMO.get(url)
    if data is None:
        filesystem, key = fs.parts(path)
        data = fs.cat(filesystem, key)
        PART_MEMO.put(url, data)
    return data


def fetch_parts(paths) -> None:
    """The remote parts among paths that this process's memo lacks, fetched together in one concurrent round
    (fs.cat_many) and kept in the memo, so that the reads that follow make no request. A part that fails to come
    is left to its own read, which raises the error. Local paths are left alone."""
    missing: dict = {}   # filesystem id -> (filesystem, {key: url})
    for path in paths:
        if fs.is_remote(path) and PART_MEMO.get(str(path)) is None:
            filesystem, key = fs.parts(path)
            missing.setdefault(id(filesystem), (filesystem, {}))[1][key] = str(path)
    for filesystem, urls in missing.values():
        if len(urls) < 2:
            continue   # one part: its own read is the same single GET
        for key, data in fs.cat_many(filesystem, list(urls)).items():
            if isinstance(data, bytes):
                PART_MEMO.put(urls[key], data)


def write_part(folder: Path, i: int, df: pd.DataFrame, key: str | None) -> dict:
    """Write one part of a partitioned table (on the worker that made it) if not there already; what the index
    records of it: file, sha256, rows, and the distinct values of the key column it holds, sorted."""
    return write_parts([(folder, i, df, key)])[0]


def write_parts(parts: list[tuple]) -> list[dict]:
    """write_part for each (folder, i, df, key), the remote ones put together in one concurrent round
    (fs.pipe_many: a task's tables cost one round trip on a store, not one each)."""
    records, remote = [], {}
    for folder, i, df, key in parts:
        data = parquet_bytes(arrow_table(df))
        digest = sha256(data)
        name = part_name(i, digest)
        path = fs.path(folder) / name
        if fs.is_remote(path):
            # Named by its content hash, so put without asking first (on S3 a HEAD, and for an absent object a
            # listing to tell it from a folder): the same bytes put again make the same object, with the same ETag.
            remote[path] = data
        else:
            write_if_changed(path, data)
        keys = sorted(df[key].dropna().unique().tolist()) if key and key in df.columns else None
        records.append({"file": name, "sha256": digest, "rows": len(df), "keys": keys})
    if remote:
        fs.pipe_many(remote)
        for path, data in remote.items():
            PART_MEMO.put(str(path), data)
    return records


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


WHOLE_GET_BYTES = 32 << 20   # an object up to this size is fetched in one request to read it


def read_arrow(path: Path, columns: list[str] | None = None, small: bool = False) -> pa.Table:
    """The Arrow table of a Parquet file, or those of `columns` it has. An object in a store up to WHOLE_GET_BYTES
    is fetched whole in one GET and read from memory: pyarrow's ranged reads through fsspec cost a HEAD and a GET
    per footer and column chunk, and the schema's read another round (on moto at 1x, about 5 requests a part
    read); a larger one is read by ranges, only the column chunks asked for. small: the caller knows the object is
    small (a part of a partitioned table: one task's keys), so not even its size is asked for (no HEAD)."""
    opts = {}
    if fs.is_url(path) or fs.is_remote(path):
        data = None
        if small:   # a part: this process's memo, else one GET
            data = _part_bytes(path)
        else:
            found = fs.info(path)   # from the listing cache when the folder was listed, else a HEAD
            filesystem, path = fs.parts(path)
            if found is not None and found.get("size") is not None and found["size"] <= WHOLE_GET_BYTES:
                data = fs.cat(filesystem, path)
            opts = {"filesystem": filesystem}
        if data is not None:
            buffer = pa.py_buffer(data)
            if not columns:
                return pq.read_table(pa.BufferReader(buffer))
            have = set(pq.read_schema(pa.BufferReader(buffer)).names)
            return pq.read_table(pa.BufferReader(buffer), columns=[c for c in columns if c in have])
    if not columns:
        return pq.read_table(path, **opts)
    have = set(pq.read_schema(path, **opts).names)
    return pq.read_table(path, columns=[c for c in columns if c in have], **opts)


class _Entries(dict):
    """The lock's "files" section (cached file hashes): a dict that notes when an entry is set, so a run can tell
    whether it changed any without comparing tens of MB of it (the only writer is HashCache, through []=)."""

    dirty = False

    def __setitem__(self, key, value):
        self.dirty = True
        super().__setitem__(key, value)


def _small(lock: dict) -> str:
    """Everything of a lock but its cached file hashes, canonically encoded (a few KB: compared as text)."""
    return json.dumps({k: v for k, v in lock.items() if k != "files"}, sort_keys=True)


class Lock(dict):
    """The lock file's content, with the snapshot it was read as (`base`): save_lock merges against it. The
    snapshot is parsed from the file's bytes only when a save needs it (a no-op run parses the lock once).
    changed(): whether anything differs from what was read (or last saved)."""

    def __init__(self, *args, base: dict | None = None, text: bytes | None = None, **kw):
        super().__init__(*args, **kw)
        self["files"] = _Entries(self.get("files", {}))
        self._text = text
        self._base = base if base is not None or text is not None else json.loads(json.dumps(self))
        self._snapshot = _small(self)

    @property
    def base(self) -> dict:
        if self._base is None:
            self._base = _read_text(self._text)
        return self._base

    @base.setter
    def base(self, value: dict) -> None:
        self._base, self._text = value, None

    def changed(self) -> bool:
        files = self.get("files")
        return not isinstance(files, _Entries) or files.dirty or _small(self) != self._snapshot

    def _saved(self) -> None:
        """What is in memory is now what the file holds (save_lock merged and wrote it)."""
        files = self.get("files")
        if isinstance(files, _Entries):   # the same dict: the run's HashCache writes into it
            files.dirty = False
        self._snapshot = _small(self)


def _empty() -> dict:
    return {"stages": {}, "files": {}}


def _read_text(text: bytes | None) -> dict:
    """A lock file's bytes parsed, checked and completed; the empty lock for None or anything malformed (a lock is
    always written atomically, but never trust it)."""
    if text is None:
        return _empty()
    try:
        lock = json.loads(text)
    except (json.JSONDecodeError, UnicodeDecodeError):
        return _empty()
    if not isinstance(lock, dict) or not isinstance(lock.get("stages", {}), dict) \
            or not isinstance(lock.get("files", {}), dict):
        return _empty()
    lock.setdefault("stages", {})
    lock.setdefault("files", {})
    return lock


def _lock_bytes(p: Path) -> bytes | None:
    try:
        return fs.fresh(p).read_bytes()   # read anew (never a cached listing): another run may commit
    except (FileNotFoundError, NotADirectoryError):
        return None


def _read_lock(p: Path) -> dict:
    """The lock file's content (the empty lock when there is none or it is malformed)."""
    return _read_text(_lock_bytes(p))


def load_lock(root: Path) -> Lock:
    text = _lock_bytes(fs.path(root) / LOCK_NAME)
    # the snapshot is the same bytes parsed again, when (if ever) a save needs it
    return Lock(_read_text(text), text=text) if text is not None else Lock(_empty(), base=_empty())


def save_lock(root: Path, lock: dict) -> None:
    """Write the lock file as a merge: the stage entries (and cached file hashes) this process changed since it read
    the lock replace those on disk; every other entry on disk is kept, so a run never forgets what another run
    recorded. (Runs on one root are serialised by run_lock; the merge also covers a process that read the lock
    before another run finished.)"""
    p = fs.path(root) / LOCK_NAME
    base = getattr(lock, "base", None)
    disk = _read_lock(p) if base is not None else {"stages": {}, "files": {}}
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
    text = json.dumps(merged, sort_keys=True, separators=(",", ":")).encode()
    write_atomic(p, text)
    if base is not None:  # what is on disk now is the new base; keep what others wrote in memory too
        for section in ("stages", "files"):
            lock.setdefault(section, {}).update({k: v for k, v in merged[section].items()
                                                 if k not in lock[section]})
        if isinstance(lock, Lock):
            lock._base, lock._text = None, text   # parsed when the next save needs it
            lock._saved()
        else:
            lock.base = json.loads(text)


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
        # On a store, what this run wrote: object (or partitioned table folder) URL -> sha256. The run holds the
        # root's lock (run_lock), so nobody else writes there meanwhile, and an object it wrote is taken as written
        # for the rest of the run without asking the store again (a HEAD or a listing each, 4 s of a 1x S3 run).
        # Not kept in the lock: the next run checks every object against the store.
        self.written: dict[str, str] = {}

    def __call__(self, path: Path) -> str | None:
        if fs.is_url(path) or fs.is_remote(path):
            hit = self.written.get(str(fs.resolve(path)))
            return hit if hit is not None else self._object(fs.path(path))
        return self.local(os.fspath(path))

    def wrote_table(self, folder, digest: str) -> None:
        """A partitioned table on a store that this run has just committed (its index's hash: see written)."""
        if fs.is_url(folder) or fs.is_remote(folder):
            self.written[str(fs.resolve(folder))] = digest

    def forget(self, path) -> None:
        """A file this run removed is no longer what it wrote."""
        if self.written:
            self.written.pop(str(fs.resolve(path)), None)

    def table_written(self, folder) -> str | None:
        return self.written.get(str(fs.resolve(folder))) if self.written else None

    def local(self, path: str, key: str | None = None) -> str | None:
        """__call__ for a local file named by a string: no pathlib on the way (the raw hash of a large dataset
        asks for every one of its files, 50,000 at 16 times the paper's size). key: its cache key when the caller
        has made it already (an absolute path: `_key(path)`, or the same spelled another way, which costs only a
        rehash)."""
        try:
            st = os.stat(path)
        except OSError:
            return None
        if not stat.S_ISREG(st.st_mode):
            return f"not-a-regular-file:{stat.S_IFMT(st.st_mode):o}"
        if key is None:
            key = _key(path)
        hit = self.entries.get(key)
        # the stamp's five fields compared one by one (no dict made for the 70,000 files of a large no-op run)
        if hit is not None and hit.get("mtime_ns") == st.st_mtime_ns and hit.get("ctime_ns") == st.st_ctime_ns \
                and hit.get("size") == st.st_size and hit.get("inode") == st.st_ino \
                and hit.get("device") == st.st_dev:
            return hit["sha256"]
        digest = file_hash(Path(path))
        self.entries[key] = {**_stat_stamp(st), "sha256": digest}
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

    def identity(self, path, found=...) -> str | None:
        """What tells the content of an input apart, without reading it where the store can say: an object's own
        checksum and size (exact: a different content has a different checksum, see fs.checksum); a local file's
        sha256 (remembered by stat). Different stores may name the same bytes differently (a rerun, never a missed
        change). found: the object's metadata from a listing already made (None: absent), instead of asking."""
        if fs.is_url(path) or fs.is_remote(path):
            if found is ...:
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
        remote = fs.is_url(path) or fs.is_remote(path)
        found = stamp(path)
        if found is not None:
            self.entries[_key(path) if not remote else str(fs.resolve(path))] = {**found, "sha256": digest}
        if remote:
            self.written[str(fs.resolve(path))] = digest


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
