"""The run cache: a stage's outputs kept by the hash of what made them (its code, parameters and input hashes), as
DVC's run cache keeps them, so going back to parameters already run restores their outputs instead of recomputing.

Layout under the artifact root:
    .acqlib-cache/objects/ab/abcd...   file contents, named by their sha256 (the hash the lock file records)
    .acqlib-cache/runs/KEY.json        one stage run: its lock entry (output, exclusion and file hashes) and rows
    .acqlib-cache/tasks/KEY/N.pkl      the results of a fanned-out stage's finished tasks, N = the task's position,
                                       so an interrupted stage resumes at its first unfinished task

Every file is written atomically (store.write_atomic), an entry after the objects it names, so a run killed at any
moment leaves at most unreferenced objects. A run hands its writes to one background thread (later), in order, so
the scheduler does not wait on them between tasks nor the next stage on a stage's copies; the run drains it before
it ends (drain), also when it is interrupted. The cache is bounded (max_bytes): the entries used least recently go
first (`acqlib gc`, and after every run).
"""
from __future__ import annotations

import hashlib
import json
import os
import pickle
import shutil
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from pipeline import fs, store

CACHE_DIR = ".acqlib-cache"
DEFAULT_MAX_BYTES = 2 * 1024 ** 3


def key(stage: str, code: str, params: dict, inputs: dict) -> str:
    """The hash of what makes a stage's outputs."""
    text = json.dumps({"stage": stage, "code": code, "params": params, "inputs": inputs}, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def task_key(stage_key: str, keys: list) -> str:
    """A task of a stage run: the stage's key and the fan-out keys the task holds."""
    return hashlib.sha256(json.dumps([stage_key, [str(k) for k in keys]]).encode()).hexdigest()[:32]


class RunCache:
    def __init__(self, data_root: Path, max_bytes: int = DEFAULT_MAX_BYTES):
        self.root = fs.path(data_root) / CACHE_DIR
        self.max_bytes = int(max_bytes)
        self._listed: dict[str, set[str]] = {}   # stage key -> its task results on an object store (_stored_tasks)
        self._writer = None   # the background thread of `later`, while it has work
        self._pending = []

    # --- writes in the background

    def later(self, fn, *args) -> None:
        """fn(*args) on this cache's one background thread, after every write handed over before it."""
        if self._writer is None:
            self._writer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="run-cache")
        self._pending.append(self._writer.submit(fn, *args))

    def drain(self) -> list[BaseException]:
        """Wait for every write handed to `later`; the errors they raised (a write that failed loses only what the
        cache would have kept: the artifacts are committed already)."""
        errors = [e for e in (f.exception() for f in self._pending) if e is not None]
        self._pending = []
        if self._writer is not None:
            self._writer.shutdown(wait=True)
            self._writer = None
        return errors

    # --- stage runs

    def _object(self, digest: str) -> Path:
        return self.root / "objects" / digest[:2] / digest

    def _entry(self, k: str) -> Path:
        return self.root / "runs" / f"{k}.json"

    def get(self, k: str) -> dict | None:
        """The cached run with key k, when it and every object it names exist; it counts as used now."""
        path = self._entry(k)
        try:
            entry = json.loads(path.read_text())
        except (OSError, ValueError):
            return None
        if not all(self._object(d).is_file() for d in entry.get("objects", {}).values()):
            return None
        if not fs.is_remote(path):
            os.utime(path)   # least recently used goes first (an object store: by when it was written)
        return entry

    def put(self, k: str, entry: dict, paths: dict[str, tuple[Path, str]]) -> bool:
        """Keep a stage run: entry (JSON), paths = {name: (file, its sha256)}. A file whose bytes no longer hash to
        what was recorded (edited meanwhile) makes the run uncacheable: nothing is kept. On an object store a file
        in the same store is copied by the store itself (one request, no bytes through this process); its hash is
        checked when it is read back (read, at restore), where a damaged object makes the run a miss."""
        objects = {}
        stored = self._stored_objects() if fs.is_remote(self.root) else None
        copies = []   # (source, object) pairs the store copies itself
        for name, (path, digest) in paths.items():
            target = self._object(digest)
            objects[name] = digest
            if (digest in stored) if stored is not None else target.is_file():
                continue   # kept already
            source = fs.path(path)
            if stored is not None and fs.is_remote(source) and source.fs is self.root.fs:
                copies.append((source, target))
            else:
                try:
                    data = source.read_bytes()
                except OSError:
                    return False
                if store.sha256(data) != digest:
                    return False
                store.write_atomic(target, data)
            if stored is not None:
                stored.add(digest)
        if copies and not _copy_within(self.root.fs, copies):
            return False
        store.write_atomic(self._entry(k), json.dumps({**entry, "objects": objects}, sort_keys=True).encode())
        return True

    def _stored_objects(self) -> set[str]:
        """The objects kept on an object store, from one recursive listing (asking for each absent object costs a
        HEAD and a listing on S3)."""
        folder = fs.fresh(self.root / "objects")
        try:
            return {name.rpartition("/")[2] for name in folder.fs.find(folder.path)}
        except (FileNotFoundError, OSError):
            return set()

    def read(self, digest: str) -> bytes | None:
        """An object's bytes, checked against its name (None if missing or damaged)."""
        try:
            data = self._object(digest).read_bytes()
        except OSError:
            return None
        return data if store.sha256(data) == digest else None

    # --- the tasks of a fanned-out stage

    def _tasks(self, stage_key: str) -> Path:
        return self.root / "tasks" / stage_key

    def task_get(self, stage_key: str, tkey: str):
        path = self._tasks(stage_key) / f"{tkey}.pkl"
        try:
            if fs.is_remote(path):
                if path.name not in self._stored_tasks(stage_key):
                    return None
                return pickle.loads(fs.cat(path.fs, path.path))   # one GET
            return pickle.loads(path.read_bytes())
        except (OSError, pickle.UnpicklingError, EOFError, AttributeError, ImportError):
            return None

    def _stored_tasks(self, stage_key: str) -> set[str]:
        """The task results of a stage run on an object store, from one listing of its folder made when first asked
        (asking for each absent task costs a HEAD and a listing on S3). A task kept after that listing counts
        too (task_put adds it); one deleted since is read as absent. Nothing but a needless rerun can follow."""
        found = self._listed.get(stage_key)
        if found is None:
            folder = fs.fresh(self._tasks(stage_key))
            try:
                found = {name.rpartition("/")[2] for name in folder.fs.ls(folder.path, detail=False)}
            except (FileNotFoundError, OSError):
                found = set()
            self._listed[stage_key] = found
        return found

    def task_put(self, stage_key: str, tkey: str, result) -> None:
        """Keep a finished task's result (pickled now, written in the background: later)."""
        self.later(self._task_write, stage_key, tkey, pickle.dumps(result, protocol=5))

    def _task_write(self, stage_key: str, tkey: str, data: bytes) -> None:
        store.write_atomic(self._tasks(stage_key) / f"{tkey}.pkl", data)
        self._listed.get(stage_key, set()).add(f"{tkey}.pkl")

    def tasks_done(self, stage_key: str) -> None:
        """Drop a stage run's task results once the whole run is kept."""
        _rmtree(self._tasks(stage_key))
        self._listed.pop(stage_key, None)

    # --- size

    def _files(self) -> dict[str, tuple[int, float]]:
        """Every file of the cache: {path relative to it (posix): (size, modification time)}. On an object store
        from one recursive listing (a stat each would be a request each)."""
        if fs.is_remote(self.root):
            folder = fs.fresh(self.root)
            base = folder.path.rstrip("/")
            try:
                found = folder.fs.find(base, detail=True)
            except (FileNotFoundError, OSError):
                return {}
            return {name[len(base):].strip("/"): (int(info.get("size") or 0), _stamp_time(info))
                    for name, info in found.items() if info.get("type") == "file"}
        if not self.root.is_dir():
            return {}
        out = {}
        for p in self.root.rglob("*"):
            if p.is_file():
                st = p.stat()
                out[p.relative_to(self.root).as_posix()] = (st.st_size, st.st_mtime_ns)
        return out

    def usage(self) -> dict:
        files = self._files()
        return {"bytes": sum(size for size, _ in files.values()),
                "runs": sum(1 for rel in files if rel.startswith("runs/") and rel.endswith(".json"))}

    def gc(self, max_bytes: int | None = None, keep: set[str] = frozenset()) -> dict:
        """Evict the least recently used runs until the cache holds at most max_bytes (default: its limit), then delete
        objects no run names and task results of runs that are not resumable any more (none are kept across a gc
        with max_bytes 0). keep: object hashes never deleted (the live artifacts need none, but a caller may ask).
        Returns {"removed_runs", "freed_bytes", "bytes"}."""
        limit = self.max_bytes if max_bytes is None else int(max_bytes)
        files = self._files()
        before = sum(size for size, _ in files.values())
        entries = sorted((rel for rel in files if rel.startswith("runs/") and rel.endswith(".json")),
                         key=lambda rel: (files[rel][1], rel))
        named = {}
        for rel in entries:
            try:
                named[rel] = set(json.loads((self.root / rel).read_text()).get("objects", {}).values())
            except (OSError, ValueError):
                named[rel] = set()
        sizes = {rel.rpartition("/")[2]: size for rel, (size, _) in files.items()
                 if rel.startswith("objects/") and rel.count("/") == 2}
        task_bytes = sum(size for rel, (size, _) in files.items() if rel.startswith("tasks/"))
        if limit <= 0 and any(rel.startswith("tasks/") for rel in files):
            _rmtree(self.root / "tasks")
            task_bytes = 0

        def total(live):
            used = set().union(*(named[r] for r in live)) if live else set()
            return sum(sizes.get(d, 0) for d in used) + task_bytes

        live = list(entries)
        removed = 0
        while live and total(live) > limit:
            victim = live.pop(0)
            (self.root / victim).unlink(missing_ok=True)
            removed += 1
        used = set().union(*(named[r] for r in live)) if live else set()
        for digest in sizes:
            if digest not in used and digest not in keep:
                self._object(digest).unlink(missing_ok=True)
        after = self.usage()["bytes"]
        return {"removed_runs": removed, "freed_bytes": before - after, "bytes": after}


def _stamp_time(info: dict) -> float:
    """An object's modification time, for least-recently-used order (its LastModified)."""
    t = info.get("LastModified") or info.get("mtime") or info.get("created") or 0
    return t.timestamp() if hasattr(t, "timestamp") else float(t or 0)


def _copy_within(filesystem, copies: list) -> bool:
    """Server-side copies of objects within one store, all in one batched call (s3fs: CopyObject, concurrently).
    Each source's folder is listed first, so the size the copy asks for comes from that listing, not a HEAD each."""
    for folder in {src.parent.path for src, _ in copies}:
        try:
            filesystem.ls(folder, detail=True, refresh=True)
        except (FileNotFoundError, OSError):
            return False
    try:
        filesystem.copy([src.path for src, _ in copies], [dst.path for _, dst in copies])
    except (FileNotFoundError, OSError):
        return False
    for _, dst in copies:   # as write_atomic does for what it puts
        filesystem.invalidate_cache(dst.path)
    return True


def _rmtree(p) -> None:
    if fs.is_remote(p):
        try:
            p.fs.rm(p.path, recursive=True)
        except (FileNotFoundError, OSError):
            pass
        return
    shutil.rmtree(p, ignore_errors=True)
