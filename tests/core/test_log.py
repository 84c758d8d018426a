"""slotmim_core.log: the progress interval from the environment and plain progress lines."""

from __future__ import annotations

import io

import pytest

from slotmim_core.log import PROGRESS_EVERY_ENV, ProgressLines, progress_every


@pytest.mark.parametrize(("value", "want"), [("2.5", 2.5), ("0", 0.0), ("-1", 10.0), ("often", 10.0), ("", 10.0)])
def test_progress_every_from_the_environment(monkeypatch, value, want):
    monkeypatch.setenv(PROGRESS_EVERY_ENV, value)
    assert progress_every() == want


def test_progress_line_without_a_rate_has_no_eta():
    t = [100.0]
    out = io.StringIO()
    lines = ProgressLines("features", total=40, every=0, stream=out, now=lambda: t[0])
    assert lines.line() == "features: 0/40 (0%), elapsed 0:00:00"  # nothing done yet: no rate, no ETA
    t[0] = 104.0
    lines.update(10)
    assert out.getvalue() == "features: 10/40 (25%), 2.5 img/s, elapsed 0:00:04, ETA 0:00:12\n"
