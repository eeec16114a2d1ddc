"""The one job runner: every stage that works in parallel (convert units, label shards, validate shards, overlap
fingerprints) hands it a task and its jobs, and gets (job, result) pairs back as they finish.

A task is a picklable object: `task(job, folder) -> (result, [names of the files it wrote in folder])` and
`task.failure(job, message) -> result` (what a job whose worker died becomes). `folder` is where output files go
(None for a stage that writes none). Where the job runs is RunOptions' business:
- one worker: in this process, in order;
- `executor=local`: a process pool from a fork server with handdata preloaded (workers start in milliseconds,
  nothing is forked from a process that runs threads), at most 2 x workers jobs in flight, so a stage can stream
  its jobs. A worker that dies (a C library crashing on its input) breaks the pool: the jobs it left unfinished
  are run again one at a time, each in a pool of its own, so that the one that kills its worker again becomes
  `task.failure` and the others complete; the remaining jobs go on in a fresh pool;
- `executor=ray`: Ray tasks (handdata.execution.cluster), on the cluster at RunOptions.cluster_address().
Exceptions a task raises (HanddataError under --on-error fail) reach the caller. Progress: a task calls
`report_progress(n)` (rows done) wherever it runs; `run_jobs(..., on_progress=bar.update)` receives them.
"""

from __future__ import annotations

import logging
import multiprocessing
import multiprocessing.context
import multiprocessing.forkserver
from multiprocessing import popen_forkserver, spawn
import queue as queue_module
import signal
import tempfile
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

from handdata.core.options import Executor, RunOptions
from handdata.execution.procs import WORKER_DIED, die_with_parent

log = logging.getLogger(__name__)
IN_FLIGHT_PER_WORKER = 2
PRELOAD = ["handdata.execution.preload"]  # what the fork server imports before it forks a worker (start_workers)

_progress_queue = None  # in a pool worker: where report_progress sends its counts
_local_progress: Callable[[int], None] | None = None  # in this process (one worker): the caller's callback


def report_progress(rows: int) -> None:
    """Count `rows` done, from inside a task, wherever it runs (Ray tasks report through on_done instead)."""
    if _progress_queue is not None:
        _progress_queue.put(rows)
    elif _local_progress is not None:
        _local_progress(rows)


def worker_context() -> multiprocessing.context.BaseContext:
    """A fork server with handdata preloaded (handdata.execution.preload), whose workers do not import the
    caller's `__main__` (see _WorkerProcess)."""
    mp = multiprocessing.get_context("forkserver")
    mp.set_forkserver_preload(list(PRELOAD))
    return _WorkerContext(mp)


class _WorkerPopen(popen_forkserver.Popen):
    """Starts a worker without the caller's `__main__` in its preparation data. multiprocessing re-imports the
    main script in each worker it starts from a fork server (as `__mp_main__`), so a script that calls
    handdata.convert(..., workers=2) at its top level, without `if __name__ == "__main__":`, would run again in
    every worker (which dies: "daemonic processes are not allowed to have children"). A worker needs nothing of
    the caller's script: every task is handdata's own and pickles by reference to handdata's modules."""

    def _launch(self, process_obj) -> None:
        original = spawn.get_preparation_data

        def without_main(name):
            data = original(name)
            data.pop("init_main_from_path", None)
            data.pop("init_main_from_name", None)
            return data

        spawn.get_preparation_data = without_main  # read once by _launch, in this thread
        try:
            super()._launch(process_obj)
        finally:
            spawn.get_preparation_data = original


class _WorkerProcess(multiprocessing.context.ForkServerProcess):
    @staticmethod
    def _Popen(process_obj):
        return _WorkerPopen(process_obj)


class _WorkerContext:
    """The fork-server context, whose Process is _WorkerProcess (ProcessPoolExecutor takes any such object)."""

    def __init__(self, base):
        self._base = base

    def __getattr__(self, name):
        return getattr(self._base, name)

    Process = _WorkerProcess


def start_workers(*preload: str) -> None:
    """Start the fork server now (it imports handdata, and the modules named in `preload`, e.g. the converter of a
    run, while the caller goes on, e.g. with discovery)."""
    PRELOAD.extend(name for name in preload if name not in PRELOAD)
    worker_context()
    multiprocessing.forkserver.ensure_running()


