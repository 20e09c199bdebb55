"""Dataset kinds: what an artifact name is on disk, and how it is loaded, saved and hashed.

The catalog (pipeline/catalog.py) maps every name to one of these, and the runner and notebooks both go through it:

    Table        a Parquet table, {root}/{name}.parquet: every stage output, and each stage's exclusion rows
    Exclusions   the exclusion tables of several stages, joined in stage order (the name "exclusions")
    Files        files by relative path, each under the root of its prefix (a stage's declared files: "reports/..."
                 under the reports root, everything else under the artifact root)
    FileTable    a folder of files read as one table, a row per file (the optional instance masks)
    DirectorySource  a folder read through a reader module; a stage that fans out over it gets one discovered
                 item per key, read on the worker that runs it
    CsvTable     a CSV of strings with required columns
    CsvImport    a CSV in an outside format, converted by a function of the stage package; as an import it stands
                 in for a table a stage would make
(The stage package's SOURCES table says which of its inputs is which kind: pipeline/sources.py.)

`hash(cache)` takes the run's store.HashCache (content hashes remembered by stat and kept in the lock file); without
one a file is hashed from its bytes. `save` writes atomically and only when the bytes changed (store.write_if_changed),
and returns the content hash. A kind that cannot be written (recordings, an import) says so.
"""
from __future__ import annotations

import hashlib
import os
from pathlib import Path

import pandas as pd

from pipeline import fs, store


class DatasetError(Exception):
    """A dataset that cannot be read as configured (a missing folder or file, a missing column); names the path.
    details: further lines for the user (what was found instead), printed under the message."""

    def __init__(self, message: str, details: list[str] | None = None):
        super().__init__(message)
        self.details = list(details or [])


def _cache(cache):
    return cache if cache is not None else store.HashCache({})


def walk(root: Path):
    """Every non-hidden regular file under root, following symlinked folders (each real folder once)."""
    if fs.is_remote(fs.path(root)):
        root = fs.path(root)
        for folder, entries in sorted(fs.listing(root).items()):
            if not any(b.startswith(".") for b in folder.split("/") if b):
                yield from (root / folder / n if folder else root / n for n, is_dir, _ in entries
                            if not is_dir and not n.startswith("."))
        return
    seen = set()
    for folder, dirs, names in os.walk(root, followlinks=True):
        real = os.path.realpath(folder)
        if real in seen:
            dirs[:] = []
            continue
        seen.add(real)
        dirs[:] = sorted(d for d in dirs if not d.startswith("."))
        for n in sorted(names):
            if not n.startswith(".") and os.path.isfile(os.path.join(folder, n)):
                yield Path(folder) / n


def tree_hash(root: Path, cache=None, files: list[str] | None = None, snapshot: bool = False) -> str:
    """Hash of the relative paths and contents of `files` under root (default: every non-hidden file below it,
    symlinked folders followed). A listed path that is missing or not a regular file hashes as what it is.
    On an object store each object's identity comes from one listing of root (snapshot: the run's, fs.listing)."""
    cache, root = _cache(cache), fs.path(root)
    h = hashlib.sha256()
    if files is None:
        files = sorted(str(p.relative_to(root)) for p in walk(root))
    if fs.is_remote(root):
        found = {f"{folder}/{n}" if folder else n: (m if not is_dir else {"type": "directory"})
                 for folder, entries in fs.listing(root, snapshot=snapshot).items() for n, is_dir, m in entries}
        base = str(root).rstrip("/")
        for rel in files:
            h.update(rel.encode())
            h.update((cache.identity(f"{base}/{rel}", found.get(rel)) or "missing").encode())
        return h.hexdigest()
    base = os.path.abspath(root)   # the cache key of base/rel is then base + "/" + rel (no call per file)
    for rel in files:   # strings, not Paths: this loop runs once for every file of the dataset
        h.update(rel.encode())
        path = f"{base}/{rel}"
        h.update((cache.local(path, path) or "missing").encode())
    return h.hexdigest()


class Dataset:
    """What every kind has. check(): raise DatasetError now if load() could not work (before a run writes anything).
    code_modules(): modules whose code decides what load() returns, beyond the reading stage's own (its code hash)."""

    def check(self) -> None:
        pass

    def warnings(self) -> list[str]:
        """Problems worth saying before a stage reads it (that do not stop the run)."""
        return []

    def code_modules(self) -> list[str]:
        return []

    def save(self, data) -> str:
        raise DatasetError(f"{self} is read, never written by the pipeline")


