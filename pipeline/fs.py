"""The filesystem layer: every location the engine and the readers take is a local path or an fsspec URL
(`s3://bucket/prefix`, `gs://...`, `memory://...`; `file://` is a local path). This module is the one place that
tells them apart.

- `path(p)`: a pathlib.Path for a local location (so local behaviour is exactly pathlib's), else a UPath (fsspec's
  pathlib layer, universal_pathlib) with the same operators (`/`, .name, .exists(), .open(), ...).
- Credentials and endpoints come from the environment and config files as the filesystem reads them (s3fs: the
  AWS_* variables, ~/.aws/config, AWS_ENDPOINT_URL); a URL carries none, so nothing secret reaches a manifest.
- Object stores have no atomic rename: `write_whole` puts an object in one request (a multipart upload appears only
  when it completes), so a reader sees the old object or the new one, never part of one.
- `checksum(info)`: the store's own content checksum of an object (S3's ETag, GCS's md5/crc32c), used instead of
  reading the bytes to hash them.
"""
from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path


def is_url(p) -> bool:
    """A location that is not on the local disk (file:// URLs are local)."""
    return not isinstance(p, Path) and "://" in str(p) and not str(p).startswith("file://")


def path(p):
    """The location as an object with pathlib's interface: pathlib.Path when local, else a UPath; None stays None."""
    if p is None or isinstance(p, Path):
        return p
    if not isinstance(p, str) and is_remote(p):
        return p
    s = str(p)
    if s.startswith("file://"):
        return Path(s[len("file://"):])
    if "://" in s:
        from upath import UPath
        return UPath(s.rstrip("/") if not s.endswith("://") else s)
    return Path(s)


def is_remote(p) -> bool:
    """An object-store (or other fsspec) location, as path() returns it."""
    return p is not None and not isinstance(p, (str, Path)) and hasattr(p, "fs")


def pandas(p):
    """What pandas' readers take for the location: the path, or the URL (pandas opens it through fsspec)."""
    p = path(p)
    return str(p) if is_remote(p) else p


def resolve(p):
    """An absolute form for messages and manifests (local: pathlib's resolve; a URL is already absolute)."""
    p = path(p)
    return p if is_remote(p) else p.resolve()


def parts(p) -> tuple:
    """(filesystem, path inside it) for fsspec and pyarrow calls."""
    p = path(p)
    if is_remote(p):
        return p.fs, p.path
    from fsspec.implementations.local import LocalFileSystem
    return LocalFileSystem(), str(p)


def fresh(p):
    """The location with the filesystem's cached listing of it dropped (another process may have written it)."""
    p = path(p)
    if is_remote(p):
        p.fs.invalidate_cache(p.path)
    return p


def info(p) -> dict | None:
    """The store's metadata of an object (from the listing cache when the folder was listed), None if absent."""
    p = path(p)
    try:
        return p.fs.info(p.path)
    except (FileNotFoundError, OSError):
        return None


def checksum(found: dict | None) -> str | None:
    """The store's content checksum in an object's metadata, or None when it has none. S3's ETag is the MD5 of
    the bytes of a single-part upload and a digest of the parts' MD5s of a multipart one: the same bytes uploaded
    in other parts give another ETag (a rerun, never a missed change), and any other content gives another ETag.
    GCS's md5Hash/crc32c and Azure's content_md5 are of the bytes."""
    if not found:
        return None
    for key in ("ETag", "etag", "md5Hash", "content_md5", "crc32c"):
        v = found.get(key)
        if v:
            return f"{key}:{str(v).strip(chr(34))}"
    return None


def md5_etag(found: dict | None) -> str | None:
    """The MD5 hex digest an S3 ETag is for a single-part upload (None for a multipart one or another store)."""
    v = str((found or {}).get("ETag") or (found or {}).get("etag") or "").strip('"')
    return v if len(v) == 32 and "-" not in v else None


def _one_get(filesystem) -> dict:
    """cat_file's keywords for one plain GET of a whole object: s3fs would first ask for the size (a HEAD) to split
    a large object into concurrent range reads, unless max_concurrency=1."""
    return {"max_concurrency": 1} if hasattr(filesystem, "max_concurrency") else {}


def cat(filesystem, path: str) -> bytes:
    """An object's bytes in one GET (_one_get)."""
    return filesystem.cat_file(path, **_one_get(filesystem))


CONCURRENT = 16   # requests in flight at once from one process (cat_many, pipe_many)


