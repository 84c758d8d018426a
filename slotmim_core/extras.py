"""Optional parts of the distribution and the one-line error when one is missing.

The core (the builder: numpy, pillow, pyarrow, duckdb, typer, rich) installs with ``pip install slotmim-data``;
Ego4D needs ``[video]``, the simulators ``[robot]``, the trainer ``[train]``, the evaluations ``[eval]``, the web
page ``[serve]``. ``pyproject.toml`` is the list; ``tests/test_packaging.py`` checks that the two agree.
"""

from __future__ import annotations

import importlib
from types import ModuleType

from slotmim_core.errors import UserError

# import name -> the extra that installs it
EXTRA_OF = {
    "av": "video",
    "mujoco": "robot",
    "metaworld": "robot",
    "gymnasium_robotics": "robot",
    "torch": "train",
    "torchvision": "train",
    "timm": "train",
    "safetensors": "train",
    "webdataset": "train",
    "matplotlib": "eval",
    "starlette": "serve",
    "uvicorn": "serve",
    "jinja2": "serve",
    "ray": "ray",
    "submitit": "slurm",
}


class MissingExtra(UserError, ImportError):
    """A module of an optional extra is not installed."""


def require(module: str, what: str | None = None, extra: str | None = None) -> ModuleType:
    """Import ``module`` or raise :class:`MissingExtra` naming the extra that provides it.

    ``what`` says who needs it, e.g. ``require("av", "Ego4D")`` -> "Ego4D needs the video extra: ...".
    """
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        extra = extra or EXTRA_OF.get(module.split(".")[0], "all")
        who = what or module
        raise MissingExtra(
            f"{who} needs the {extra} extra (module {module!r} is not importable: {exc}); "
            f"install it with: pip install 'slotmim-data[{extra}]'"
        ) from None
