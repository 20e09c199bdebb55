"""Recordings and artifacts on object storage (issue 27): a real S3-compatible server (moto's standalone server, as
s3fs's own tests use) on a free localhost port, reached through s3fs with dummy credentials and AWS_ENDPOINT_URL as
botocore reads them; fsspec's memory:// filesystem; the local disk. Every artifact must be byte-identical between
them, at 1 and 2 workers, and a dask cluster whose scheduler and workers share no disk with anything must build
them from URLs alone."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import copy_trials
from objectstore import DUMMY, differences, moto_server, stop, upload

N_TRIALS = 10
TARGET = "schema_points"


@pytest.fixture(scope="module")
def s3():
    """The server, its environment set in this process too (s3fs in the driver and in spawned workers reads it)."""
    with moto_server() as env:
        old = {k: os.environ.get(k) for k in env}
        os.environ.update(env)
        import fsspec
        fs = fsspec.filesystem("s3", skip_instance_cache=True)
        fs.mkdir("acqlib-test")
        try:
            yield env
        finally:
            for k, v in old.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
            fsspec.filesystem("s3").clear_instance_cache()


@pytest.fixture(scope="module")
def raw(synth_raw, tmp_path_factory):
    out = tmp_path_factory.mktemp("os") / "raw"
    copy_trials(synth_raw, out, N_TRIALS)
    return out


@pytest.fixture(scope="module")
def local_run(raw, tmp_path_factory):
    """The reference: a run on the local disk, in this process (1 worker)."""
    root = tmp_path_factory.mktemp("local")
    _run(raw, root / "data", workers=1)
    return root / "data"


def _run(raw, data, workers=1, scheduler=None, use_cache=False, overrides=None):
    from pipeline import fs
    from pipeline.runner import RunConfig, Runner
    data = fs.path(str(data))
    cfg = RunConfig(data=data, reports=data / "reports", manifests=data / "manifests", raw=fs.path(str(raw)),
                    workers=workers, scheduler=scheduler, use_cache=use_cache, overrides=overrides)
    return Runner(cfg, log=lambda *a: None).run([TARGET])


def _reader(url_root):
    from pipeline import fs

    def read(rel):
        p = fs.fresh(fs.path(f"{url_root}/{rel}"))
        try:
            return p.read_bytes()
        except FileNotFoundError:
            return None
    return read


def test_memory_roots_match_local_at_1_and_2_workers(raw, local_run):
    """memory:// for the recordings and the artifacts: in-process at 1 worker, and on a 2-worker dask cluster of
    threads (a memory filesystem is one process's)."""
    import fsspec
    from distributed import Client, LocalCluster
    mem = fsspec.filesystem("memory")
    upload(mem, raw, "/it27/raw")
    _run("memory://it27/raw", "memory://it27/w1", workers=1)
    assert differences(local_run, _reader("memory://it27/w1"), str(raw), "memory://it27/raw") == []
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=False, dashboard_address=None) as cluster, \
            Client(cluster):
        _run("memory://it27/raw", "memory://it27/w2", scheduler=cluster.scheduler_address)
    assert differences(local_run, _reader("memory://it27/w2"), str(raw), "memory://it27/raw") == []
    mem.rm("/it27", recursive=True)


def test_mcap_recordings_on_a_store_match_local(tmp_path):
    """The MCAP reader goes through the same layer: MCAP recordings on memory:// give every artifact byte for byte
    as from the local disk (the columns naming a recording aside, which name it by its URL)."""
    import fsspec
    from stages.common.synth import generate, mcap_writer
    cam, trials = generate.generate_trials("small", seed=0)
    local_raw = tmp_path / "mcap"
    for _, tr in zip(range(4), trials):
        mcap_writer.write_trial(local_raw, tr, cam)
    assert len(list(local_raw.rglob("*.mcap"))) == 4
    _run(local_raw, tmp_path / "data", workers=1)
    mem = fsspec.filesystem("memory")
    upload(mem, local_raw, "/it27mcap/raw")
    try:
        record = _run("memory://it27mcap/raw", "memory://it27mcap/data", workers=1)
        assert record["status"] == "ok"
        assert differences(tmp_path / "data", _reader("memory://it27mcap/data"), str(local_raw),
                           "memory://it27mcap/raw") == []
    finally:
        mem.rm("/it27mcap", recursive=True)


