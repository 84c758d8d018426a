"""Reading `.pt` files as data, never code: every `.pt`/`.pth` this project opens goes through
`load_weights_only` (`torch.load(weights_only=True)`); a file that needs full unpickling is refused with one
line naming the objects it asks for. Also what the checkpoint, export and reference readers share for their
messages: a file's first error line, what a loaded file holds (`key_prefixes`), a strict state-dict load.
"""

from __future__ import annotations

import argparse
import pathlib
import pickle
import pickletools
import re
import warnings
import zipfile
from pathlib import Path
from typing import Any

import torch
from torch._weights_only_unpickler import _get_allowed_globals

from slotmim.errors import SlotMIMError

# Classes torch's weights-only unpickler may rebuild as well: plain attribute bags with no code of their own (the
# `args` entry DINO, iBOT, MAE and the CVMI-Lab SlotMIM reference pickle next to their weights). Every path that
# reads a .pt/.pth file goes through load_weights_only, so every one allows exactly these.
SAFE_PICKLE_GLOBALS = (argparse.Namespace, pathlib.PosixPath)


class UnsafePickleError(SlotMIMError):
    """A .pt file that only full unpickling (which can run arbitrary code) would load."""


def load_weights_only(path: str | Path, map_location: str | torch.device = "cpu", what: str = "checkpoint",
                      allowed_globals: tuple = SAFE_PICKLE_GLOBALS) -> Any:
    """`torch.load(path, weights_only=True)`; a file that needs more is refused with one line, never unpickled.

    `allowed_globals` are classes that are safe to rebuild from data (default :data:`SAFE_PICKLE_GLOBALS`):
    torch's restricted unpickler then accepts them too.
    """
    path = Path(path)
    try:
        with warnings.catch_warnings():  # e.g. "pickle protocol 4" notes: the error below says what matters
            warnings.simplefilter("ignore")
            with torch.serialization.safe_globals(list(allowed_globals)):
                return torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as exc:
        if "weights only" not in str(exc).lower():  # pragma: no cover - torch 2.14 words all so (older: maybe not)
            raise SlotMIMError(f"{what} {path} could not be read ({first_line(exc)}); "
                               "is it a file torch.save wrote?") from None
        wanted = _unsafe_globals(path, exc)
        if not wanted:  # no foreign objects: a damaged file or not a pickle at all
            raise SlotMIMError(f"{what} {path} could not be read (not a weights-only torch file: "
                               f"{_weights_only_reason(exc)}); is it a file torch.save wrote?") from None
        raise UnsafePickleError(
            f"{what} {path} refused: it pickles Python objects ({wanted}) that only full unpickling loads, and "
            "unpickling can run arbitrary code; re-save its tensors as a plain state dict or .safetensors "
            "in a trusted environment (docs/evals.md, 'Files that need full pickle')") from None
    except Exception as exc:  # a truncated or foreign file
        raise SlotMIMError(f"{what} {path} could not be read ({type(exc).__name__}: {first_line(exc)}); "
                           "is it a file torch.save wrote?") from None


def first_line(exc: BaseException) -> str:
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    return lines[0] if lines else type(exc).__name__


def _weights_only_reason(exc: BaseException) -> str:
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    detail = [line for line in lines if "error" in line.lower() or "unsupported" in line.lower()]
    return (detail or lines or [type(exc).__name__])[-1][:200]


def _unsafe_globals(path: Path, exc: BaseException) -> str:
    """The globals a refused file asks for that the weights-only unpickler does not allow, read without
    executing anything (torch's scanner for zip checkpoints, pickletools for bare/legacy pickles)."""
    names: list[str] = []
    try:
        if zipfile.is_zipfile(path):
            names = list(torch.serialization.get_unsafe_globals_in_checkpoint(path))
        else:
            names = _bare_pickle_globals(path)
    except Exception:  # the error message still names the first one
        names = []
    if not names:
        names = re.findall(r"GLOBAL ([\w.]+)", str(exc))
    if not names:
        return ""
    return ", ".join(names[:4]) + (f" and {len(names) - 4} more" if len(names) > 4 else "")


def _bare_pickle_globals(path: Path, limit: int = 64) -> list[str]:
    """GLOBAL / STACK_GLOBAL targets of the pickle stream(s) in `path` that torch does not allow by default."""
    allowed = set(_get_allowed_globals()) | {f"{g.__module__}.{g.__qualname__}" for g in
                                             torch.serialization.get_safe_globals() if hasattr(g, "__qualname__")}
    found: list[str] = []
    with open(path, "rb") as f:
        for _ in range(8):  # torch's legacy format is a few pickles back to back
            strings: list[str] = []  # string pushes, for STACK_GLOBAL's module and name
            memo: dict[int, str] = {}
            memo_count, top_is_string = 0, False
            try:
                for op, arg, _pos in pickletools.genops(f):
                    name, string_push = op.name, False
                    if name in ("SHORT_BINUNICODE", "BINUNICODE", "UNICODE", "BINUNICODE8"):
                        strings.append(arg)
                        string_push = True
                    elif name in ("BINPUT", "LONG_BINPUT", "PUT", "MEMOIZE"):
                        index = memo_count if name == "MEMOIZE" else int(arg)
                        memo_count += name == "MEMOIZE"
                        if top_is_string:
                            memo[index] = strings[-1]
                        string_push = top_is_string  # the pushed string is still on top
                    elif name in ("BINGET", "LONG_BINGET", "GET") and int(arg) in memo:
                        strings.append(memo[int(arg)])
                        string_push = True
                    elif name == "GLOBAL":
                        found.append(str(arg).replace(" ", "."))
                    elif name == "STACK_GLOBAL" and len(strings) >= 2:
                        found.append(f"{strings[-2]}.{strings[-1]}")
                    top_is_string = string_push
            except Exception:  # end of file or not a pickle
                break
    unsafe = [name for name in dict.fromkeys(found) if name not in allowed]
    return unsafe[:limit]


def key_prefixes(obj: Any, limit: int = 8) -> str:
    """What a loaded file holds, for error messages: top-level entries, and the key prefixes of the tensors in
    each nested state dict, e.g. "args, epoch, model{encoder_q.(152), encoder_k.(152), projector_k.(6)}"."""
    def prefixes(state: dict) -> str:
        counts: dict[str, int] = {}
        for key in state:
            head = str(key).split(".", 1)[0] + ("." if "." in str(key) else "")
            counts[head] = counts.get(head, 0) + 1
        items = list(counts.items())
        text = ", ".join(f"{k}({n})" for k, n in items[:limit])
        return text + (f", ... {len(items) - limit} more" if len(items) > limit else "")

    if isinstance(obj, dict):
        if obj and all(isinstance(v, torch.Tensor) for v in obj.values()):
            return prefixes(obj)
        parts = []
        for key, value in list(obj.items())[:limit]:
            tensors = isinstance(value, dict) and any(isinstance(v, torch.Tensor) for v in value.values())
            parts.append(f"{key}{{{prefixes(value)}}}" if tensors else str(key))
        return ", ".join(parts) + (f", ... {len(obj) - limit} more entries" if len(obj) > limit else "") or "{}"
    return f"a {type(obj).__name__}, not a dict"


def load_strict(module: torch.nn.Module, state: dict[str, torch.Tensor], path: Path) -> None:
    try:
        module.load_state_dict(state)
    except RuntimeError as exc:
        raise SlotMIMError(f"{path} does not fit the architecture its metadata names ({first_line(exc)}); "
                           "the file is damaged or was edited") from None
