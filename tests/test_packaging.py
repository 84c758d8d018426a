"""pyproject.toml states true floors and extras that match what the code imports."""

from __future__ import annotations

import re
import tomllib

from slotmim_core.extras import EXTRA_OF
from tests.helpers import REPO

PROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]

# What the code needs of each dependency, and the first release that has it.
FLOORS = {
    "numpy": ("2.0", "np.bitwise_count (pHash distances)"),
    "duckdb": ("1.3", "SET allowed_paths / allowed_directories (the query sandbox)"),
    "av": ("17", "Stream.index_entries (the Ego4D frame table)"),
    "torch": ("2.3", 'torch.amp.GradScaler("cuda")'),
    "timm": ("1.0", "VisionTransformer._pos_embed / patch_drop / norm_pre"),
}
CEILINGS = {"timm": "2"}  # private timm attributes are used: a 2.x may rename them


def _requirements() -> dict[str, str]:
    reqs = {}
    for spec in PROJECT["dependencies"] + [s for group in PROJECT["optional-dependencies"].values() for s in group]:
        match = re.fullmatch(r"([A-Za-z0-9_.-]+)(\[[^\]]*\])?\s*(.*)", spec)
        assert match, spec
        if match.group(1) != "slotmim-data":
            reqs[match.group(1).lower()] = match.group(3)
    return reqs


def _version(text: str) -> tuple[int, ...]:
    return tuple(int(p) for p in text.split("."))


def test_floors_are_the_releases_the_code_needs():
    reqs = _requirements()
    for name, (floor, why) in FLOORS.items():
        spec = reqs[name]
        lower = re.search(r">=\s*([0-9.]+)", spec)
        assert lower and _version(lower.group(1)) >= _version(floor), f"{name} needs >={floor} for {why}: {spec!r}"
    for name, ceiling in CEILINGS.items():
        assert f"<{ceiling}" in reqs[name].replace(" ", ""), f"{name} needs <{ceiling}: {reqs[name]!r}"


def test_core_is_the_builder_and_extras_match_the_code():
    core = {re.split(r"[<>=\[ ]", s)[0].lower() for s in PROJECT["dependencies"]}
    assert core == {"numpy", "pillow", "pyarrow", "duckdb", "typer", "rich", "simplejpeg"}
    extras = PROJECT["optional-dependencies"]
    for module, extra in EXTRA_OF.items():
        dist = {"gymnasium_robotics": "gymnasium-robotics"}.get(module, module)
        names = {re.split(r"[<>=\[ ]", s)[0].lower() for s in extras[extra]}
        assert dist in names, f"slotmim_core.extras says {module} comes with [{extra}], pyproject.toml does not"
    assert set(extras["all"][0].split("[")[1].rstrip("]").split(",")) == set(extras) - {"all", "dev"}


def test_installed_versions_meet_the_floors():
    from importlib.metadata import version

    for name, (floor, why) in FLOORS.items():
        installed = _version(re.match(r"[0-9.]+", version(name)).group(0).rstrip("."))
        assert installed >= _version(floor), f"installed {name} {version(name)} is older than {floor} ({why})"


def test_the_builders_script_adds_serve_on_top_and_the_viewer_ships_its_files():
    """`builders` is viewer.cli:main: the builder's command line with `serve` after `query` (the builder's own
    app stays without it: it may not import the viewer), and package data names every template and static file."""
    import importlib

    import builders.cli
    import viewer.cli

    module, func = PROJECT["scripts"]["builders"].split(":")
    assert (module, func) == ("viewer.cli", "main") and callable(getattr(importlib.import_module(module), func))
    names = [c.name or c.callback.__name__ for c in viewer.cli.app.registered_commands]
    assert names == ["list", "sample-data", "build", "query", "serve", "stats", "verify"]
    assert "serve" not in [c.name or c.callback.__name__ for c in builders.cli.app.registered_commands]
    setup = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert "viewer*" in setup["packages"]["find"]["include"]
    globs = setup["package-data"]["viewer"]
    shipped = [f for f in (REPO / "viewer").rglob("*")
               if f.is_file() and f.suffix not in (".py", ".pyc") and "__pycache__" not in f.parts]
    assert shipped and all(any(f.relative_to(REPO / "viewer").match(g) for g in globs) for f in shipped)