def _in_rounds(filesystem, calls: list) -> list:
    """Each call() (it makes one coroutine of an asynchronous filesystem) run on the filesystem's event loop,
    CONCURRENT at once; their results, or the exceptions they raised, in order."""
    import asyncio

    from fsspec.asyn import sync

    async def run_all():
        gate = asyncio.Semaphore(CONCURRENT)

        async def one(call):
            async with gate:
                return await call()
        return await asyncio.gather(*(one(c) for c in calls), return_exceptions=True)
    return sync(filesystem.loop, run_all)


def cat_many(filesystem, paths: list[str]) -> dict:
    """{path: its bytes, or the exception fetching it raised}: each object as cat() gets it, on an asynchronous
    store (s3fs, gcsfs) concurrently in rounds (_in_rounds) instead of one blocking call each; other filesystems
    fetch them in turn."""
    if not getattr(filesystem, "async_impl", False):
        out = {}
        for p in paths:
            try:
                out[p] = cat(filesystem, p)
            except Exception as e:  # noqa: BLE001 - handed back, as the asynchronous path does
                out[p] = e
        return out
    kw = _one_get(filesystem)
    return dict(zip(paths, _in_rounds(filesystem, [lambda p=p: filesystem._cat_file(p, **kw) for p in paths])))


def pipe_many(objects: dict) -> None:
    """write_whole(p, data) for every {location: data}; on an asynchronous store (s3fs, gcsfs) the objects of one
    filesystem are put concurrently in rounds (_in_rounds). Each object is still one whole put. Raises the first error
    after every put has ended (the objects written are content-named parts: one left over is never read)."""
    by_fs: dict = {}
    for p, data in objects.items():
        p = path(p)
        if getattr(getattr(p, "fs", None), "async_impl", False):
            by_fs.setdefault(id(p.fs), (p.fs, {}))[1][p.path] = data
        else:
            write_whole(p, data)
    for filesystem, puts in by_fs.values():
        done = _in_rounds(filesystem, [lambda k=k, d=d, f=filesystem: f._pipe_file(k, d) for k, d in puts.items()])
        for key in puts:
            filesystem.invalidate_cache(key)
        errors = [e for e in done if isinstance(e, BaseException)]
        if errors:
            raise errors[0]


def write_whole(p, data: bytes) -> None:
    """Put an object in one write (object stores: the object appears complete or not at all)."""
    p = path(p)
    with p.fs.open(p.path, "wb") as f:
        f.write(data)
    p.fs.invalidate_cache(p.path)


_SNAPSHOTS: list[dict] = []   # while a run holds a snapshot (listings_snapshot): root URL -> its listing


@contextmanager
def listings_snapshot():
    """Within it, an input root listed with listing(root, snapshot=True) is listed once: a run's discovery,
    staleness hash, dataset checks and readers see one state of the store (its first listing), and a 524-trial raw
    prefix costs one listing (about 0.9 s on moto) instead of four. Only for roots the run never writes (the raw
    recordings); outside it every call lists anew (a notebook sees objects added since)."""
    _SNAPSHOTS.append({})
    try:
        yield
    finally:
        _SNAPSHOTS.pop()


def listing(root, snapshot: bool = False) -> dict[str, list[tuple[str, bool, dict]]]:
    """Every folder under root and its entries [(name, is_dir, info)], from one recursive listing of the store
    (object stores list keys, not folders: a folder is a prefix some key has). snapshot: an input root, listed
    once a run (listings_snapshot)."""
    root = path(root)
    if snapshot and _SNAPSHOTS:
        snap = _SNAPSHOTS[-1]
        key = str(root)
        if key not in snap:
            snap[key] = _list(root)
        return snap[key]
    return _list(root)


def _list(root) -> dict[str, list[tuple[str, bool, dict]]]:
    fs = root.fs
    fs.invalidate_cache(root.path)   # a long-lived worker or driver must see objects added since it last listed
    base = root.path.rstrip("/")
    found = fs.find(base, detail=True)
    tree: dict[str, dict[str, tuple[bool, dict]]] = {}
    for name, meta in found.items():
        rel = name[len(base):].strip("/")
        if not rel or meta.get("type") == "directory":
            continue
        bits = rel.split("/")
        for i in range(len(bits)):
            folder = "/".join(bits[:i])
            entry = tree.setdefault(folder, {})
            if i == len(bits) - 1:
                entry[bits[i]] = (False, meta)
            elif bits[i] not in entry:
                entry[bits[i]] = (True, {})
    return {folder: [(n, d, m) for n, (d, m) in sorted(entries.items())] for folder, entries in tree.items()}
