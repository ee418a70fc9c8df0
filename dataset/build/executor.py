"""Executors: where the tasks run. `LocalExecutor` runs them in-process (one worker) or in a
pool of processes, `RayExecutor` as Ray remote calls; both share one loop (`drain`) that keeps
at most `workers * in_flight` batches pending, so the LiDAR windows the tasks carry do not
pile up in memory, and that takes no more while the stream says `WAIT`.

Every worker runs one library thread (OpenCV, BLAS/OpenMP): a worker is one core, and N
workers whose libraries each took every core would oversubscribe the machine N times over.
"""

from __future__ import annotations

import multiprocessing
import os
import select
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Protocol, TypeVar

from dataset.build.config import BuildConfig
from dataset.build.station_view import Batch, Wait
from dataset.build.tasks import TaskResult, run_batch, run_task
from dataset.errors import BuildError

H = TypeVar("H")  # an executor's handle of a pending batch


class Executor(Protocol):
    """Runs `run_batch` over batches of tasks and yields the tasks' results as they finish (in
    any order). The stream may yield `WAIT` while batches are pending: take no more until one
    of them finishes."""

    def run(
        self, batches: Iterable[Batch | Wait], ds: str, cfg: BuildConfig
    ) -> Iterator[TaskResult]: ...


def drain(
    batches: Iterable[Batch | Wait],
    submit: Callable[[Batch], H],
    wait_any: Callable[[list[H]], tuple[list[Iterable[TaskResult]], list[H]]],
    limit: int,
) -> Iterator[TaskResult]:
    """The one executor loop: batches are submitted (`submit(batch)` -> a handle) until `limit`
    are pending or the stream says `WAIT`, then `wait_any(pending)` blocks until at least one
    finishes and returns (the results of the finished ones, the still pending), which are
    yielded."""
    pending: list[H] = []
    it = iter(batches)
    exhausted = False
    while pending or not exhausted:
        while not exhausted and len(pending) < limit:
            batch = next(it, None)
            if batch is None:
                exhausted = True
            elif isinstance(batch, Wait):
                break
            else:
                pending.append(submit(batch))
        if not pending:
            if not exhausted:
                raise BuildError("the task stream waits, with no task pending")
            break
        done, pending = wait_any(pending)
        for results in done:
            yield from results


_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def _worker_start(parent_pid: int) -> None:
    """A pool worker's initializer: one OpenCV and one BLAS/OpenMP thread, whatever the
    environment was when the fork server started (another pool of the process may have), and
    an end with the build process `parent_pid`."""
    import cv2
    from threadpoolctl import threadpool_limits

    cv2.setNumThreads(1)
    threadpool_limits(limits=1)
    threading.Thread(target=_exit_with, args=(parent_pid,), daemon=True).start()


def _exit_with(pid: int) -> None:
    """Wait for process `pid` to end, then end this one. A build killed outright (SIGKILL, the
    OOM killer) cannot shut its pool down, and its workers, the fork server and the resource
    tracker, each holding the others' pipes open, would otherwise run on for ever. Temporary
    files a worker leaves are swept by the next build."""
    try:
        fd = os.pidfd_open(pid)
    except ProcessLookupError:
        os._exit(1)
    except (AttributeError, OSError):  # no pidfd (not Linux, or an old kernel): poll
        while True:
            time.sleep(1.0)
            try:
                os.kill(pid, 0)
            except ProcessLookupError:
                os._exit(1)
    select.select([fd], [], [])  # readable once the process has ended
    os._exit(1)


# What every worker imports: a fork server loads it once, and the workers fork from it.
_WORKER_MODULES = ["dataset.build", "dataset.card", "dataset.tls", "rig.camera", "rig.geometry",
                   "cv2", "tifffile", "scipy.ndimage", "laspy"]  # fmt: skip


def _worker_context() -> multiprocessing.context.BaseContext:
    """A fork server where the platform has one, else spawn; never a plain fork (the parent may
    hold threads, e.g. a progress bar). Spawned workers import the stack each; forked from the
    server, which imports it once, they start at once."""
    if "forkserver" not in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("spawn")
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(_WORKER_MODULES)
    return ctx