class Table(Dataset):
    """A Parquet table (deterministic encoding: store.parquet_bytes).

    written: the run's record of the tables it saved ({path: (file stamp, Arrow table)}, Catalog.written). A table
    saved in this run and not touched since (the same store.stamp) is loaded from the Arrow table it was encoded
    from instead of being read back and decoded (for the 70 MB images table, ~1 s); Parquet keeps the Arrow schema,
    so both give the same DataFrame, dtypes included (tests/test_catalog.py checks it)."""

    def __init__(self, path: Path, written: dict | None = None):
        self.path = fs.path(path)
        self.written = written

    def __repr__(self) -> str:
        return f"Table({self.path})"

    def exists(self) -> bool:
        return self.path.exists()

    def load(self, columns: list[str] | None = None) -> pd.DataFrame:
        """The table, or only `columns` of it (read from the file alone: a count or a key column costs little)."""
        hit = self.written.get(self.path) if self.written is not None else None
        if hit is not None and hit[0] == store.stamp(self.path):
            return (hit[1].select(columns) if columns else hit[1]).to_pandas()
        return store.read_table(self.path, columns)

    def save(self, df: pd.DataFrame) -> str:
        table = store.arrow_table(df)
        digest = store.write_if_changed(self.path, store.parquet_bytes(table))[0]
        if self.written is not None:
            self.written[self.path] = (store.stamp(self.path), table)
        index = self.path.parent / self.path.stem / store.PARTS_INDEX   # the partitioned form it replaces, if any
        if self.path.parent.name != "exclusions" and index.exists():
            index.unlink()
        return digest

    def hash(self, cache=None) -> str | None:
        """None when the file does not exist."""
        return _cache(cache)(self.path)


