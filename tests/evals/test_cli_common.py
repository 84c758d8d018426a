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


def test_defaults_from_the_environment(monkeypatch):
    from pathlib import Path

    from evals.cli_common import default_data_root, default_results_dir

    monkeypatch.setenv("SLOTMIM_DATA", "/srv/data")
    monkeypatch.setenv("SLOTMIM_RESULTS", "/srv/results")
    assert (default_data_root(), default_results_dir()) == (Path("/srv/data"), Path("/srv/results"))
    monkeypatch.delenv("SLOTMIM_DATA")
    monkeypatch.delenv("SLOTMIM_RESULTS")
    assert (default_data_root(), default_results_dir()) == (Path("datasets"), Path("runs/evals"))


def test_split_list_casts_each_item_and_names_the_list_it_cannot_read():
    from evals.cli_common import split_list

    assert split_list(None) is None and split_list("a, b,,c") == ["a", "b", "c"]
    assert split_list("1,2", int) == [1, 2]
    assert _message(EvalInputError, split_list, "1,x", int) == "expected a comma-separated list, got '1,x'"


def test_progress_at_a_terminal_keeps_one_bar_per_phase():
    from evals.cli_common import Progress

    with Progress(terminal=True) as progress:
        update = progress.callback("tokens", "frame")
        update(1, 4)
        update(3, 4)
        progress.callback("rollouts")(2, 2)
        bars = {task.description: (task.completed, task.total) for task in progress.bar.tasks}
    assert bars == {"tokens": (3, 4), "rollouts": (2, 2)} and progress.lines == {}
