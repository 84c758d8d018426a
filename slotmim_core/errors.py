"""The one exception type for bad input from a person (a path, a name, a file's content, a flag).

Every CLI prints such an error as one line and exits 2; anything else that escapes is a bug and keeps its
traceback. The packages' own error types (``RecipeError``, ``SlotMIMError``, ``EvalInputError``...) derive from it.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path


class UserError(Exception):
    """Input that cannot be used: the message names what, where, what was expected and what to do."""


def path_kind(path: str | os.PathLike) -> str | None:
    """None when ``path`` is a regular file (links followed); else what it is, for a message: "does not exist",
    "is a folder", "is a FIFO (named pipe)", "is a character device", ... , with the link's target named when
    ``path`` is a symlink."""
    path = Path(path)
    try:
        st = path.stat()
    except FileNotFoundError:
        return "is a broken link" if path.is_symlink() else "does not exist"
    except OSError as exc:
        return f"cannot be read ({exc.strerror or exc})"
    if stat.S_ISREG(st.st_mode):
        return None
    kind = ("a folder" if stat.S_ISDIR(st.st_mode) else "a FIFO (named pipe)" if stat.S_ISFIFO(st.st_mode)
            else "a character device" if stat.S_ISCHR(st.st_mode) else "a block device" if stat.S_ISBLK(st.st_mode)
            else "a socket" if stat.S_ISSOCK(st.st_mode) else "not a regular file")
    if path.is_symlink():
        return f"is a link to {os.path.realpath(path)}, {kind}, not a file"
    return f"is {kind}, not a file"


def require_file(path: str | os.PathLike, what: str, hint: str, error: type[Exception] = UserError) -> Path:
    """``path`` if it is a regular file; else ``error("{what} {path} {kind}; {hint}")``: a folder, a FIFO (reading it
    would block) or a link to /dev/zero (reading it never ends) is named as what it is, never "does not exist"."""
    kind = path_kind(path)
    if kind is not None:
        raise error(f"{what} {path} {kind}; {hint}")
    return Path(path)