class LocalExecutor:
    """In-process for one worker; otherwise a pool of processes (`_worker_context`)."""

    def __init__(self, workers: int, in_flight: int = 4, address: str | None = None) -> None:
        self.workers, self.in_flight = workers, in_flight

    def run(
        self, batches: Iterable[Batch | Wait], ds: str, cfg: BuildConfig
    ) -> Iterator[TaskResult]:
        if self.workers == 1:
            yield from self._in_process(batches, ds, cfg)
        else:
            yield from self._pool(batches, ds, cfg)

    def _in_process(
        self, batches: Iterable[Batch | Wait], ds: str, cfg: BuildConfig
    ) -> Iterator[TaskResult]:
        # One library thread, as in a pool worker: the BLAS/OpenMP threads bought the
        # in-process worker little speed for much more CPU, spinning while they wait.
        import cv2
        from threadpoolctl import threadpool_limits

        def lazily(batch: Batch) -> Iterable[TaskResult]:
            return (run_task(t, ds, cfg) for t in batch)  # each result as soon as it is made

        def finish(pending: list[Batch]) -> tuple[list[Iterable[TaskResult]], list[Batch]]:
            return [lazily(b) for b in pending], []

        saved_cv = cv2.getNumThreads()
        cv2.setNumThreads(1)
        try:
            with threadpool_limits(limits=1):
                # one batch at a time: each task finishes before the next is taken
                yield from drain(batches, lambda batch: batch, finish, limit=1)
        finally:
            cv2.setNumThreads(saved_cv)

    def _pool(
        self, batches: Iterable[Batch | Wait], ds: str, cfg: BuildConfig
    ) -> Iterator[TaskResult]:
        # OpenMP/BLAS read their thread count from the environment when a worker loads them
        saved = {k: os.environ.get(k) for k in _THREAD_VARS}
        os.environ.update(dict.fromkeys(_THREAD_VARS, "1"))
        pools = [self._new_pool()]
        batch_of: dict[Future[list[TaskResult]], Batch] = {}

        def submit(batch: Batch) -> Future[list[TaskResult]]:
            try:
                future = pools[-1].submit(run_batch, batch, ds, cfg)
            except BrokenProcessPool:  # a worker died: the rest of the build gets a new pool
                pools.append(self._new_pool())
                future = pools[-1].submit(run_batch, batch, ds, cfg)
            batch_of[future] = batch
            return future

        def wait_any(
            pending: list[Future[list[TaskResult]]],
        ) -> tuple[list[Iterable[TaskResult]], list[Future[list[TaskResult]]]]:
            done, rest = wait(pending, return_when=FIRST_COMPLETED)
            return [_results(f, batch_of.pop(f)) for f in done], list(rest)

        try:
            yield from drain(batches, submit, wait_any, self.workers * self.in_flight)
        finally:
            for pool in pools:
                pool.shutdown(wait=True, cancel_futures=True)
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v

    def _new_pool(self) -> ProcessPoolExecutor:
        return ProcessPoolExecutor(
            max_workers=self.workers,
            mp_context=_worker_context(),
            initializer=_worker_start,
            initargs=(os.getpid(),),
        )


def _results(future: Future[list[TaskResult]], batch: Batch) -> list[TaskResult]:
    """A finished batch's results; when its worker died (killed, out of memory), each of its
    samples failed, to be tried again by a rerun: the build goes on."""
    try:
        return future.result()
    except BrokenProcessPool:
        died = "the worker process died (killed, out of memory?) while building this sample"
        return [TaskResult(t.sample_id, None, died, 0.0) for t in batch]


class RayExecutor:
    """The same `run_batch` as Ray remote calls (a cluster at `address`, or a local instance
    with `workers` CPUs)."""

    def __init__(self, workers: int, in_flight: int = 4, address: str | None = None) -> None:
        try:
            import ray
        except ImportError as err:  # an optional extra: say which package is missing
            raise BuildError(f"executor 'ray' needs the ray package ({err})") from None
        self.ray = ray
        self.workers, self.in_flight, self.address = workers, in_flight, address

    def run(
        self, batches: Iterable[Batch | Wait], ds: str, cfg: BuildConfig
    ) -> Iterator[TaskResult]:
        ray = self.ray
        started = False
        if not ray.is_initialized():
            kwargs: dict[str, Any] = (
                {"address": self.address} if self.address else {"num_cpus": self.workers}
            )
            ray.init(include_dashboard=False, log_to_driver=False, **kwargs)
            started = True
        try:
            remote = ray.remote(num_cpus=1)(run_batch)
            cfg_ref = ray.put(cfg)

            def wait_any(pending: Sequence[Any]) -> tuple[list[Iterable[TaskResult]], list[Any]]:
                done, rest = ray.wait(list(pending), num_returns=1)
                return [ray.get(ref) for ref in done], list(rest)

            limit = self.workers * self.in_flight
            yield from drain(batches, lambda b: remote.remote(b, ds, cfg_ref), wait_any, limit)
        finally:
            if started:
                ray.shutdown()


EXECUTORS: dict[str, type[LocalExecutor] | type[RayExecutor]] = {
    "local": LocalExecutor,
    "ray": RayExecutor,
}
