"""Writing files so that a reader (or a resumed run) never sees half of one, and JSON-able values.

Every file sb3-active persists goes through :func:`atomic_write`: the content is written to a
temp file beside the target (``.<name>.tmp-<pid>``), flushed and fsynced, then moved over the
target with ``os.replace``. A process killed at any instant leaves the old file or the new one.
Torch-free, so the selection core uses it too.
"""

from __future__ import annotations

import errno
import json
import math
import os
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

import numpy as np

__all__ = [
    "atomic_write",
    "atomic_write_bytes",
    "atomic_write_json",
    "check_zip_file",
    "disk_full",
    "is_number",
    "json_schema_problem",
    "read_json_file",
    "temp_path",
    "to_jsonable",
]


def temp_path(path: str | os.PathLike[str]) -> Path:
    """The temp file :func:`atomic_write` writes before ``os.replace``: hidden, beside ``path``, per process."""
    path = Path(path)
    return path.with_name(f".{path.name}.tmp-{os.getpid()}")


def atomic_write(path: str | os.PathLike[str], write: Callable[[IO[bytes]], Any]) -> Path:
    """Write ``path`` atomically: ``write(f)`` into a temp file beside it, fsync, then ``os.replace``.

    :param write: called with the temp file opened for binary writing
    :return: ``path``
    """
    path = Path(path)
    tmp = temp_path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        tmp.unlink(missing_ok=True)
        if disk_full(exc):
            raise disk_full_error(path, exc) from None
        raise
    return path


#: the errnos of a write refused for want of space (a full device, a user quota)
_NO_SPACE = (errno.ENOSPC, errno.EDQUOT)


def disk_full(exc: BaseException) -> bool:
    """Whether ``exc`` is a write refused for want of space (``ENOSPC``, ``EDQUOT``; HDF5, through h5py,
    names the errno only in its message)."""
    if not isinstance(exc, OSError):
        return False
    return exc.errno in _NO_SPACE or "No space left on device" in str(exc) or "errno = 28," in str(exc)


def disk_full_error(path: str | os.PathLike[str], exc: OSError | None = None) -> Exception:
    """The one clear error (``sb3_active.errors.DiskFullError``) for a write to ``path`` that found no space;
    the old file, if any, is intact (the write went to a temp file)."""
    from sb3_active.errors import DiskFullError

    path = Path(path)
    return DiskFullError(
        f"no space left on the device of '{path.parent}' (writing '{path.name}'; the file there is unchanged). "
        "Fix: free space on that device (or move the folder to one with room), then run the same command again.",
        exc.errno if exc is not None and exc.errno in _NO_SPACE else errno.ENOSPC,
    )


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """:func:`atomic_write` of ``data``."""
    return atomic_write(path, lambda f: f.write(data))


def atomic_write_json(
    path: str | os.PathLike[str],
    obj: Any,
    indent: int | None = 1,
    allow_nan: bool = False,
    default: Callable[[Any], Any] | None = None,
) -> Path:
    """:func:`atomic_write` of ``json.dumps(obj)`` (UTF-8)."""
    text = json.dumps(obj, indent=indent, allow_nan=allow_nan, default=default)
    return atomic_write_bytes(path, text.encode())


def to_jsonable(obj: Any, finite: bool = False) -> Any:
    """Plain Python containers and scalars: numpy scalars and arrays converted, tuples as lists.

    :param finite: also turn non-finite floats (``nan``, ``±inf``) into ``None`` (strict JSON)
    """
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v, finite) for k, v in obj.items()}
    if isinstance(obj, list | tuple | np.ndarray):
        return [to_jsonable(v, finite) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if finite and isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def read_json_file(
    path: str | os.PathLike[str],
    what: str = "file",
    fix: str = "",
    error: type[Exception] | None = None,
    keys: tuple[str, ...] = (),
    numbers: tuple[str, ...] = (),
) -> Any:
    """``json.loads`` of ``path``, or one clear error naming the file (missing, unreadable, truncated, not JSON).

    Every JSON file of a run directory is read through this function, so a garbled, truncated or edited
    file is one error naming it and the fix, never a traceback.

    :param what: what the file is, for the message (e.g. ``"the run's commit point"``)
    :param fix: how to recover, appended to the message
    :param error: the exception class (default: ``sb3_active.errors.RunDirError``)
    :param keys: with ``keys``, the file must hold a JSON object with these keys
    :param numbers: keys (of ``keys``) whose values must be numbers (not ``bool``)
    """
    from sb3_active.errors import RunDirError

    error = error or RunDirError
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8")
        value = json.loads(text)
    except FileNotFoundError:
        problem = "is missing"
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        problem = f"cannot be read as JSON ({type(exc).__name__}: {str(exc)[:200]}; truncated or corrupt?)"
    else:
        problem = json_schema_problem(value, keys, numbers) if keys or numbers else None
        if problem is None:
            return value
    raise error(f"'{path}' ({what}) {problem}." + (f" Fix: {fix}" if fix else "")) from None


def json_schema_problem(value: Any, keys: tuple[str, ...] = (), numbers: tuple[str, ...] = ()) -> str | None:
    """What makes ``value`` not a JSON object with ``keys`` (and numbers under ``numbers``), or ``None``."""
    if not isinstance(value, dict):
        return f"is not the expected JSON object (it holds a {type(value).__name__}; edited or foreign?)"
    missing = [k for k in (*keys, *numbers) if k not in value]
    if missing:
        return f"has no key {missing[0]!r} (incomplete or edited?)"
    for key in numbers:
        if not is_number(value[key]):
            return f"has a non-numeric {key!r}: {str(value[key])[:80]!r} (edited?)"
    return None


def is_number(value: Any) -> bool:
    """A JSON number (``int`` or ``float``, not ``bool``; ``NaN`` counts, as ``json`` reads it)."""
    return isinstance(value, int | float) and not isinstance(value, bool)


def check_zip_file(
    path: str | os.PathLike[str],
    what: str = "file",
    fix: str = "",
    error: type[Exception] | None = None,
    require: tuple[str, ...] = (),
) -> Path:
    """Refuse, with one clear error naming the file, a missing, truncated or corrupt zip (``.zip``, ``.npz``).

    :param require: member names the archive must hold (a truncated SB3 zip can still *look* like a
        zip: the torch archive stored inside it has its own directory)
    """
    import zipfile

    from sb3_active.errors import RunDirError

    error = error or RunDirError
    path = Path(path)
    if not path.is_file():
        problem = "is missing"
    else:
        try:
            with zipfile.ZipFile(path) as archive:
                bad = archive.testzip()
                missing = [name for name in require if name not in archive.namelist()]
            if bad is not None:
                problem = f"is corrupt (member {bad!r} fails its CRC check)"
            elif missing:
                problem = f"is truncated or not the expected archive (no member {missing[0]!r})"
            else:
                return path
        except (OSError, zipfile.BadZipFile, EOFError, ValueError) as exc:
            problem = f"is not a readable zip archive ({type(exc).__name__}: {str(exc)[:200]}; truncated or corrupt?)"
    raise error(f"'{path}' ({what}) {problem}." + (f" Fix: {fix}" if fix else "")) from None
