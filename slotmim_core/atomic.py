"""Files that a later run trusts are written to a temporary name, flushed to disk and renamed.

One helper for every such file (plans, tables, build.json, checkpoints, result files): a crash at any point
leaves either the old file or the new one, never a truncated one. The temporary name is ``.NAME.tmp-PID`` in the
same folder (a rename does not cross file systems); :func:`sweep_stale_temps` removes those of dead processes.
The file that lands gets the mode a plain ``open(path, "w")`` would give it (``0o666`` less the umask), whatever
the writer used for the temporary (safetensors' writer makes it ``0o600``), so collaborators read what a user's
umask lets them read.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

_TEMP_PID = re.compile(r"\.tmp-(\d+)$")


def temp_path(path: str | os.PathLike) -> Path:
    """The temporary name this process uses while writing ``path``."""
    path = Path(path)
    return path.with_name(f".{path.name}.tmp-{os.getpid()}")


def fsync_dir(folder: str | os.PathLike) -> None:
    """Make a rename in ``folder`` durable (no-op where directories cannot be opened)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def fsync_file(path: str | os.PathLike) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def current_umask() -> int:
    """This process's umask, read without changing it (``/proc``), else by setting and restoring it."""
    try:
        with open("/proc/self/status") as f:
            for line in f:  # pragma: no branch - Linux lists Umask: here since 4.7
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):  # pragma: no cover - no /proc (another OS, a chroot without it)
        pass
    return umask_by_setting()  # pragma: no cover - as above


def umask_by_setting() -> int:
    """This process's umask, read by setting it and setting it back (a moment where another thread creating a
    file would get 0o022: the reason /proc is read first)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def chmod_like_open(path: str | os.PathLike) -> None:
    """Give a regular file the mode ``open()`` would have created it with: ``0o666 & ~umask``."""
    os.chmod(path, 0o666 & ~current_umask())


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, *, fsync: bool = True) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; when the block succeeds, the file written there replaces
    ``path`` (fsync of the file, rename, fsync of the folder) with the mode ``open()`` would give it. On any
    exception the temporary is removed."""
    path = Path(path)
    tmp = temp_path(path)
    try:
        yield tmp
        chmod_like_open(tmp)
        if fsync:
            fsync_file(tmp)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    if fsync:
        fsync_dir(path.parent)


def write_atomic(path: str | os.PathLike, data: bytes | str, *, fsync: bool = True) -> Path:
    """Write ``data`` (text as UTF-8) to ``path`` atomically; returns ``path``."""
    payload = data.encode("utf-8") if isinstance(data, str) else bytes(data)
    with atomic_path(path, fsync=fsync) as tmp:
        with open(tmp, "wb") as f:
            f.write(payload)
    return Path(path)


def write_json_atomic(path: str | os.PathLike, obj: Any, *, indent: int | None = 2, **dump_kwargs: Any) -> Path:
    """``json.dumps(obj)`` + newline, atomically. NaN/Infinity are refused (they are not JSON)."""
    text = json.dumps(obj, indent=indent, allow_nan=False, **dump_kwargs)
    return write_atomic(path, text + "\n")


def mount_point(path: str | os.PathLike) -> Path:
    """The mount point holding ``path`` (which need not exist yet: its nearest existing ancestor's)."""
    path = Path(os.path.abspath(path))
    while not os.path.ismount(path) and path.parent != path:
        path = path.parent
    return path


WRITE_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS, errno.EACCES, errno.EPERM)


def write_error(exc: OSError, target: str | os.PathLike) -> str | None:
    """One line for an OSError met while writing ``target`` (the file or folder being written: named, with its
    mount, when the error carries no file name): a full disk, a quota, a file-size limit, a read-only or
    forbidden place. None for any other error (a bug keeps its traceback)."""
    where = exc.filename or target
    if exc.errno in (errno.ENOSPC, errno.EDQUOT):
        return f"no space left on {mount_point(where)} writing {where}"
    if exc.errno == errno.EFBIG:
        return (f"{where} grew past the largest file allowed (the file-size limit, `ulimit -f`, or the file "
                "system's); raise the limit or write elsewhere")
    if exc.errno in (errno.EROFS, errno.EACCES, errno.EPERM):
        return f"cannot write {where} ({exc.strerror})"
    return None


def pid_alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # pragma: no cover - exists, owned by someone else (never so for root)
        return True
    except OSError as exc:  # pragma: no cover - kill(pid, 0) fails with ESRCH or EPERM only, on Linux
        return exc.errno != errno.ESRCH
    return True


def sweep_stale_temps(folder: str | os.PathLike, pattern: str = "*.tmp-*") -> list[Path]:
    """Remove files in ``folder`` matching ``pattern`` whose name ends in ``.tmp-PID`` of a process that is no
    longer running (a crash or SIGKILL left them). Temps of live processes are kept. Returns what was removed."""
    removed: list[Path] = []
    folder = Path(folder)
    if not folder.is_dir():
        return removed
    for path in folder.glob(pattern):
        match = _TEMP_PID.search(path.name)
        if not match or pid_alive(int(match.group(1))):
            continue
        with contextlib.suppress(FileNotFoundError):
            path.unlink()
            removed.append(path)
    return removed
