"""builders.sources.base: the reader registry."""

from __future__ import annotations

import pytest


def test_register_refuses_a_second_reader_with_the_same_name():
    from builders.sources import register
    from builders.sources.base import Source
    from builders.sources.coco import Coco

    class Fake(Source):
        name = Coco.name

    with pytest.raises(RuntimeError, match="two source readers are named 'coco'"):
        register(Fake)
    assert register(Coco) is Coco
