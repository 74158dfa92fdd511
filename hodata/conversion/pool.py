"""Runs conversion jobs in this process (one worker) or in a pool of forked processes, with one
sample progress bar fed by a shared counter."""

from __future__ import annotations

import multiprocessing as mp
from dataclasses import dataclass
from typing import Callable

from hodata import objects as objects_mod
from hodata.output import OBJECTS, OBJECTS_INFO


@dataclass
class WorkerContext:
    """What every job of a process needs, set once per process by the pool's initializer."""

    source: object  # the dataset Source
    objects: objects_mod.ObjectTable | None
    counter: object = None  # a shared mp.Value of samples done (pool workers)
    on_tick: Callable[[int], object] | None = None  # the progress bar (in-process runs)

    def tick(self, n: int = 1) -> None:
        if self.on_tick is not None:
            self.on_tick(n)
        elif self.counter is not None:
            with self.counter.get_lock():
                self.counter.value += n


_context: WorkerContext | None = None


def context() -> WorkerContext:
    return _context


def ignore_sigint():
    """Pool workers leave Ctrl-C to the main process, which stops them (no trace per worker)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _init_worker(source, objects_dir, counter):
    global _context
    if mp.current_process().name != "MainProcess":
        ignore_sigint()
    table = (objects_mod.ObjectTable.load(objects_dir / OBJECTS, objects_dir / OBJECTS_INFO)
             if objects_dir else None)
    _context = WorkerContext(source, table, counter)


class Runner:
    """Runs jobs in-process (workers=1) or in a process pool, with a sample progress bar."""

    def __init__(self, source, objects_dir, workers, progress):
        self.workers = workers
        self.progress = progress
        self.counter = mp.get_context("fork").Value("q", 0) if workers > 1 else None
        self.pool = None
        if workers > 1:
            self.pool = mp.get_context("fork").Pool(workers, initializer=_init_worker,
                                                    initargs=(source, objects_dir, self.counter))
        else:
            _init_worker(source, objects_dir, None)

    def run(self, fn, jobs, total, desc):
        """Results of ``fn`` over ``jobs`` (an iterable, consumed lazily), in job order."""
        from hodata.progress import progress

        bar = progress(total, desc, "sample", enabled=self.progress)
        results = []
        try:
            if self.pool is None:
                _context.on_tick = bar.update
                results = [fn(job) for job in jobs]
            else:
                with self.counter.get_lock():
                    self.counter.value = 0
                it = self.pool.imap(fn, jobs, chunksize=1)
                while True:
                    try:
                        results.append(it.next(timeout=0.2))
                    except mp.TimeoutError:
                        pass
                    except StopIteration:
                        break
                    bar.update(self.counter.value - bar.n)
                bar.update(self.counter.value - bar.n)
        finally:
            if self.pool is None:
                _context.on_tick = None
            bar.close()
        return results

    def close(self):
        if self.pool is not None:
            self.pool.close()
            self.pool.join()

    def terminate(self):
        if self.pool is not None:
            self.pool.terminate()
            self.pool.join()
