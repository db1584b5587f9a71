"""Independent jobs (pretraining a candidate, recording one lineage of a curve bank) in parallel.

Two backends run the same job function on the same arguments:

* ``"local"`` (default): worker processes on this machine, a
  ``concurrent.futures.ProcessPoolExecutor`` with the ``spawn`` start method (no
  fork of a process holding torch threads); ``workers=0`` runs the jobs one by one
  in this process (debugging).
* ``"ray"``: Ray tasks, on the cluster at ``address`` (``ray.init(address=...)``)
  or on a local Ray instance started for the purpose. Every node needs sb3-active
  installed and the run directory (and the Minari datasets) on a shared filesystem.

Workers die with their driver: a local worker asks the kernel for ``SIGKILL`` when its parent
dies (``prctl(PR_SET_PDEATHSIG)`` on Linux) and also watches its parent's PID from a thread (any
POSIX system); a Ray task on the driver's host watches the driver's PID the same way (on other
nodes, Ray's own clean-up of a dead driver's tasks applies). A job's output becomes a finished
result only through the driver (``on_result``), and every file is renamed into place atomically,
so a killed job never leaves output that a resumed run takes for a finished one.

Results are the same on both backends for the same seeds: every job runs with the
same number of torch threads (``threads_per_job``, default 1) and the same
environment variables (``MINARI_DATASETS_PATH`` is forwarded), and a job's result
depends only on its arguments, never on which worker ran it or in what order.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import socket
import sys
import threading
import time
import traceback
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from typing import Any

from sb3_active.errors import SB3ActiveError
from sb3_active.locking import pid_alive

__all__ = ["BACKENDS", "Job", "JobError", "default_workers", "run_jobs"]

BACKENDS = ("local", "ray")

#: environment variables a job sees exactly as the driver does
FORWARDED_ENV = ("MINARI_DATASETS_PATH", "SB3_ACTIVE_CACHE", "PYTHONHASHSEED", "PYTHONPATH")


class JobError(SB3ActiveError, RuntimeError):
    """A job raised; the message names the job and carries the worker's traceback."""


@dataclass(frozen=True)
class Job:
    """One unit of work: ``function(**kwargs)``, ``function`` a module-level (picklable) function.

    :param name: shown in progress bars and error messages
    """

    name: str
    function: Callable[..., Any]
    kwargs: dict[str, Any]


class ProgressReporter:
    """Picklable ``report(n)`` handed to a job as its ``progress`` argument: "n more units done".

    The driver turns the reports of every job into one progress bar (``run_jobs(on_progress=...)``).
    Reports travel through a queue (a ``multiprocessing`` manager queue locally, a
    ``ray.util.queue.Queue`` on Ray), or straight to the callback for in-process jobs.
    """

    def __init__(self, index: int, queue: Any = None, callback: Callable[[int, int], None] | None = None) -> None:
        self.index = index
        self.queue = queue
        self.callback = callback

    def __call__(self, n: int) -> None:
        if n <= 0:
            return
        if self.callback is not None:
            self.callback(self.index, int(n))
        elif self.queue is not None:
            self.queue.put((self.index, int(n)))


def _drain(queue: Any, on_progress: Callable[[int, int], None], stop: threading.Event) -> None:
    """Driver thread: forward the jobs' progress reports to ``on_progress`` until ``stop`` (then flush)."""
    import queue as queue_module

    while True:
        try:
            index, n = queue.get(timeout=0.1)
        except (queue_module.Empty, EOFError, OSError, BrokenPipeError):
            if stop.is_set():
                return
            continue
        except Exception:  # noqa: BLE001 - ray.util.queue.Empty is not a queue.Empty
            if stop.is_set():
                return
            continue
        on_progress(index, n)


