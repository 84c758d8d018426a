"""Which demonstrator each Franka Kitchen task uses, and demonstrator episodes (physics only), planned ones cached.

The table :data:`DEMONSTRATORS` names each task's demonstrator (docs/kitchen.md): the scripted IK expert
(:mod:`.expert`) where it reaches Hu's region within the horizon, the sampling-based planner (:mod:`.planner`)
where it does not. :func:`demonstrate` runs one episode; a planned one is cached on disk, keyed by the code that
planned it (:func:`code_digest`: ``env.py``, ``expert.py``, ``planner.py``, not this table).
"""

from __future__ import annotations

import ast
import hashlib
import json
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .env import KitchenEnv, versions
from .expert import KitchenExpert
from .planner import Planner

# The demonstrator of each task (docs/kitchen.md): the scripted IK expert where it reaches Hu's region within the
# horizon, the planner where it does not.
DEMONSTRATORS = {"knob1_on": "script", "light_on": "script", "sdoor_open": "script", "ldoor_open": "planner",
                 "micro_open": "script"}


def demonstrator_name(task: str) -> str:
    return DEMONSTRATORS[task]


def make_demonstrator(env: KitchenEnv, seed: int):
    """``act(env) -> action`` for one episode of ``env``'s task that starts from ``env.reset(seed)``: the scripted
    expert, or a :class:`Planner` seeded by the episode seed."""
    if DEMONSTRATORS[env.task] == "planner":
        return Planner(env, seed)
    return KitchenExpert(env.task)


def make_expert(env: KitchenEnv) -> Callable[[np.ndarray], np.ndarray]:
    """The task's demonstrator (scripted expert or planner, :data:`DEMONSTRATORS`) as ``act(obs) ->
    action`` for the suite interface: it reads ``env``'s simulator and starts a new episode's plan whenever
    ``env`` was reset since its last call."""
    state = {"episode": None, "expert": None}

    def act(_obs: np.ndarray, *_ignored) -> np.ndarray:
        if state["episode"] != env.episode:
            state["episode"], state["expert"] = env.episode, make_demonstrator(env, env.seed)
        return np.asarray(state["expert"](env), dtype=np.float32)

    return act


# ------------------------------------------------------------------------------------------ episodes, cached

PLANNED_CODE = ("env.py", "expert.py", "planner.py")  # what a planned episode depends on (the cache key)

@dataclass
class Episode:
    """One demonstrator episode, physics only: per step the state before the action, the action, the flags
    after it."""

    seed: int
    demonstrator: str
    actions: np.ndarray  # steps x 9, as executed
    success: np.ndarray  # steps, Hu's test
    gymnasium: np.ndarray  # steps, gymnasium-robotics' rule
    states: np.ndarray  # steps x 9, the observed arm and finger joints before the action
    objects: np.ndarray  # steps x 15, mj_envs' object joints before the action
    elements: np.ndarray  # steps x k, gymnasium-robotics' element joints after the action


def _code(path: Path) -> str:
    """The code of a module without its comments and docstrings (an edit of the prose keeps the cache)."""
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if isinstance(body, list) and body and isinstance(body[0], ast.Expr) and \
                isinstance(body[0].value, ast.Constant) and isinstance(body[0].value.value, str):
            node.body = body[1:] or [ast.Pass()]
    return ast.dump(tree)


def code_digest() -> str:
    """Digest of the code an episode depends on (environment, script, planner: their code, not their prose) and
    the simulator versions: a cached episode is reused only by the code that produced it."""
    digest = hashlib.blake2b(digest_size=8)
    for name in PLANNED_CODE:
        digest.update(_code(Path(__file__).parent / name).encode())
    digest.update(json.dumps(versions(), sort_keys=True).encode())
    return digest.hexdigest()


def default_episode_cache() -> Path:
    return Path(os.environ.get("SLOTMIM_CACHE", Path.home() / ".cache" / "slotmim")) / "kitchen-episodes"


def demonstrate(env: KitchenEnv, seed: int, horizon: int | None = None, cache: Path | None = None) -> Episode:
    """``env``'s task demonstrated from ``env.reset(seed)`` for ``horizon`` steps; with ``cache`` (a folder), a
    planned episode is read from there when this code already produced it, and stored there otherwise (planning
    costs about a second a step; a script's episode is cheaper to run again than to read, so it is not cached)."""
    horizon = horizon or env.spec.horizon
    name = DEMONSTRATORS[env.task]
    path = None
    if cache is not None and name == "planner":
        path = Path(cache) / f"{env.task}-{code_digest()}-{int(seed)}-{horizon}.npz"
        if path.is_file():
            with np.load(path, allow_pickle=False) as z:
                return Episode(int(seed), name, **{k: z[k] for k in z.files})
    env.reset(seed)
    act = make_demonstrator(env, seed)
    rows = []
    for _ in range(horizon):
        state, objects = env.observed_qpos.copy(), env.object_state()
        action = np.asarray(act(env), dtype=np.float64)
        env.step(action)
        rows.append((action, env.flags["hu"], env.flags["gymnasium"], state, objects, env.element_state()))
    columns = [np.stack([r[i] for r in rows]) for i in range(6)]
    episode = Episode(int(seed), name, *columns)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp.npz")
        np.savez(tmp, **{k: getattr(episode, k) for k in ("actions", "success", "gymnasium", "states", "objects",
                                                          "elements")})
        os.replace(tmp, path)  # whole or not at all: a later run never reads a half-written episode
    return episode
