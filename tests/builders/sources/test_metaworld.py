"""builders.sources.metaworld: task options and expert/replay failures."""

from __future__ import annotations

import pytest


def test_metaworld_task_options_are_checked(tmp_path):
    from builders.records import LayoutError
    from builders.sources import get_source
    from builders.sources.metaworld import MAX_HORIZON

    with pytest.raises(LayoutError, match="lists no tasks"):
        get_source("metaworld", {"tasks": []}).check(tmp_path, ["train"])
    task = {"name": "hammer-v3", "camera": "corner3", "horizon": MAX_HORIZON + 1}
    with pytest.raises(LayoutError, match=f"has horizon {MAX_HORIZON + 1}; expected 1..{MAX_HORIZON}"):
        get_source("metaworld", {"tasks": [task]}).check(tmp_path, ["train"])
    with pytest.raises(LayoutError, match="has action_repeat 0; expected 1 or more"):
        get_source("metaworld", {"tasks": [{**task, "horizon": 50, "action_repeat": 0}]}).check(tmp_path, ["train"])
    get_source("metaworld", {"tasks": [{**task, "horizon": 50}]}).check(tmp_path, ["train"])  # accepted


def test_metaworld_expert_failure_and_a_replay_that_diverges(tmp_path):
    from builders.records import LayoutError
    from builders.sources import get_source
    from tests.helpers.metaworld_demos import ACTION_REPEAT, TASK

    with pytest.raises(LayoutError, match=rf"the {TASK} expert succeeded .* in only 0 of 1 episodes within 1 steps"):
        list(get_source("metaworld", {"tasks": [{"name": TASK, "camera": "corner", "horizon": 1}],
                                      "max_attempts": 1, "demos_per_task": 1}).records(tmp_path, ["train"]))
    opts = {"tasks": [{"name": TASK, "camera": "corner", "horizon": 100, "action_repeat": ACTION_REPEAT}],
            "demos_per_task": 1, "max_attempts": 20, "width": 32, "height": 24, "resize": 32, "shadows": False,
            "reflections": False, "multisamples": 0}
    src = get_source("metaworld", opts)
    recs = list(src.records(tmp_path, ["train"]))
    picked = [recs[0], recs[2], recs[3]]  # frame 1 is not asked for: replayed, not rendered
    picked[1].meta["action"] = [a + 0.5 for a in picked[1].meta["action"]]  # not what the expert does there
    got = list(src.load(tmp_path, picked))
    assert [(r.frame_index, getattr(p, "reason", "image")) for r, p in got] == [
        (0, "image"), (2, "replay diverged"), (3, "replay diverged")]
    assert got[0][1].size[0] > 0 and f"{picked[1].id}: expert action" in got[1][1].detail
