"""evals.weights: what a weights file says about itself (identify_source, an export's metadata) and the tensor
digest behind encoder ids, on hand-written files."""

from __future__ import annotations

import torch
from safetensors.torch import save_file

from evals.weights import identify_source, read_weights, tensor_digest
from slotmim.checkpoint import CHECKPOINT_FORMAT
from slotmim.export import EXPORT_FORMAT


def test_identify_source_of_non_dicts_and_slotmim_train_checkpoints():
    assert identify_source([torch.zeros(2)]) == {} and identify_source(torch.zeros(2)) == {}
    assert identify_source({"format": CHECKPOINT_FORMAT, "config": {"method": "dino"}, "epoch": 3}) == \
        {"source_format": CHECKPOINT_FORMAT, "method": "dino"}
    # a config that is not a table: the method is the default one, not an error here (read_checkpoint says more)
    assert identify_source({"format": CHECKPOINT_FORMAT, "config": "x"}) == \
        {"source_format": CHECKPOINT_FORMAT, "method": "slotmim"}


def test_export_metadata_with_and_without_a_step(tmp_path):
    path = tmp_path / "e.safetensors"
    tensors = {"cls_token": torch.zeros(1, 1, 4)}
    save_file(tensors, str(path), metadata={"format": EXPORT_FORMAT, "method": "mae", "pretrain_dataset": "",
                                            "step": ""})
    state, source = read_weights(path)
    assert set(state) == {"cls_token"}
    assert source == {"source_format": EXPORT_FORMAT, "method": "mae"}  # empty entries left out
    save_file(tensors, str(path), metadata={"format": EXPORT_FORMAT, "source_format": "dino", "step": "40"})
    assert read_weights(path)[1] == {"source_format": "dino", "step": 40}


def test_tensor_digest_covers_empty_tensors_by_name_dtype_and_shape():
    empty = {"a": torch.zeros(0), "b": torch.ones(2)}
    assert tensor_digest(empty) == tensor_digest({"b": torch.ones(2), "a": torch.zeros(0)})  # name order
    assert len({tensor_digest(empty), tensor_digest({**empty, "a": torch.zeros(0, 2)}),
                tensor_digest({**empty, "a": torch.zeros(0, dtype=torch.float16)}),
                tensor_digest({**empty, "b": torch.full((2,), 2.0)})}) == 4
