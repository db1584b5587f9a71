"""One writer per run directory: an exclusive OS file lock that dies with its process.

:func:`lock_run_dir` takes ``fcntl.flock(LOCK_EX | LOCK_NB)`` on ``<run_dir>/.lock`` and writes the
holder's PID, host, start time and command line into it. The kernel drops a ``flock`` when its
process ends in any way (exit, crash, ``SIGKILL``), so a lock is never left stale by a dead
process; the file itself stays, and its content then only records who held it last:

* the lock cannot be taken: a live process holds it. :class:`RunDirLockedError` is raised at
  once, naming the holder's PID, host and start time (read from the file);
* the lock is taken and the file names another PID: that holder is gone (a *stale* record,
  reported in :attr:`RunDirLock.stale_holder`). Its leftover temp files (``.<name>.tmp-<pid>``,
  written by :func:`sb3_active.storage.atomic_write`) are deleted, since no live writer can own them.

The lock is held per process: the same process may open one run directory twice (e.g. a
selector and ``ActiveO2O.load`` of the same run dir); the lock goes when the last holder releases
it. Torch-free, like :mod:`sb3_active.storage`. Linux and macOS (``fcntl``); on a network
filesystem without ``flock`` support the lock is advisory only.
"""

from __future__ import annotations

import fcntl
import json
import os
import re
import socket
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Self

from sb3_active.errors import RunDirError, RunDirLockedError

__all__ = [
    "DATASET_LOCKS",
    "LOCK_FILE",
    "RunDirLock",
    "RunDirLockedError",
    "directory_problem",
    "lock_dataset",
    "lock_run_dir",
    "pid_alive",
    "remove_stale_temp_files",
]

LOCK_FILE = ".lock"
_TEMP = re.compile(r"^\..+\.tmp-(\d+)$")
_held: dict[str, RunDirLock] = {}
_guard = threading.Lock()


def _read_holder(path: Path) -> dict[str, Any]:
    try:
        text = path.read_text().strip()
        return json.loads(text) if text else {}
    except (OSError, ValueError):
        return {}


def _describe(holder: dict[str, Any]) -> str:
    if not holder:
        return "a process that has not written its PID yet"
    started = holder.get("started")
    when = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(started)) if isinstance(started, (int, float)) else "?"
    return (
        f"PID {holder.get('pid')} on host {holder.get('host')!r} (since {when}, "
        f"command {' '.join(map(str, holder.get('argv') or []))[:200]!r})"
    )


def pid_alive(pid: int, *, zombie_alive: bool = True) -> bool:
    """Whether process ``pid`` exists (one of another user's counts too).

    A zombie (dead, not yet reaped) counts as alive unless ``zombie_alive=False``, which reads
    ``/proc/<pid>/stat`` (where it cannot be read, the process counts as alive).
    """
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    if zombie_alive:
        return True
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rpartition(")")[2].split()[0] != "Z"
    except (OSError, IndexError):
        return True


def remove_stale_temp_files(root: str | os.PathLike[str]) -> list[Path]:
    """Delete ``.<name>.tmp-<pid>`` files under ``root`` left by processes other than this one.

    Call it only while holding ``root``'s lock (then no live process writes there). Folders
    holding their own lock file (a nested run dir, e.g. an experiment's ``online/``) are skipped.
    """
    root = Path(root)
    removed: list[Path] = []
    me = os.getpid()
    for folder, dirs, files in os.walk(root):
        here = Path(folder)
        if here != root and LOCK_FILE in files:
            dirs[:] = []
            continue
        for name in files:
            m = _TEMP.match(name)
            if m and int(m.group(1)) != me:
                try:
                    (here / name).unlink()
                    removed.append(here / name)
                except FileNotFoundError:
                    pass
    return removed