def run_jobs(task: Any, jobs: Iterable, options: RunOptions, *, name: Callable[[Any], str] = str,
             folder: Path | None = None, scratch: Path | None = None,
             on_progress: Callable[[int], None] | None = None,
             on_done: Callable[[Any], None] | None = None, bar: str | None = None,
             total: int | None = None) -> Iterator[tuple[Any, Any]]:
    """Yield (job, result) for every job as it finishes (module docstring). `scratch`: the folder whose files a
    job names and a Ray task must receive as bytes; `on_done(result)` after each job (a Ray task's progress);
    `bar`: with RunOptions.progress, a progress bar of the jobs (`total` of them) under that name."""
    if bar is not None and options.progress:
        from tqdm import tqdm

        with tqdm(total=total, desc=bar, unit="job", dynamic_ncols=True, disable=None) as shown:  # a terminal only
            for pair in run_jobs(task, jobs, options, name=name, folder=folder, scratch=scratch,
                                 on_progress=on_progress, on_done=on_done):
                shown.update(1)
                yield pair
        return
    if options.executor is Executor.ray:
        from handdata.execution.cluster import run_tasks

        if folder is not None:
            yield from run_tasks(task, jobs, name, scratch, folder, options.cluster_address(), on_done=on_done)
            return
        with tempfile.TemporaryDirectory(prefix="handdata-jobs-") as nowhere:  # a stage that writes no files
            yield from run_tasks(task, jobs, name, scratch, Path(nowhere), options.cluster_address(), on_done=on_done)
        return
    jobs = iter(jobs)
    workers = options.worker_count()
    if workers == 1:
        yield from _in_process(task, jobs, folder, on_progress, on_done)
        return
    more = [True]
    while more[0]:
        broken = yield from _pool(task, jobs, workers, folder, on_progress, on_done, more)
        if broken:
            log.warning("a worker process died; %d job(s) it left unfinished are run again one by one", len(broken))
        for job in sorted(broken, key=name):
            left = yield from _pool(task, iter([job]), 1, folder, on_progress, on_done, [True])
            if left:
                result = task.failure(job, WORKER_DIED)
                if on_done is not None:
                    on_done(result)
                yield job, result


def _in_process(task, jobs: Iterator, folder, on_progress, on_done) -> Iterator[tuple[Any, Any]]:
    global _local_progress
    previous, _local_progress = _local_progress, on_progress
    try:
        for job in jobs:
            result = task(job, folder)[0]
            if on_done is not None:
                on_done(result)
            yield job, result
    finally:
        _local_progress = previous


def _init_worker(progress_queue) -> None:
    global _progress_queue
    die_with_parent()  # the fork server; it dies with the run
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole process group: the run stops them
    _progress_queue = progress_queue
    logging.basicConfig(level=logging.WARNING)


def _run_in_worker(task, job, folder):
    return task(job, folder)[0]


def _pool(task, jobs: Iterator, workers: int, folder, on_progress, on_done, more: list):
    """Run jobs from the iterator in one pool, yielding (job, result); return the jobs a dead worker left
    unfinished (the pool is then broken: the caller starts another). `more[0]` becomes False once the iterator
    is used up."""
    mp = worker_context()
    progress_queue = mp.Queue()
    pool = ProcessPoolExecutor(workers, mp_context=mp, initializer=_init_worker, initargs=(progress_queue,))
    pending: dict = {}
    broken: list = []
    try:
        while True:
            while not broken and more[0] and len(pending) < IN_FLIGHT_PER_WORKER * workers:
                job = next(jobs, None)
                if job is None:
                    more[0] = False
                    break
                pending[pool.submit(_run_in_worker, task, job, folder)] = job
            if not pending:
                break
            finished, _ = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
            _drain(progress_queue, on_progress)
            for future in finished:
                job = pending.pop(future)
                try:
                    result = future.result()
                except BrokenProcessPool:
                    broken.append(job)
                    continue
                if on_done is not None:
                    on_done(result)
                yield job, result
        _drain(progress_queue, on_progress)
    except KeyboardInterrupt:  # Ctrl-C: the workers stop mid-job (what they write is staged, never in place)
        for process in list((getattr(pool, "_processes", None) or {}).values()):
            process.terminate()
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    return broken


def _drain(progress_queue, on_progress: Callable[[int], None] | None) -> None:
    while True:
        try:
            rows = progress_queue.get_nowait()
        except queue_module.Empty:
            return
        if on_progress is not None:
            on_progress(rows)
