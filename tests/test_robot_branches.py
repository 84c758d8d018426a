"""Robot-suite edge branches with real MuJoCo (no rendering but where a test says so): unknown tasks and
experts, physics-only environments asked for pixels, tasks without role bodies or with a missing body, a
replay that diverges from its catalog, and role masks already at the encoder's size."""

from __future__ import annotations

import numpy as np
import pytest

from evals.errors import EvalInputError
from evals.manipulation.robot_objectness import _resize_mask, render_role_masks
from slotmim_data.robots.metaworld import env as mw_env
from slotmim_data.robots.metaworld import expert_policy
from slotmim_data.robots.metaworld.env import MetaWorldEnv, MetaWorldError
from tests.helpers.metaworld_demos import TASK, tiny_demo_catalog


def _message(exc_type, fn, *args, **kwargs) -> str:
    with pytest.raises(exc_type) as info:
        fn(*args, **kwargs)
    assert "\n" not in str(info.value)
    return str(info.value)


def test_unknown_task_and_expert():
    text = _message(MetaWorldError, MetaWorldEnv, "reach-v9")
    assert text.startswith("unknown Meta-World task 'reach-v9'; expected a v3 task name such as hammer-v3 or "
                           "door-open-v3 (") and text.endswith(" exist)")
    assert _message(MetaWorldError, expert_policy, "reach-v9") == (
        "Meta-World has no scripted expert for task 'reach-v9'; tasks end in -v3, e.g. hammer-v3 "
        "(see metaworld.policies.ENV_POLICY_MAP)")


def test_physics_only_env_and_role_bodies(monkeypatch):
    with MetaWorldEnv("reach-v3") as env:  # camera=None: physics only
        assert env.flip is False
        assert _message(MetaWorldError, env.render) == \
            "MetaWorldEnv(reach-v3) was made without a camera; pass camera= to render"
        assert "reach-v3" not in mw_env.ROLE_BODIES
        text = _message(MetaWorldError, env.role_geoms)
        assert text.startswith("no object/target bodies are defined for task reach-v3; known: ")
        assert text.endswith(" (slotmim_data/robots/metaworld/env.py)")
        monkeypatch.setitem(mw_env.ROLE_BODIES, "reach-v3", {"object": "no_such_body"})
        assert _message(MetaWorldError, env.role_geoms) == \
            "task reach-v3 has no body 'no_such_body' (role object)"


def test_replay_that_diverges_from_the_catalog(tmp_path_factory):
    from evals.manipulation.demos import read_demos

    demos = read_demos(tiny_demo_catalog(tmp_path_factory), [TASK], 1)[TASK]
    good = render_role_masks(demos, [0])  # replays one step, renders the role mask of the first frame
    assert list(good) == [0] and good[0].dtype == np.uint8 and set(np.unique(good[0])) <= {0, 1, 2}
    recorded = demos.actions[0].copy()
    demos.actions[0] = recorded + 0.5
    with pytest.raises(EvalInputError) as info:
        render_role_masks(demos, [0])
    text = str(info.value)
    assert text.startswith(f"replaying {demos.ids[0]} diverged from the catalog (expert action ")
    assert f"!= recorded {demos.actions[0].tolist()}); was the catalog built with another Meta-World/MuJoCo " \
        "version? Rebuild it" in text


def test_role_masks_keep_their_size_when_they_fit():
    mask = np.zeros((8, 8), dtype=np.uint8)
    mask[2:4, 2:4] = 1
    assert _resize_mask(mask, 8) is mask
    small = _resize_mask(mask, 4)  # nearest: labels stay labels
    assert small.shape == (4, 4) and small.dtype == np.uint8 and set(np.unique(small)) == {0, 1}
