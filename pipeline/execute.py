"""Fan-out of per-trial (per-key) work with dask: local processes by default, or a running dask.distributed cluster.

Results come back in input order whatever the scheduler, so artifacts do not depend on how the work was spread.
"""
from __future__ import annotations

import sys
import threading
import time


def _duration(seconds: float) -> str:
    seconds = int(round(seconds))
    return f"{seconds // 3600}:{seconds // 60 % 60:02d}:{seconds % 60:02d}" if seconds >= 3600 else \
        f"{seconds // 60}:{seconds % 60:02d}"


class Progress:
    """Progress of a fan-out: on a terminal one status line, done/total, rate and ETA, redrawn as units finish; in a
    log or a notebook (not a terminal) a line whenever another 10% is done or 30 s have passed since the last line, once
the work has taken QUIET_SECONDS, and (heartbeat) a line every 30 s while a long task runs and nothing finishes.
    done_before: units already done (taken from the run cache) when it starts; they count as done, not in the rate."""

    EVERY_FRACTION = 0.1
    EVERY_SECONDS = 30.0
    QUIET_SECONDS = 3.0   # no lines in a log for work that is over this soon (the stage's "done" line says it all)

    def __init__(self, label: str, total: int, stream=None, done_before: int = 0, clock=time.perf_counter):
        self.label, self.total, self.done, self.before = label, total, done_before, done_before
        self.stream = stream or sys.stderr
        self.live = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.clock = clock
        self.t0 = self._last_time = clock()
        self._last_done = done_before
        self.lines = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._beats: threading.Thread | None = None

    def text(self) -> str:
        elapsed = max(self.clock() - self.t0, 1e-9)
        ran = self.done - self.before
        rate = ran / elapsed
        pct = 100.0 * self.done / self.total if self.total else 100.0
        eta = f", ETA {_duration((self.total - self.done) / rate)}" if ran and self.done < self.total else ""
        return (f"{self.label}: {self.done}/{self.total} ({pct:.0f}%), {rate:.2f}/s, "
                f"{_duration(elapsed)} elapsed{eta}")

    def step(self, n: int = 1) -> None:
        with self._lock:
            self._step(n)

    def _step(self, n: int) -> None:
        self.done += n
        if self.live:
            self.stream.write(f"\r  {self.text()}   ")
            self.stream.flush()
            return
        now = self.clock()
        tenth = max(1, int(self.total * self.EVERY_FRACTION))
        if now - self.t0 < self.QUIET_SECONDS:
            return
        if (self.done // tenth > self._last_done // tenth or now - self._last_time >= self.EVERY_SECONDS
                or self.done == self.total):
            self.stream.write(f"  {self.text()}\n")
            self.stream.flush()
            self._last_time, self._last_done = now, self.done
            self.lines += 1

    def beat(self) -> None:
        """In a log: a line when none came for EVERY_SECONDS (the last tasks of a stage can run for minutes)."""
        with self._lock:
            now = self.clock()
            if (not self.live and now - self.t0 >= self.QUIET_SECONDS and now - self._last_time >= self.EVERY_SECONDS
                    and self.done < self.total):
                self.stream.write(f"  {self.text()}\n")
                self.stream.flush()
                self._last_time = now
                self.lines += 1

    def start_heartbeat(self, every: float = 5.0) -> None:
        """beat() from a daemon thread every `every` seconds until close() (a log only: a terminal's line stays)."""
        if not self.live and self._beats is None:
            def loop():
                while not self._stop.wait(every):
                    self.beat()
            self._beats = threading.Thread(target=loop, name="acqlib-progress", daemon=True)
            self._beats.start()

    def close(self) -> None:
        self._stop.set()
        if self._beats is not None:
            self._beats.join()
        if self.live:
            self.stream.write("\n")
            self.stream.flush()


def _dask_progress(progress: Progress, sizes: dict, index: dict, keep):
    """A dask callback that hands each finished task's result to keep(i, result) and steps the progress line (dask
    is imported only when a run uses it: the in-process scheduler never does)."""
    from dask.diagnostics import Callback

    class _DaskProgress(Callback):
        def _posttask(self, key, result, dsk, state, worker_id):
            if key in sizes:
                keep(index[key], result)
                progress.step(sizes[key])

    return _DaskProgress()


class Executor:
    """Where fan-out work runs. scheduler: None (local processes), "synchronous", or a dask.distributed address."""

    def __init__(self, scheduler: str | None = None, workers: int | None = None):
        self.scheduler, self.workers = scheduler, workers
        self._client = None
        self._pool = None

    @property
    def description(self) -> str:
        if self.scheduler and self.scheduler not in ("synchronous", "processes", "threads"):
            return f"distributed:{self.scheduler}"
        if self.workers == 1 or self.scheduler == "synchronous":
            return "synchronous"
        return f"processes:{self.workers or 'auto'}"

    def client(self):
        if self._client is None:
            from distributed import Client
            self._client = Client(self.scheduler)
        return self._client

    def pool(self):
        """One process pool for the whole run: workers start (and import the stages) once, not once per stage."""
        if self._pool is None:
            import multiprocessing
            import os
            from concurrent.futures import ProcessPoolExecutor

            import dask
            ctx = multiprocessing.get_context(dask.config.get("multiprocessing.context", "spawn"))
            self._pool = ProcessPoolExecutor(self.workers or os.cpu_count() or 1, mp_context=ctx)
        return self._pool

    def map(self, func, items: list, label: str = "tasks", sizes: list[int] | None = None, on_result=None,
            done_before: int = 0, total: int | None = None) -> list:
        """[func(item) for item in items], in parallel, in order. sizes: how many units (trials) each item holds, so
        progress counts trials when a task is a chunk of them. on_result(i, result) is called in this process as
        each item finishes (the run cache keeps it). done_before / total: units done before (resumed) and in all."""
        sizes = sizes or [1] * len(items)
        progress = Progress(label, total if total is not None else sum(sizes), done_before=done_before)
        keep = on_result or (lambda i, r: None)
        progress.start_heartbeat()
        try:
            desc = self.description
            if not items:
                return []
            if desc.startswith("distributed:"):
                from distributed import as_completed
                client = self.client()
                futures = client.map(func, items, pure=False)
                size = {f.key: n for f, n in zip(futures, sizes)}
                index = {f.key: i for i, f in enumerate(futures)}
                for done in as_completed(futures):
                    if on_result is not None and done.status == "finished":
                        keep(index[done.key], done.result())
                    progress.step(size[done.key])
                return client.gather(futures)
            if desc == "synchronous":   # in order, in this process, as dask's synchronous scheduler runs them, but
                results = []            # without its graph and its import of dask.distributed (~0.1-0.2 s a run)
                for i, (item, n) in enumerate(zip(items, sizes)):
                    results.append(func(item))
                    keep(i, results[-1])
                    progress.step(n)
                return results
            import dask
            tasks = [dask.delayed(func, pure=False)(item) for item in items]
            with _dask_progress(progress, {t.key: n for t, n in zip(tasks, sizes)},
                                {t.key: i for i, t in enumerate(tasks)}, keep):
                return list(dask.compute(*tasks, scheduler="processes", pool=self.pool()))
        finally:
            progress.close()

    def close(self) -> None:
        if self._client is not None:
            self._client.close()
            self._client = None
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None