def test_s3_roots_match_local_at_1_and_2_workers(s3, raw, local_run, tmp_path):
    import fsspec
    fs = fsspec.filesystem("s3")
    upload(fs, raw, "acqlib-test/w/raw")
    # the local reference at 2 worker processes too
    _run(raw, tmp_path / "local2", workers=2)
    assert differences(local_run, _reader(str(tmp_path / "local2")), str(raw), str(raw)) == []
    for workers in (1, 2):
        record = _run("s3://acqlib-test/w/raw", f"s3://acqlib-test/w/data{workers}", workers=workers)
        assert record["status"] == "ok"
        assert differences(local_run, _reader(f"s3://acqlib-test/w/data{workers}"), str(raw),
                           "s3://acqlib-test/w/raw") == []
    # a second run on the store reads no recording bytes to know nothing changed (ETags and the lock), and does nothing
    again = _run("s3://acqlib-test/w/raw", "s3://acqlib-test/w/data1")
    assert again["executed"] == []
    # an edited recording on the store is seen (a new ETag), and only what depends on it reruns
    key = "acqlib-test/w/raw/camera_intrinsics.csv"
    fs.pipe_file(key, fs.cat_file(key) + b"\n")
    fs.invalidate_cache()
    assert "ingest" in _run("s3://acqlib-test/w/raw", "s3://acqlib-test/w/data1")["executed"]


def test_run_cache_on_s3_restores_the_same_bytes(s3, raw, local_run):
    """Going back to parameters already run on a store restores their outputs from the run cache, where each was
    copied by the store itself (CopyObject), and every artifact is again byte for byte the local run's."""
    import fsspec
    fs = fsspec.filesystem("s3")
    upload(fs, raw, "acqlib-test/rc/raw")
    raw_url, data = "s3://acqlib-test/rc/raw", "s3://acqlib-test/rc/data"
    first = _run(raw_url, data, use_cache=True)
    assert first["status"] == "ok" and "exclude" in first["executed"]
    objects = fs.find("acqlib-test/rc/data/.acqlib-cache/objects")
    assert len(objects) > 10   # the parts of the partitioned tables among them
    changed = _run(raw_url, data, use_cache=True, overrides={"exclude": {"min_rate_fraction": 0.25}})
    assert "exclude" in changed["executed"]
    back = _run(raw_url, data, use_cache=True)
    assert "exclude" in back["restored"] and "exclude" not in back["executed"]
    fs.invalidate_cache()
    assert differences(local_run, _reader(data), str(raw), raw_url) == []


def test_catalog_loads_from_s3(s3, raw, local_run):
    import fsspec
    from pipeline import catalog
    fs = fsspec.filesystem("s3")
    upload(fs, local_run / "trials", "acqlib-test/cat/data/trials")   # a partitioned table: index and parts
    fs.put(str(local_run / "exclusions"), "acqlib-test/cat/data/exclusions", recursive=True)
    fs.invalidate_cache()
    import pandas as pd
    got = catalog.load("trials", "s3://acqlib-test/cat/data")
    whole = catalog.load("trials", local_run)
    pd.testing.assert_frame_equal(got, whole)
    assert "trials" in catalog.list("s3://acqlib-test/cat/data")
    one = whole["trial_id"].iloc[-1]   # one partition, read from the part that holds it
    pd.testing.assert_frame_equal(catalog.load("trials", "s3://acqlib-test/cat/data", partition=one),
                                  whole[whole["trial_id"] == one].reset_index(drop=True))
    with pytest.raises(catalog.CatalogError, match="s3://acqlib-test/cat/data"):
        catalog.load("poses", "s3://acqlib-test/cat/data")
    with pytest.raises(catalog.CatalogError, match="does not exist"):
        catalog.load("trials", "s3://acqlib-test/nothing-here")


def _start(cmd, cwd, env, log):
    return subprocess.Popen(cmd, cwd=cwd, env=env, stdout=log, stderr=subprocess.STDOUT)


