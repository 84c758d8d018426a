"""The tiny Meta-World demo catalog (one button-press task, two demos, 64 px), built once per session under
pytest's base temp and shared by the robot, builder and manipulation tests, and its recipe's settings."""

from __future__ import annotations

from pathlib import Path

TASK = "button-press-topdown-v3"  # its expert succeeds at ~60-70 steps
SIZE = 64
HORIZON = 100  # environment steps
ACTION_REPEAT = 2  # as hu2023pre: the expert decides every 2 environment steps
STEPS = 50  # policy steps, frames per demo
DEMOS = 2
RENDER_W, RENDER_H = 96, 72  # rendered at 4:3, then resized (squashed) to SIZE x SIZE, as hu2023pre does

TINY_RECIPE = f"""
name = "mw-tiny"
description = "two button-press demos at {SIZE} px"
type = "Robot"
[[components]]
source = "metaworld"
count = "all"
[components.options]
demos_per_task = {DEMOS}
max_attempts = 20
width = {RENDER_W}
height = {RENDER_H}
resize = {SIZE}
shadows = false
reflections = false
multisamples = 0
tasks = [{{ name = "{TASK}", camera = "corner", horizon = {HORIZON}, action_repeat = {ACTION_REPEAT} }}]
[defaults]
shard_size_mb = 0.3
"""


def build_tiny(out: Path, seed: int = 0, name: str = "mw-tiny", workers: int = 1) -> dict:
    from builders.build import BuildOptions, build

    recipe = out / "mw-tiny.toml"
    out.mkdir(parents=True, exist_ok=True)
    recipe.write_text(TINY_RECIPE)
    # No data root at all: the source simulates everything.
    return build(BuildOptions(recipe=str(recipe), data_root=out / "no-such-data-root", out=out, workers=workers,
                              seed=seed, name=name))


def tiny_demo_catalog(tmp_path_factory) -> Path:
    """The catalog folder of the tiny recipe, built once per session (both test modules use it)."""
    root = tmp_path_factory.getbasetemp() / "metaworld-tiny"
    if not (root / "mw-tiny" / "build.json").is_file():
        build_tiny(root)
    return root / "mw-tiny"
