"""Fan-out of per-trial (per-key) work with dask: local processes by default, or a running dask.distributed cluster.

Results come back in input order whatever the scheduler, so artifacts do not depend on how the work was spread.
"""
from __future__ import annotations

import sys
import time


class Progress:
    """One status line on a terminal (nothing when stderr is not a terminal, e.g. in CI logs)."""

    def __init__(self, label: str, total: int, stream=None):
        self.label, self.total, self.done = label, total, 0
        self.stream = stream or sys.stderr
        self.live = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.t0 = time.perf_counter()

    def step(self, n: int = 1) -> None:
        self.done += n
        if self.live:
            rate = self.done / max(time.perf_counter() - self.t0, 1e-9)
            self.stream.write(f"\r  {self.label}: {self.done}/{self.total} ({rate:.1f}/s)   ")
            self.stream.flush()

    def close(self) -> None:
        if self.live:
            self.stream.write("\n")
            self.stream.flush()


def _dask_progress(progress: Progress, sizes: dict):
    """A dask callback that steps the progress line as tasks finish (dask is imported only when a run uses it: the
    in-process scheduler never does)."""
    from dask.diagnostics import Callback

    class _DaskProgress(Callback):
        def _posttask(self, key, result, dsk, state, worker_id):
            if key in sizes:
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

    def map(self, func, items: list, label: str = "tasks", sizes: list[int] | None = None) -> list:
        """[func(item) for item in items], in parallel, in order. sizes: how many units (trials) each item holds, so
        progress counts trials when a task is a chunk of them."""
        sizes = sizes or [1] * len(items)
        progress = Progress(label, sum(sizes))
        try:
            desc = self.description
            if not items:
                return []
            if desc.startswith("distributed:"):
                from distributed import as_completed
                client = self.client()
                futures = client.map(func, items, pure=False)
                size = {f.key: n for f, n in zip(futures, sizes)}
                for done in as_completed(futures):
                    progress.step(size[done.key])
                return client.gather(futures)
            if desc == "synchronous":   # in order, in this process, as dask's synchronous scheduler runs them, but
                results = []            # without its graph and its import of dask.distributed (~0.1-0.2 s a run)
                for item, n in zip(items, sizes):
                    results.append(func(item))
                    progress.step(n)
                return results
            import dask
            tasks = [dask.delayed(func, pure=False)(item) for item in items]
            with _dask_progress(progress, {t.key: n for t, n in zip(tasks, sizes)}):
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