class PartitionedTable(Dataset):
    """A table kept as parts, {root}/{name}/: one Parquet file per fan-out task, written by the worker that ran it
    (store.write_part: named by position and content hash, never overwritten), and the index _parts.json (the parts
    in key order, each with its sha256, rows and the fan-out keys it holds), written last by the driver: the index
    is the commit. A part the index does not name (left by an interrupted run) counts for nothing and is removed at
    the next commit. load() joins the parts in index order into the one DataFrame a single table would give;
    load(partition=KEY) reads only the parts that hold KEY, and only KEY's rows."""

    def __init__(self, folder: Path, index: dict | None = None):
        self.folder = fs.path(folder)
        self.path = self.folder / store.PARTS_INDEX
        self._given = index   # the index as the driver read it (a task's Parts): not read again
        self._index = None    # (stamp, index) of the index as last read

    def __repr__(self) -> str:
        return f"PartitionedTable({self.folder})"

    def exists(self) -> bool:
        return self.path.exists()

    def index(self) -> dict:
        if self._given is not None:
            return self._given
        stamp_ = store.stamp(self.path)
        if self._index is None or self._index[0] != stamp_:
            import json
            self._index = (stamp_, json.loads(self.path.read_bytes()))
        return self._index[1]

    @property
    def key(self) -> str | None:
        return self.index().get("key")

    def keys(self) -> list:
        """Every key the table holds, sorted (from the index: no part is read)."""
        return sorted({k for p in self.index()["parts"] for k in (p.get("keys") or [])})

    def parts_for(self, keys) -> list[dict]:
        """The index entries of the parts that hold any of `keys` (in index order)."""
        want = set(keys)
        return [p for p in self.index()["parts"] if want.intersection(p.get("keys") or [])]

    def arrow(self, columns: list[str] | None = None, keys=None):
        """The parts (all, or those holding `keys`, only those keys' rows) as one Arrow table. Parts whose column
        types differ only where one part's column is all null are unified (pyarrow's type promotion)."""
        import pyarrow as pa
        import pyarrow.compute as pc
        parts = self.index()["parts"] if keys is None else self.parts_for(keys)
        # zero-row parts exist only when the table has no row at all (one part, for the schema)
        # a part holds one fan-out task's keys: read whole from a store in one request (store.read_arrow)
        tables = [store.read_arrow(self.folder / p["file"], columns, small=True) for p in parts] or \
            [store.read_arrow(self.folder / self.index()["parts"][0]["file"], columns, small=True).slice(0, 0)]
        if keys is not None and self.key:
            keep = pa.array(list(keys))
            tables = [t.filter(pc.is_in(t[self.key], value_set=keep.cast(t.column(self.key).type)))
                      for t in tables]
        return pa.concat_tables(tables, promote_options="default") if len(tables) > 1 else tables[0]

    def load(self, columns: list[str] | None = None, partition=None, keys=None) -> pd.DataFrame:
        """The table as one DataFrame (or only `columns`); partition=KEY: only that key's rows, keys=[...]: those
        keys' rows, reading only the parts that hold them."""
        if partition is not None:
            keys = [partition]
        df = self.arrow(columns, keys).to_pandas()
        return df.reindex(columns=columns) if columns else df

    def save(self, df: pd.DataFrame) -> str:
        """The whole table saved by the driver as one part (an import, or a stage whose every key was excluded)."""
        return self.commit([store.write_part(self.folder, 0, df, None)], None)

    def commit(self, parts: list[dict], key: str | None) -> str:
        """Write the index naming these parts (already written), then remove the parts it does not name and the
        single-file form of the table; the index's hash."""
        data = store.index_bytes(parts, key)
        digest = store.write_if_changed(self.path, data)[0]
        self._index = None
        self.remove_unnamed({p["file"] for p in parts})
        single = self.folder.parent / f"{self.folder.name}.parquet"
        if single.exists():
            single.unlink()
        return digest

    def remove_unnamed(self, named: set) -> None:
        listing = self.folder.iterdir() if self.folder.is_dir() else []
        for p in [p for p in listing if p.name.startswith("part-") and p.name not in named]:
            p.unlink()

    def part_paths(self) -> dict:
        """{path: sha256} of every part the index names."""
        return {self.folder / p["file"]: p["sha256"] for p in self.index()["parts"]}

    def hash(self, cache=None) -> str | None:
        """The index's hash (it names every part's sha256), when every part it names is still what it records (each
        part's hash from the stat cache, read only when its stat changed); None without an index."""
        cache = _cache(cache)
        if (written := cache.table_written(self.folder)) is not None:   # committed by this run (HashCache.written)
            return written
        if fs.is_remote(self.folder):   # one listing: the index's and every part's info come from it
            try:
                fs.fresh(self.folder).fs.ls(self.folder.path, detail=True)
            except FileNotFoundError:
                return None
        digest = cache(self.path)
        if digest is None:
            return None
        if fs.is_remote(self.folder):
            for path, sha in self.part_paths().items():
                if cache(path) != sha:
                    return f"modified:{digest}"
            return digest
        folder = os.path.abspath(self.folder)   # strings: a large table has hundreds of parts, checked every run
        for p in self.index()["parts"]:
            path = f"{folder}/{p['file']}"
            if cache.local(path, path) != p["sha256"]:
                return f"modified:{digest}"
        return digest


class Exclusions(Dataset):
    """The exclusion rows of several stages (one Table each), joined in the order given; a missing table is a
    stage that has not run yet. A view: each stage's rows are saved to its own Table."""

    def __init__(self, parts: list[Table]):
        self.parts = list(parts)

    def __repr__(self) -> str:
        return f"the exclusion rows of {len(self.parts)} stage(s)"

    def exists(self) -> bool:
        return any(t.exists() for t in self.parts)

    def load(self, columns: list[str] | None = None) -> pd.DataFrame:
        from pipeline.fanout import concat
        parts = [t.load(columns) for t in self.parts if t.exists()]
        # every part has the same columns (runner.keyed_exclusions), so none need declaring here
        return concat(parts).reindex(columns=columns or (list(parts[0].columns) if parts else []))

    def hash(self, cache=None) -> str:
        return store.sha256("".join(t.hash(cache) or "missing" for t in self.parts).encode())


