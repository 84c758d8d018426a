"""Shared fixtures for every test folder: the generated sample raw tree and the demo build (once per
session; `demo_catalog` is the demo build's catalog file), and the slotmim tiny catalog (tiny_catalog,
registered from tests/helpers/slotmim_catalogs.py). Test modules import helpers from `tests.helpers`, never from here.
Folder-specific fixtures sit in each folder's conftest.py."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from tests.helpers import run_cli
from tests.helpers.serve_data import make_named_build

# The slotmim tiny catalog fixture (tiny_catalog), shared by every test module and built once per session; its
# helpers (write_catalog, TINY, SUBPROCESS_ENV) are imported from the module directly.
pytest_plugins = ["tests.helpers.slotmim_catalogs"]

# Offscreen MuJoCo rendering on CPU (Mesa EGL; scripts/bootstrap installs it) unless the user chose.
os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.fixture(scope="session")
def sample_root(tmp_path_factory) -> Path:
    """A data root holding `sample/` (the tree `builders build demo` reads), written by `builders sample-data`."""
    root = tmp_path_factory.mktemp("data")
    run_cli("sample-data", str(root / "sample"))
    return root


@pytest.fixture(scope="session")
def demo_build(sample_root, tmp_path_factory) -> Path:
    """`builders build demo` from the sample tree, once per session; returns the build folder."""
    out = tmp_path_factory.mktemp("catalogs")
    run_cli("build", "demo", "--data-root", str(sample_root), "--out", str(out), "--workers", "2")
    return out / "demo"


@pytest.fixture(scope="session")
def demo_catalog(demo_build) -> Path:
    """The demo build's catalog.parquet: the real `builders build demo` output the trainer tests read (the same
    bytes as a --workers 1 build, which tests/builders/test_runner_resume.py checks)."""
    return demo_build / "catalog.parquet"


@pytest.fixture(scope="session")
def named_build(sample_root, tmp_path_factory) -> Path:
    """The demo build from a raw tree that also carries ImageNet's synset mapping file (class names), once per
    session (the viewer's explorer pages and the browser tests); users that add files work on a copy."""
    return make_named_build(sample_root, tmp_path_factory.mktemp("named"))
