"""Fixtures shared by the evaluation tests."""

from __future__ import annotations

import pytest

from tests.helpers.voc_trees import separable_images, write_toy_catalog


@pytest.fixture(scope="module")
def two_colour_catalog(tmp_path_factory):
    """Six 40 px images of two separable colours (red, green), labelled: a toy catalog for the readers and k-NN."""
    images, labels = separable_images(3, [(200, 30, 30), (30, 200, 30)], size=40)
    return write_toy_catalog(tmp_path_factory.mktemp("toy"), images, labels)
