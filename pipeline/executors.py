"""Run one task function over many tasks: inline, on a local process pool, or as Ray tasks.

Convert and eval hand their unit of work (a shard, a batch of episodes) to :func:`run_tasks`; the task
code is the same for every executor. A task receives ``tick(n)`` to report fine-grained progress (e.g.
episodes done) so the progress bar moves between task completions. No home-made scheduling: the pool is
``concurrent.futures.ProcessPoolExecutor``, the cluster path is plain Ray tasks.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import queue as queue_mod
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import Any, Literal

from solnav.pipeline.errors import PipelineError, SetupError

ExecutorKind = Literal["local", "ray"]
Tick = Callable[[int], None]
TaskFn = Callable[[Any, Tick], Any]

_worker_queue: Any = None


def _init_worker(q: Any, driver: int) -> None:
    global _worker_queue
    _worker_queue = q
    die_with_driver(driver)


def die_with_driver(driver: int) -> None:
    """Make this pool worker exit when the driver process goes away (``kill -9`` included).

    Its parent is the fork server, not the driver, and a dead driver closes no pipe a worker waits on
    (each worker holds both ends of the task queue), so a daemon thread checks every second that the
    driver still exists; when it is gone the worker stops the fork server that started it (it exists only
    to serve that driver) and exits. Linux also gets ``PR_SET_PDEATHSIG`` for the direct parent."""
    if sys.platform.startswith("linux"):
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL, 0, 0, 0)  # 1 = PR_SET_PDEATHSIG

    def watch() -> None:
        while _alive(driver):
            time.sleep(1.0)
        parent = os.getppid()
        if parent not in (driver, 1):
            with contextlib.suppress(OSError):
                os.kill(parent, signal.SIGKILL)
        os._exit(1)

    threading.Thread(target=watch, name="solnav-driver-watch", daemon=True).start()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _pool_tick(n: int) -> None:
    if _worker_queue is not None:
        _worker_queue.put(n)


def _pool_call(fn: TaskFn, task: Any) -> Any:
    return fn(task, _pool_tick)


def _noop(_: int) -> None:
    return None


def run_tasks(
    fn: TaskFn,
    tasks: Sequence[Any],
    *,
    executor: ExecutorKind = "local",
    jobs: int = 1,
    address: str | None = None,
    on_result: Callable[[int, Any], None] | None = None,
    on_tick: Tick | None = None,
    preload: Sequence[str] = (),
) -> list[Any]:
    """``[fn(t, tick) for t in tasks]``, run in parallel; results in task order.

    ``on_result(index, result)`` is called in this process as each task finishes; ``on_tick(n)`` for each
    progress tick a task reports. ``fn`` must be a module-level function (it is pickled). ``jobs`` is the
    pool size (local) or the CPUs of a locally started Ray instance; ``address`` joins a Ray cluster.
    ``preload``: modules the local pool's fork server imports once, so each worker starts without
    re-importing them (numba, trimesh and the stage take seconds to import).
    """
    if jobs < 1:
        raise PipelineError(f"jobs: must be >= 1, got {jobs}")
    on_tick = on_tick or _noop
    if executor == "local":
        if jobs == 1 or len(tasks) <= 1:
            return _run_inline(fn, tasks, on_result, on_tick)
        return _run_pool(fn, tasks, jobs, on_result, on_tick, preload)
    if executor == "ray":
        return _run_ray(fn, tasks, jobs, address, on_result, on_tick)
    raise PipelineError(f"executor: unknown executor {executor!r} (expected 'local' or 'ray')")


def _run_inline(fn: TaskFn, tasks: Sequence[Any], on_result: Any, on_tick: Tick) -> list[Any]:
    results = []
    for i, t in enumerate(tasks):
        r = fn(t, on_tick)
        results.append(r)
        if on_result:
            on_result(i, r)
    return results


def _drain(q: Any, on_tick: Tick, timeout: float = 0.0) -> None:
    """Pass on the ticks that have arrived; with ``timeout``, also wait that long for stragglers (a
    worker's queue feeder thread may still be flushing when its task's result arrives)."""
    while True:
        try:
            n = q.get(timeout=timeout) if timeout else q.get_nowait()
        except queue_mod.Empty:
            return
        on_tick(n)


def _run_pool(
    fn: TaskFn, tasks: Sequence[Any], jobs: int, on_result: Any, on_tick: Tick, preload: Sequence[str]
) -> list[Any]:
    # Never fork this process: it may run threads (rich, embree) whose locks a child would inherit.
    # A fork server is a clean single-threaded process that imports ``preload`` once and forks workers.
    if preload and "forkserver" in mp.get_all_start_methods():
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload(list(preload))
    else:
        ctx = mp.get_context("spawn")
    q = ctx.Queue()
    results: list[Any] = [None] * len(tasks)
    with ProcessPoolExecutor(
        max_workers=min(jobs, len(tasks)),
        mp_context=ctx,
        initializer=_init_worker,
        initargs=(q, os.getpid()),
    ) as pool:
        futures = {pool.submit(_pool_call, fn, t): i for i, t in enumerate(tasks)}
        pending = set(futures)
        try:
            while pending:
                done, pending = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
                _drain(q, on_tick)
                for f in done:
                    i = futures[f]
                    results[i] = f.result()
                    if on_result:
                        on_result(i, results[i])
        except BaseException:
            for f in pending:
                f.cancel()
            raise
    _drain(q, on_tick, timeout=0.1)
    return results


def _ray_call(fn: TaskFn, task: Any, q: Any) -> Any:
    return fn(task, lambda n: q.put_nowait(n))


def _run_ray(
    fn: TaskFn, tasks: Sequence[Any], jobs: int, address: str | None, on_result: Any, on_tick: Tick
) -> list[Any]:
    try:
        import ray
        from ray.util.queue import Queue
    except ImportError:
        raise PipelineError(
            "executor 'ray': ray is not installed (pip install 'solnav-pipeline[ray]')"
        ) from None
    started, reaper = False, None
    if not ray.is_initialized():
        kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
        if address:
            kwargs["address"] = address
        else:
            kwargs["num_cpus"] = jobs
            reaper = _start_reaper()  # first: a driver killed inside ray.init leaves agents too
        try:
            ray.init(**kwargs)
        except BaseException as exc:
            _stop(reaper)
            if not isinstance(exc, Exception):
                raise
            what = f"join the Ray cluster at {address}" if address else "start a local Ray instance"
            raise SetupError(f"executor 'ray': cannot {what} ({' '.join(str(exc).split())})") from None
        started = True
    try:
        q = Queue()
        remote = ray.remote(num_cpus=1, max_retries=0)(_ray_call)
        refs = {remote.remote(fn, t, q): i for i, t in enumerate(tasks)}
        results: list[Any] = [None] * len(tasks)
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1, timeout=0.2)
            _drain_ray(q, on_tick)
            for ref in done:
                i = refs[ref]
                try:
                    results[i] = ray.get(ref)
                except ray.exceptions.RayTaskError as exc:
                    cause = getattr(exc, "cause", None)
                    if isinstance(cause, Exception):
                        raise cause from None
                    raise
                if on_result:
                    on_result(i, results[i])
        _drain_ray(q, on_tick)
        q.shutdown()
        return results
    finally:
        if started:
            ray.shutdown()
        _stop(reaper)


def _start_reaper() -> subprocess.Popen:
    """A watcher that ends the local cluster's processes if this driver dies (:mod:`.reaper`): Ray
    ties only its raylet and GCS to the driver, the way the local pool ties its workers."""
    return subprocess.Popen(
        [sys.executable, "-m", "solnav.pipeline.reaper", str(os.getpid())],
        stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        start_new_session=True,
    )  # fmt: skip


def _stop(reaper: subprocess.Popen | None) -> None:
    """The run ended with its driver alive: the watcher ends what ``ray.shutdown`` left running."""
    if reaper is not None:
        reaper.terminate()
        try:
            reaper.wait(timeout=15)
        except subprocess.TimeoutExpired:
            reaper.kill()
            reaper.wait()


def _drain_ray(q: Any, on_tick: Tick) -> None:
    from ray.util.queue import Empty

    while True:
        try:
            n = q.get_nowait()
        except Empty:
            return
        on_tick(n)


def worker_threads(executor: str, jobs: int) -> int:
    """Torch CPU threads per pool worker: cores / jobs for a local pool of several (with torch's default
    every worker starts one thread per core and they slow each other down several-fold), else 0 (torch's
    default)."""
    return max(1, (os.cpu_count() or 1) // jobs) if executor == "local" and jobs > 1 else 0
