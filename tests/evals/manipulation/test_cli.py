"""slotmim-eval manipulation without an encoder (evals.manipulation.cli)."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner


@pytest.fixture(autouse=True)
def one_torch_thread():
    from evals.encoder import torch_threads

    with torch_threads(1):
        yield


def test_manipulation_cli_needs_an_encoder(tmp_path):
    from evals.cli import app

    result = CliRunner().invoke(app, ["manipulation", "--preset", "paper", "--out", str(tmp_path / "r")])
    assert result.exit_code == 2
    assert result.output.strip() == "error: preset 'paper' names no encoder; pass --encoder SPEC"
    assert not (tmp_path / "r").exists()
