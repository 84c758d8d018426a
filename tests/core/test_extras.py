"""slotmim_core.extras: a missing optional extra is one line."""

from __future__ import annotations

import pytest

from slotmim_core.errors import UserError
from slotmim_core.extras import MissingExtra, require


def test_missing_extra_is_one_line():
    with pytest.raises(MissingExtra, match=r"Ego4D needs the video extra .*pip install 'slotmim-data\[video\]'"):
        require("av_not_installed_here", "Ego4D", extra="video")
    assert issubclass(MissingExtra, UserError) and issubclass(MissingExtra, ImportError)
    assert require("json").dumps([]) == "[]"