class RunDirLock:
    """The held lock of one run directory (see the module docstring); release with :meth:`release`."""

    def __init__(self, run_dir: Path, fd: int, stale_holder: dict[str, Any] | None, removed: list[Path]) -> None:
        self.run_dir = run_dir
        self.path = run_dir / LOCK_FILE
        self._fd: int | None = fd
        self._count = 1
        #: the record of the previous holder if it died holding the lock (``None``: released cleanly)
        self.stale_holder = stale_holder
        #: stale temp files deleted when the lock was taken
        self.removed_temp_files = removed

    @property
    def held(self) -> bool:
        return self._fd is not None

    def release(self) -> None:
        """Drop one hold; the last one unlocks (the file stays, emptied: a clean release)."""
        with _guard:
            if self._fd is None:
                return
            self._count -= 1
            if self._count > 0:
                return
            fd, self._fd = self._fd, None
            _held.pop(str(self.run_dir), None)
        try:
            os.ftruncate(fd, 0)
        except OSError:
            pass
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def directory_problem(path: str | os.PathLike[str]) -> str | None:
    """Why ``path`` cannot be (or become) a folder: it, or a folder above it, is an existing file; else ``None``."""
    path = Path(path)
    for part in (path, *path.parents):
        if part.exists() or part.is_symlink():
            if part.is_dir():
                return None
            which = "is" if part == path else f"is under '{part}', which is"
            return f"'{path}' {which} an existing file, not a folder"
    return None


def lock_run_dir(run_dir: str | os.PathLike[str], what: str = "sb3-active") -> RunDirLock:
    """Take ``run_dir``'s exclusive lock (creating the folder), or fail at once.

    :param what: who takes it, for the message of a refused second process
    :raises RunDirLockedError: another live process holds it (the message names its PID)
    """
    problem = directory_problem(run_dir)
    if problem is not None:
        raise RunDirError(f"run directory {problem}; nothing was done. Fix: give a folder path (new or existing).")
    run_dir = Path(run_dir).resolve()
    run_dir.mkdir(parents=True, exist_ok=True)
    key = str(run_dir)
    with _guard:
        held = _held.get(key)
        if held is not None and held.held:
            held._count += 1
            return held
        path = run_dir / LOCK_FILE
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            holder = _read_holder(path)
            pid = holder.get("pid")
            alive = ""
            if isinstance(pid, int) and holder.get("host") == socket.gethostname():
                alive = " (alive)" if pid_alive(pid) else " (its PID is gone: a child of it may still hold the lock)"
            raise RunDirLockedError(
                f"run directory '{run_dir}' is in use by {_describe(holder)}{alive}; {what} cannot use it at the "
                "same time (two writers would corrupt its ledger and files). Fix: wait for that process to "
                f"finish, stop it (kill {pid}), or use another run directory.",
                holder,
            ) from None
        previous = _read_holder(path)
        stale = previous if previous and previous.get("pid") != os.getpid() else None
        record = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "started": time.time(),
            "argv": list(sys.argv),
            "what": what,
        }
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(record).encode(), 0)
        os.fsync(fd)
        removed = remove_stale_temp_files(run_dir)
        lock = RunDirLock(run_dir, fd, stale, removed)
        _held[key] = lock
        return lock


#: the hidden folder of the Minari root holding one lock file per dataset id (Minari skips hidden folders)
DATASET_LOCKS = ".sb3-active-locks"
_dataset_holds: dict[str, int] = {}


@contextmanager
def lock_dataset(
    dataset_id: str, root: str | os.PathLike[str], on_wait: Callable[[str], None] | None = None
) -> Iterator[None]:
    """Hold the exclusive lock of dataset ``dataset_id`` under the Minari ``root`` while it is checked and
    collected: a second process *waits* (it does not fail), then finds the dataset the first one wrote.

    Re-entrant within a process; the kernel drops the lock with its process (``flock``), as
    :func:`lock_run_dir`'s.

    :param on_wait: called once with the holder's description when the lock is held by another process
    """
    path = Path(root) / DATASET_LOCKS / (re.sub(r"[^A-Za-z0-9._-]+", "_", dataset_id) + ".lock")
    key = str(path.resolve())
    with _guard:
        if _dataset_holds.get(key):
            _dataset_holds[key] += 1
            reentered = True
        else:
            reentered = False
    if reentered:
        try:
            yield
        finally:
            with _guard:
                _dataset_holds[key] -= 1
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            if on_wait is not None:
                on_wait(_describe(_read_holder(path)))
            fcntl.flock(fd, fcntl.LOCK_EX)
        record = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.time(), "argv": list(sys.argv),
                  "what": f"dataset {dataset_id}"}
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(record).encode(), 0)
        with _guard:
            _dataset_holds[key] = 1
        try:
            yield
        finally:
            with _guard:
                _dataset_holds.pop(key, None)
            os.ftruncate(fd, 0)
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)
