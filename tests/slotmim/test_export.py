"""slotmim.export's reading side on hand-written files: metadata that names no timm architecture, timm kwargs
that are not the integers an export writes, and empty integer entries."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import save_file

from slotmim.errors import SlotMIMError
from slotmim.export import EXPORT_FORMAT, create_timm_backbone, export_int


def _refusal(path, **meta) -> str:
    save_file({"w": torch.zeros(2)}, str(path), metadata={"format": EXPORT_FORMAT, **meta})
    with pytest.raises(SlotMIMError) as info:
        create_timm_backbone(path)
    assert "\n" not in str(info.value)
    return str(info.value)


@pytest.mark.parametrize("name", [None, "", "no_such_vit_patch16"])
def test_timm_model_metadata_must_name_a_timm_architecture(tmp_path, name):
    path = tmp_path / "e.safetensors"
    meta = {} if name is None else {"timm_model": name}
    assert _refusal(path, **meta) == (
        f"{path}: its timm_model metadata {name!r} is not a timm architecture; "
        "write it again with `slotmim-eval convert` or `slotmim-train export`")


@pytest.mark.parametrize("key, value", [("depth", True), ("img_size", 0), ("img_size", 5000), ("patch_size", "8"),
                                        ("depth", 1.0)])
def test_timm_kwargs_must_be_integers_in_range(tmp_path, key, value):
    path = tmp_path / "e.safetensors"
    kwargs = {"img_size": 32, "patch_size": 8, "depth": 1, key: value}
    assert _refusal(path, timm_model="vit_tiny_patch16_224", timm_kwargs=json.dumps(kwargs)) == (
        f"{path}: its timm_kwargs {key}={value!r} is not an integer in [1, 4096]; export it again")


def test_export_int_reads_integers_and_leaves_empty_entries_out(tmp_path):
    path = tmp_path / "e.safetensors"
    meta = {"step": "12", "img_size": "", "bad": "1.5"}
    assert export_int(meta, "step", path) == 12
    assert export_int(meta, "img_size", path) is None and export_int(meta, "embed_dim", path) is None
    with pytest.raises(SlotMIMError) as info:
        export_int(meta, "bad", path)
    assert str(info.value) == f"{path}: its 'bad' metadata is '1.5', not an integer; export it again"


def test_tensors_that_do_not_fit_the_named_architecture(tmp_path):
    path = tmp_path / "e.safetensors"
    text = _refusal(path, timm_model="vit_tiny_patch16_224",
                    timm_kwargs=json.dumps({"img_size": 32, "patch_size": 8, "depth": 1}))
    assert text.startswith(f"{path} does not fit the architecture its metadata names (Error(s) in loading state_dict")
    assert text.endswith("; the file is damaged or was edited")


def test_metadata_naming_an_architecture_that_takes_none_of_the_kwargs(tmp_path):
    path = tmp_path / "e.safetensors"
    text = _refusal(path, timm_model="resnet18", timm_kwargs=json.dumps({"patch_size": 8}))
    assert text.startswith(f"exported backbone {path}: its timm_model/timm_kwargs metadata does not build a model "
                           "(TypeError: ")
    assert text.endswith("; write it again with `slotmim-train export`")