def test_cluster_with_no_shared_disk(s3, raw, local_run, tmp_path):
    """A real `dask scheduler` and two `dask worker` processes, each in its own empty directory, and a driver in a
    fourth: the recordings and artifacts only on the S3 server, the local copy of the recordings deleted first."""
    import fsspec
    fs = fsspec.filesystem("s3")
    staged = tmp_path / "staged"
    shutil.copytree(raw, staged)
    upload(fs, staged, "acqlib-test/c/raw")
    shutil.rmtree(staged)   # the only copy of these recordings is on the store now
    env = {k: v for k, v in os.environ.items() if not k.startswith("ACQLIB")}
    env.update(s3)
    bindir = Path(sys.executable).parent
    dask = [str(bindir / "dask")] if (bindir / "dask").exists() else [sys.executable, "-m", "distributed.cli.dask_spec"]
    dirs = {n: tmp_path / n for n in ("scheduler", "worker1", "worker2", "driver")}
    for d in dirs.values():
        d.mkdir()
    sched_file = tmp_path / "scheduler.json"
    procs, logs = [], []
    try:
        log = open(tmp_path / "scheduler.log", "wb")
        logs.append(log)
        procs.append(_start([*dask, "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                             "--scheduler-file", str(sched_file)], dirs["scheduler"], env, log))
        deadline = time.monotonic() + 60
        while not sched_file.exists():
            assert procs[0].poll() is None and time.monotonic() < deadline, (tmp_path / "scheduler.log").read_text()
            time.sleep(0.2)
        time.sleep(0.3)
        address = json.loads(sched_file.read_text())["address"]
        for name in ("worker1", "worker2"):
            log = open(tmp_path / f"{name}.log", "wb")
            logs.append(log)
            procs.append(_start([*dask, "worker", address, "--nworkers", "1", "--nthreads", "1", "--no-dashboard",
                                 "--local-directory", str(dirs[name]), "--name", name], dirs[name], env, log))
        from distributed import Client
        with Client(address, timeout=60) as client:
            client.wait_for_workers(2, timeout=90)
        urls = {"--raw": "s3://acqlib-test/c/raw", "--data": "s3://acqlib-test/c/data",
                "--reports": "s3://acqlib-test/c/reports", "--manifests": "s3://acqlib-test/c/manifests"}
        cmd = [str(bindir / "acqlib") if (bindir / "acqlib").exists() else "acqlib", "run", TARGET,
               *[x for kv in urls.items() for x in kv], "--scheduler", address]
        done = subprocess.run(cmd, cwd=dirs["driver"], env=env, capture_output=True, text=True, timeout=240)
        assert done.returncode == 0, done.stdout + done.stderr
        fs.invalidate_cache()
        assert differences(local_run, _reader("s3://acqlib-test/c/data"), str(raw), "s3://acqlib-test/c/raw") == []
        # the workers and the driver wrote nothing where they ran (nothing but dask's own scratch space)
        for name in ("driver",):
            assert list(dirs[name].iterdir()) == [], name
        for name in ("worker1", "worker2"):
            stray = [p for p in dirs[name].rglob("*") if p.is_file() and "dask-scratch-space" not in str(p)
                     and not p.name.endswith((".lock", ".dirlock"))]
            assert stray == [], stray
        # what the run recorded on the store names no secret
        texts = [fs.cat_file(p).decode() for p in fs.find("acqlib-test/c/manifests")]
        texts.append(fs.cat_file("acqlib-test/c/data/acqlib.lock.json").decode())
        assert texts and all(DUMMY["AWS_SECRET_ACCESS_KEY"] not in t and DUMMY["AWS_ACCESS_KEY_ID"] not in t
                             for t in texts)
        manifest = json.loads(texts[0])
        assert manifest["status"] == "ok" and manifest["raw"] == "s3://acqlib-test/c/raw"
        assert {s["stage"] for s in manifest["stages"] if s.get("ran")} >= {"ingest", "fit_schema"}
        assert not fs.exists("acqlib-test/c/data/.acqlib.run.lock")   # the run lock was released
    finally:
        for p in reversed(procs):
            stop(p)
        for log in logs:
            log.close()


def test_raw_reader_on_a_store_asks_only_for_the_bytes_it_reads(raw, tmp_path, monkeypatch):
    """On a store, a trial is read from what discovery's one listing said (sizes, checksums, the image folder's
    entries): each file read costs one whole-object fetch, no metadata request, and the raw tables are the local
    reader's, also for a trial missing its static transforms, one whose data file is empty and one whose first
    image is damaged."""
    import fsspec
    import pandas as pd
    from stages.common import raw as reader
    local = tmp_path / "raw"
    shutil.copytree(raw, local)
    trials = sorted(p for p in local.glob("subject*/*_wrenches_poses.csv"))
    trials[0].with_name(trials[0].name.replace("wrenches_poses", "static_transforms")).unlink()
    trials[1].write_bytes(b"")
    first = sorted((trials[2].parent / trials[2].name.split("_")[0]).glob("*_rgb.jpg"))[0]
    first.write_bytes(first.read_bytes()[:200])
    mem = fsspec.filesystem("memory")
    upload(mem, local, "/acqlib-reader/raw")
    try:
        found = reader.discover("memory://acqlib-reader/raw")
        fetched = []
        cat = type(mem).cat_file
        monkeypatch.setattr(type(mem), "cat_file", lambda self, p, *a, **k: fetched.append(p) or cat(self, p, *a, **k))
        for name in ("info", "ls", "exists", "isdir", "isfile", "find", "open", "_open"):
            monkeypatch.setattr(type(mem), name, lambda *a, **k: pytest.fail(f"the reader asked the store ({a[1:]})"))
        got = [reader.read(s) for s in found]
        monkeypatch.undo()
        want = [reader.read(s) for s in reader.discover(local)]
        assert len(got) == len(want) == N_TRIALS
        # each trial's two CSVs, first RGB and first depth image once; the intrinsics once a trial here (memory://
        # keeps no checksum; on S3 its ETag identifies it and it is fetched once a process)
        others = [p for p in fetched if not p.endswith("/camera_intrinsics.csv")]
        assert len(others) == len(set(others)) <= 4 * N_TRIALS and len(fetched) - len(others) == N_TRIALS
        for g, w in zip(got, want):
            for name in reader.RAW_TABLES:
                a, b = g[name].copy(), w[name].copy()
                for col in ("file", "path", "ref"):
                    for df in (a, b):
                        if col in df.columns:
                            df[col] = df[col].astype(str).str.replace(str(local), "memory://acqlib-reader/raw")
                pd.testing.assert_frame_equal(a.reset_index(drop=True), b.reset_index(drop=True), check_dtype=True)
        assert any(len(w["raw_problems"]) for w in want)
    finally:
        mem.rm("/acqlib-reader", recursive=True)


def test_a_task_fetches_its_raw_objects_together_and_reads_them_from_memory(raw, tmp_path, monkeypatch):
    """raw.prefetch fetches every object a task's trials will read in one round (fs.cat_many), in copies of the
    sources; read() then asks the store for nothing but the intrinsics (memory:// has no checksum to know them by),
    and gives the tables it gives without the prefetch. An object gone since the listing is left to the reader,
    which excludes the trial as before."""
    import fsspec
    import pandas as pd
    from stages.common import raw as reader
    local = tmp_path / "raw"
    shutil.copytree(raw, local)
    mem = fsspec.filesystem("memory")
    upload(mem, local, "/acqlib-prefetch/raw")
    try:
        found = reader.discover("memory://acqlib-prefetch/raw")
        gone = next(k for k in found[1]["listing"] if k.endswith("_static_transforms.csv"))
        mem.rm(f"/acqlib-prefetch/raw/{gone}")   # after the listing: the store no longer has it
        want = [reader.read(s) for s in found]
        fetched = []
        cat = type(mem).cat_file
        monkeypatch.setattr(type(mem), "cat_file", lambda self, p, *a, **k: fetched.append(p) or cat(self, p, *a, **k))
        ahead = reader.prefetch(found)
        assert all("fetched" not in s for s in found)   # the caller's sources are left as they were
        assert len(fetched) == len(set(fetched)) == 4 * N_TRIALS   # two CSVs, the first RGB and depth image each
        assert sum(len(s["fetched"]) for s in ahead) == 4 * N_TRIALS - 1   # all but the one gone
        fetched.clear()
        got = [reader.read(s) for s in ahead]
        asked = {p.rsplit("/", 1)[1] for p in fetched}
        assert asked == {"camera_intrinsics.csv", gone.rsplit("/")[-1]}   # only those; the gone one fails again
        for g, w in zip(got, want):
            for name in reader.RAW_TABLES:
                pd.testing.assert_frame_equal(g[name], w[name])
        assert len(want[1]["raw_problems"])   # the trial whose file went is excluded, naming it
    finally:
        mem.rm("/acqlib-prefetch", recursive=True)


def test_objects_are_put_and_fetched_concurrently_on_s3(s3):
    """fs.pipe_many puts objects whole in one concurrent round and fs.cat_many fetches them back byte for byte; an
    object that is not there comes back as its error, without failing the others."""
    from pipeline import fs
    objs = {f"s3://acqlib-test/many/obj-{i:02d}": os.urandom(1000 + 37 * i) for i in range(40)}
    fs.pipe_many(objs)
    filesystem = fs.path("s3://acqlib-test/many").fs
    keys = [fs.path(u).path for u in objs] + ["acqlib-test/many/absent"]
    got = fs.cat_many(filesystem, keys)
    assert [got[k] for k in keys[:-1]] == list(objs.values())
    assert isinstance(got["acqlib-test/many/absent"], FileNotFoundError)
    filesystem.rm("acqlib-test/many", recursive=True)