class Files(Dataset):
    """Files by relative path. A path goes under the root of the longest prefix it starts with ({"": data,
    "reports/": reports}: "reports/library.html" -> reports/library.html, "library/x.yaml" -> data/library/x.yaml)."""

    def __init__(self, roots: dict[str, Path]):
        self.roots = {prefix: fs.path(root) for prefix, root in roots.items()}

    def path(self, rel: str) -> Path:
        prefix = max((p for p in self.roots if rel.startswith(p)), key=len, default=None)
        if prefix is None:
            raise DatasetError(f"no root for file {rel!r} (roots: {', '.join(map(repr, self.roots))})")
        return self.roots[prefix] / rel[len(prefix):]

    def load(self, rels) -> dict[str, bytes]:
        return {rel: self.path(rel).read_bytes() for rel in rels}

    def save(self, files: dict[str, bytes]) -> dict[str, str]:
        """{rel: content hash}, in the order given."""
        return {rel: store.write_if_changed(self.path(rel), data)[0] for rel, data in files.items()}

    def hash(self, rel: str, cache=None) -> str | None:
        return _cache(cache)(self.path(rel))

    def remove(self, rel: str, digest: str, cache=None) -> bool:
        """Delete the file if it still holds exactly `digest` (what was written), so nobody's edit is lost."""
        if self.hash(rel, cache) != digest:
            return False
        self.path(rel).unlink()
        if cache is not None:
            cache.forget(self.path(rel))
        return True

    def leftovers(self) -> list[Path]:
        """Half-written temporary files of an interrupted write (store.write_atomic names them .NAME.*.tmp); an object
        store has none (an object is put whole)."""
        roots = dict.fromkeys(r for r in self.roots.values() if not fs.is_remote(r) and r.is_dir())
        return sorted(dict.fromkeys(p for r in roots for p in r.rglob(".*.tmp")))


class FileTable(Dataset):
    """A folder of files (`pattern`, searched recursively) as one table: `key` = the path relative to the folder
    without its suffix, `column` = the bytes. No folder (None) is an empty table."""

    def __init__(self, root: Path | None, pattern: str = "*", key: str = "key", column: str = "data"):
        self.root = fs.path(root) if root else None
        self.pattern, self.key, self.column = pattern, key, column
        self._digest = None

    def load(self) -> pd.DataFrame:
        rows = []
        if self.root:
            for p in sorted(self.root.rglob(self.pattern)):
                rows.append({self.key: str(p.relative_to(self.root).with_suffix("")), self.column: p.read_bytes()})
        return pd.DataFrame(rows, columns=[self.key, self.column])

    def save(self, df: pd.DataFrame) -> str:
        if self.root is None:
            raise DatasetError("no folder to write the files to")
        suffix = self.pattern.rpartition("*")[2]
        for key, data in zip(df[self.key], df[self.column]):
            store.write_if_changed(self.root / f"{key}{suffix}", bytes(data))
        self._digest = None
        return self.hash()

    def hash(self, cache=None) -> str:
        """Of every file in the folder (remembered for the run); "none" without a folder."""
        if self._digest is None:
            self._digest = tree_hash(self.root, cache) if self.root else "none"
        return self._digest