def default_workers(n_jobs: int) -> int:
    """Worker processes to use for ``n_jobs`` jobs: one per CPU core this process may use, at most ``n_jobs``."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        cores = os.cpu_count() or 1
    return max(1, min(n_jobs, cores))


def _environment() -> dict[str, str]:
    return {k: os.environ[k] for k in FORWARDED_ENV if k in os.environ}


#: how often a worker's watch thread checks that its parent is alive (seconds)
PARENT_POLL_S = 0.5


def _die_with_parent(parent_pid: int) -> None:
    """Make this worker process die when ``parent_pid`` does: ``PR_SET_PDEATHSIG`` plus a watch thread.

    Called in each worker before any job runs (the local pool's initializer; a Ray task on the
    driver's host). The prctl asks the kernel for SIGKILL when the parent dies (Linux); the thread
    covers the other cases (a parent that died before the prctl, other systems, a Ray worker whose
    parent is not the driver) by polling ``parent_pid``.
    """
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, signal.SIGKILL, 0, 0, 0)  # PR_SET_PDEATHSIG = 1
        except (OSError, AttributeError):  # pragma: no cover - no libc prctl: the watch thread does it
            pass
    if os.getppid() != parent_pid and not _alive(parent_pid):
        os._exit(1)
    if getattr(_die_with_parent, "watching", None) == parent_pid:
        return

    def watch() -> None:
        while True:
            time.sleep(PARENT_POLL_S)
            if not _alive(parent_pid):
                os.kill(os.getpid(), signal.SIGKILL)

    threading.Thread(target=watch, name="sb3-active-parent-watch", daemon=True).start()
    _die_with_parent.watching = parent_pid  # type: ignore[attr-defined]


def _alive(pid: int) -> bool:
    """Whether ``pid`` is alive; a zombie (dead, not yet reaped) counts as dead."""
    return pid_alive(pid, zombie_alive=False)


def _run_job(
    function: Callable[..., Any],
    kwargs: dict[str, Any],
    threads: int,
    env: dict[str, str],
    driver: tuple[str, int] | None = None,
) -> Any:
    """What every worker executes: same threads, same environment, then the job.

    :param driver: ``(host, pid)`` of the driver: on that host the worker dies with it (Ray tasks)
    """
    if driver is not None and driver[0] == socket.gethostname() and driver[1] != os.getpid():
        _die_with_parent(driver[1])
    os.environ.update(env)
    import torch

    torch.set_num_threads(threads)
    try:
        return function(**kwargs)
    except SB3ActiveError as exc:  # a clear error a user can cause (a full disk, a bad value): its one line
        raise JobError(f"{type(exc).__name__}: {exc}") from None
    except Exception as exc:  # noqa: BLE001 - re-raised with the worker's traceback
        # keep the worker's traceback: exceptions cross process boundaries without it
        raise JobError(f"{type(exc).__name__}: {exc}\n--- worker traceback ---\n{traceback.format_exc()}") from None


def run_jobs(
    jobs: Sequence[Job],
    backend: str = "local",
    workers: int | None = None,
    address: str | None = None,
    threads_per_job: int = 1,
    on_result: Callable[[int, Any], None] | None = None,
    on_progress: Callable[[int, int], None] | None = None,
) -> list[Any]:
    """Run independent jobs and return their results in job order.

    :param jobs: the jobs
    :param backend: ``"local"`` (worker processes) or ``"ray"``
    :param workers: parallel workers (local: processes; ``0`` = in this process;
        ray without ``address``: CPUs of the local instance). Default: :func:`default_workers`
    :param address: Ray cluster address (``"auto"``, ``"ray://host:10001"``, ...); ``None`` = a local instance
    :param threads_per_job: torch threads inside each job (the same on every backend, for identical results)
    :param on_result: called as ``on_result(job_index, result)`` in the driver as each job finishes
        (in completion order), e.g. to save it at once (resumable) or advance a progress bar
    :param on_progress: if given, every job function receives a ``progress`` keyword argument, a
        :class:`ProgressReporter`; its reports arrive in the driver as ``on_progress(job_index, n)``
    :raises JobError: when a job fails (the others are cancelled); names the job
    """
    if backend not in BACKENDS:
        raise ValueError(f"Unknown backend {backend!r}. Allowed: {', '.join(BACKENDS)}")
    if workers is not None and workers < 0:
        raise ValueError(f"workers must be >= 0, got {workers}")
    results: list[Any] = [None] * len(jobs)
    if not jobs:
        return results
    env = _environment()

    def finished(index: int, value: Any) -> None:
        results[index] = value
        if on_result is not None:
            on_result(index, value)

    n_workers = default_workers(len(jobs)) if workers is None else workers
    if backend == "local" and n_workers == 0:
        for i, job in enumerate(jobs):
            kwargs = dict(job.kwargs)
            if on_progress is not None:
                kwargs["progress"] = ProgressReporter(i, callback=on_progress)
            try:
                value = _run_job(job.function, kwargs, threads_per_job, env)
            except JobError as exc:
                raise JobError(f"job '{job.name}' failed: {exc}") from None
            finished(i, value)
        return results

    queue: Any = None
    manager: Any = None
    if on_progress is not None:
        if backend == "ray":
            _init_ray(len(jobs), workers, address, env)
            from ray.util.queue import Queue

            queue = Queue()
        else:
            from multiprocessing.managers import SyncManager

            manager = SyncManager(ctx=multiprocessing.get_context("spawn"))
            manager.start(_die_with_parent, (os.getpid(),))  # the queue's server process dies with us too
            queue = manager.Queue()
    kwargs_of = []
    for i, job in enumerate(jobs):
        kwargs = dict(job.kwargs)
        if queue is not None:
            kwargs["progress"] = ProgressReporter(i, queue=queue)
        kwargs_of.append(kwargs)
    stop = threading.Event()
    drain = None
    if queue is not None:
        drain = threading.Thread(target=_drain, args=(queue, on_progress, stop), daemon=True)
        drain.start()
    try:
        if backend == "ray":
            _run_ray(jobs, kwargs_of, workers, address, threads_per_job, env, finished)
        else:
            _run_local(jobs, kwargs_of, n_workers, threads_per_job, env, finished)
    finally:
        stop.set()
        if drain is not None:
            drain.join(timeout=5)
        if manager is not None:
            manager.shutdown()
        if queue is not None and backend == "ray":
            queue.shutdown()
    return results


def _run_local(
    jobs: Sequence[Job],
    kwargs_of: list[dict[str, Any]],
    n_workers: int,
    threads: int,
    env: dict[str, str],
    finished: Callable[[int, Any], None],
) -> None:
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(
        max_workers=min(n_workers, len(jobs)),
        mp_context=context,
        initializer=_die_with_parent,
        initargs=(os.getpid(),),
    ) as pool:
        futures = {pool.submit(_run_job, job.function, kwargs_of[i], threads, env): i for i, job in enumerate(jobs)}
        pending = set(futures)
        try:
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for future in sorted(done, key=futures.__getitem__):
                    i = futures[future]
                    try:
                        value = future.result()
                    except JobError as exc:
                        raise JobError(f"job '{jobs[i].name}' failed: {exc}") from None
                    except Exception as exc:  # noqa: BLE001 - e.g. BrokenProcessPool: the worker died
                        raise JobError(f"job '{jobs[i].name}' failed: {type(exc).__name__}: {exc}") from None
                    finished(i, value)
        except BaseException:
            for future in pending:
                future.cancel()
            raise


def _init_ray(n_jobs: int, workers: int | None, address: str | None, env: dict[str, str]) -> Any:
    try:
        import ray
    except ImportError:
        raise ImportError(
            "--backend ray needs Ray: pip install 'sb3-active[ray]' (or use the default --backend local)"
        ) from None
    if not ray.is_initialized():
        if address is not None:
            ray.init(address=address, runtime_env={"env_vars": env}, log_to_driver=False)
        else:
            ray.init(
                num_cpus=workers or default_workers(n_jobs),
                include_dashboard=False,
                runtime_env={"env_vars": env},
                log_to_driver=False,
            )
    return ray


def _run_ray(
    jobs: Sequence[Job],
    kwargs_of: list[dict[str, Any]],
    workers: int | None,
    address: str | None,
    threads: int,
    env: dict[str, str],
    finished: Callable[[int, Any], None],
) -> None:
    ray = _init_ray(len(jobs), workers, address, env)
    remote = ray.remote(num_cpus=1, max_retries=0)(_run_job)
    driver = (socket.gethostname(), os.getpid())
    refs = {remote.remote(job.function, kwargs_of[i], threads, env, driver): i for i, job in enumerate(jobs)}
    pending = list(refs)
    try:
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                i = refs[ref]
                try:
                    value = ray.get(ref)
                except Exception as exc:  # noqa: BLE001 - re-raised with the job's name
                    cause = getattr(exc, "cause", None) or exc
                    raise JobError(f"job '{jobs[i].name}' failed on Ray: {cause}") from None
                finished(i, value)
    except BaseException:
        for ref in pending:
            ray.cancel(ref, force=True)
        raise
