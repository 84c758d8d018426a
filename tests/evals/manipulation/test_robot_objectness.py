"""evals.manipulation.robot_objectness: role masks replayed from a catalog (and a replay that diverges),
masks already at the encoder's size."""

from __future__ import annotations

import numpy as np
import pytest

from evals.errors import EvalInputError
from evals.manipulation.robot_objectness import _resize_mask, render_role_masks
from tests.helpers.metaworld_demos import TASK, tiny_demo_catalog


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


def test_frames_where_no_role_is_visible_are_left_unscored(tmp_path_factory, monkeypatch):
    """A frame whose role mask is empty (object and target hidden behind the arm) is counted but not scored; a
    task with no scored frame has no Jaccard (NaN), and the fraction asked for is the one used."""
    from evals.encoders import load_encoder
    from evals.manipulation import robot_objectness
    from tests.helpers.metaworld_demos import SIZE

    def hidden(demos, rows):  # what render_role_masks gives when the arm covers both roles in every frame
        return {row: np.zeros((SIZE, SIZE), dtype=np.uint8) for row in rows}

    monkeypatch.setattr(robot_objectness, "render_role_masks", hidden)
    encoder = load_encoder("timm:vit_tiny_patch16_224", img_size=SIZE)
    result = robot_objectness.evaluate_robot_objectness(encoder, tiny_demo_catalog(tmp_path_factory), every=45,
                                                        demos_per_task=1, fraction=0.5)
    assert (result["fraction"], result["map_kind"]) == (0.5, "attention")
    assert (result["num_images"], result["num_images_scored"]) == (2, 0) and np.isnan(result["jaccard"])
    task = result["per_task"][TASK]
    assert (task["num_images"], task["num_images_scored"], task["roles"]) == (2, 0, {})
    assert np.isnan(task["jaccard"]) and all(r["count"] == 0 for r in result["roles"].values())