class DirectorySource(Dataset):
    """A folder of inputs read through a reader module (a source of kind "directory", pipeline/sources.py): the
    module has discover(dir) -> the items found (one fan-out key each; fanout.run_sources reads them on the
    workers), read(item, params) -> an item's tables, input_files(dir) -> every file discovery and read look at (the
    hash covers exactly these), any_found(dir) (a listing, no file opened), and optionally explain(dir) -> what was
    found instead and why it does not fit, dataset_problems(dir) -> problems of the whole folder, WHAT (what its
    items are called) and EXPECTED (what the folder should hold)."""

    def __init__(self, root: Path, reader: str, name: str = "input"):
        self.root, self.reader_name, self.name = fs.path(root), reader, name
        self._digest = None

    def __repr__(self) -> str:
        return f"{getattr(self.reader(), 'WHAT', self.name)} {self.root}"

    def reader(self):
        from pipeline import graph
        return graph.resolve(self.reader_name)

    def _require_dir(self) -> None:
        if not self.root.is_dir():
            raise DatasetError(f"{self.name} directory {self.root} does not exist")

    def check(self) -> None:
        self._require_dir()
        reader = self.reader()
        if not reader.any_found(self.root):
            found = reader.explain(self.root) if hasattr(reader, "explain") else []
            expected = getattr(reader, "EXPECTED", "")
            raise DatasetError(f"no {getattr(reader, 'WHAT', 'inputs')} found under {self.root}"
                               f"{f' (expected {expected})' if expected else ''}; nothing was changed"
                               f"{'. Found:' if found else ' (the folder is empty)'}", found)

    def warnings(self) -> list[str]:
        reader = self.reader()
        return reader.dataset_problems(self.root) if self.root.is_dir() and hasattr(reader, "dataset_problems") \
            else []

    def load(self) -> list:
        """The items found, in discovery order (what a stage reading them fans out over)."""
        self._require_dir()
        return self.reader().discover(self.root)

    def hash(self, cache=None) -> str:
        """Of exactly the files the readers read (remembered for the run); "missing" without the directory."""
        if self._digest is None:
            self._digest = (tree_hash(self.root, cache, self.reader().input_files(self.root), snapshot=True)
                            if self.root.is_dir() else "missing")
        return self._digest

    def code_modules(self) -> list[str]:
        """The reader package and every module in it: a change to a reader reruns the stages reading the folder."""
        import importlib
        import pkgutil
        pkg = self.reader()
        names = [pkg.__name__]
        for info in pkgutil.iter_modules(getattr(pkg, "__path__", []), f"{pkg.__name__}."):
            importlib.import_module(info.name)
            names.append(info.name)
        return names


class CsvTable(Dataset):
    """A CSV read as stripped strings (a blank cell must not turn a column into floats: "2.0" would no longer match
    trial 2), `#` lines comments, with required `columns`. A missing file is an error naming `what` it is (`missing`
    says what to do), never a silent empty table."""

    def __init__(self, path: Path, columns: list[str], what: str = "CSV", missing: str = ""):
        self.path, self.columns, self.what, self.missing = fs.path(path), list(columns), what, missing
        self._digest = None

    def load(self) -> pd.DataFrame:
        if not self.path.is_file():
            raise DatasetError(f"{self.what} {self.path} not found{'; ' + self.missing if self.missing else ''}")
        df = pd.read_csv(fs.pandas(self.path), comment="#", dtype=str, keep_default_na=False)
        lacking = [c for c in self.columns if c not in df.columns]
        if lacking:
            raise DatasetError(f"{self.path} lacks column(s) {', '.join(lacking)} (needs {', '.join(self.columns)})")
        return df[self.columns].apply(lambda c: c.str.strip())

    def check(self) -> None:
        self.load()

    def save(self, df: pd.DataFrame) -> str:
        store.write_atomic(self.path, df[self.columns].to_csv(index=False).encode())
        self._digest = None
        return self.hash()

    def hash(self, cache=None) -> str:
        if self._digest is None:
            self._digest = _cache(cache)(self.path) or "missing"
        return self._digest


class CsvImport(Dataset):
    """A CSV in an outside format, turned into a table by `convert` ("module:function" of the stage package) from
    pandas.read_csv's frame (`comment`: the character that starts a comment line, if the format has them). As an
    import it stands in for a table a stage would otherwise make (the runner saves what load() returns as that table
    before any stage runs, and leaves out the stages that make it); as a source it is an input no stage makes (the
    observed robot outcomes). `name` labels it in messages and the manifest."""

    def __init__(self, path: Path, convert: str, name: str | None = None, comment: str | None = None):
        self.path, self.convert, self.name, self.comment = fs.path(path), convert, name or convert, comment
        self._table = None   # read once per run: check() before anything runs, load() when it is used

    def __repr__(self) -> str:
        return f"the {self.name} import {self.path}"

    def check(self) -> None:
        self.load()   # small tables: a malformed one is refused before anything runs

    def load(self) -> pd.DataFrame:
        if self._table is None:
            if not self.path.is_file():
                raise DatasetError(f"{self.name}: {self.path} not found")
            from pipeline import graph
            try:
                self._table = graph.resolve(self.convert)(pd.read_csv(fs.pandas(self.path), comment=self.comment))
            except (ValueError, KeyError, TypeError) as exc:   # the conversion's check of the format
                raise DatasetError(f"{self.name} {self.path}: {exc}") from None
        return self._table.copy()

    def hash(self, cache=None) -> str:
        return _cache(cache)(self.path) or "missing"
