"""evals.cli_common: value checks and friendly import errors."""

from __future__ import annotations

import pytest
import typer

from evals.cli_common import check_values, friendly
from evals.errors import EvalInputError
from tests.helpers import one_line_error as _message


def test_check_values_and_friendly_import_errors(capsys):
    assert _message(EvalInputError, check_values, {"score_threshold": -0.5}) == \
        "--score-threshold must be a finite number of 0 or more, got -0.5"
    check_values({"score_threshold": 0.0, "flag": True, "limit": None})

    @friendly
    def needs_slotmim():
        raise ImportError("No module named 'slotmim.checkpoint'")

    @friendly
    def needs_other():
        raise ImportError("No module named 'leftpad'")

    with pytest.raises(typer.Exit) as info:
        needs_slotmim()
    assert info.value.exit_code == 2
    assert " ".join(capsys.readouterr().err.split()) == \
        "error: the slotmim package is not importable (No module named 'slotmim.checkpoint')"
    with pytest.raises(ImportError, match="leftpad"):  # not ours: a bug, with its traceback
        needs_other()
