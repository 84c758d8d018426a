"""evals.manipulation.presets: preset files."""

from __future__ import annotations

import pytest

from evals.errors import EvalInputError
from evals.manipulation.presets import load_preset


@pytest.fixture(autouse=True)
def one_torch_thread():
    from evals.encoder import torch_threads

    with torch_threads(1):
        yield


def test_preset_files(tmp_path):
    with pytest.raises(EvalInputError) as info:
        load_preset(str(tmp_path / "none.toml"))
    assert str(info.value) == f"preset file {tmp_path / 'none.toml'} does not exist"
    with pytest.raises(EvalInputError) as info:
        load_preset("fast")
    assert str(info.value) == "unknown manipulation preset 'fast'; known: cpu-smoke, paper (or pass a .toml file)"
    custom = tmp_path / "mine.toml"
    custom.write_text('base = "cpu-smoke"\nsteps = 7\nhidden = [8]\n')
    config = load_preset(str(custom))
    assert config.preset == "mine" and config.steps == 7 and config.hidden == [8]
    assert config.encoder == "timm:vit_tiny_patch16_224"  # from cpu-smoke
