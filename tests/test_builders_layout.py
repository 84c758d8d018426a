"""The builder's import graph, read from the source with `ast`: no import circle, the stages never
reach back up into the readers (`sources/`), and the README's layout table names every module.

The flow is reader -> plan -> content checks -> shard writer -> catalog, with `build.py` as the
driver. Groups and what each may import (besides the standard library and third-party packages):

| group    | modules                                                    | may import              |
| -------- | ---------------------------------------------------------- | ----------------------- |
| core     | records, schemas, listing, recipes, the package            | core                    |
| readers  | sources/**                                                 | core, readers           |
| tools    | sampling, images, shards, runner, hashing                  | core, tools             |
| stages   | plan, content                                              | core, tools, stages     |
| driver   | build, stats, verify, query, sample_data, anything new     | all but cli             |
| cli      | cli                                                        | all                     |
"""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "builders"

GROUPS = {
    "core": {"builders", "builders.records", "builders.schemas", "builders.listing", "builders.recipes"},
    "tools": {"builders.sampling", "builders.images", "builders.shards", "builders.runner", "builders.hashing"},
    "stages": {"builders.plan", "builders.content"},
    "cli": {"builders.cli"},
}
MAY_IMPORT = {
    "core": {"core"},
    "readers": {"core", "readers"},
    "tools": {"core", "tools"},
    "stages": {"core", "tools", "stages"},
    "driver": {"core", "readers", "tools", "stages", "driver"},
    "cli": {"core", "readers", "tools", "stages", "driver", "cli"},
}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def group_of(module: str) -> str:
    if module == "builders.sources" or module.startswith("builders.sources."):
        return "readers"
    for name, members in GROUPS.items():
        if module in members:
            return name
    return "driver"


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or \
        (isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def imports_of(path: Path, modules: set[str], roots: tuple[str, ...] = ("builders",)) -> set[str]:
    """Modules of the ``roots`` packages (default builders.*) imported anywhere in the file (function bodies
    included; `if TYPE_CHECKING:` blocks excluded: they never run)."""
    me = module_name(path)
    package = me if path.name == "__init__.py" else me.rsplit(".", 1)[0]
    found: set[str] = set()

    def resolve(name: str) -> str | None:
        while name and name not in modules:  # a name imported from a module: the module
            name = name.rsplit(".", 1)[0] if "." in name else ""
        return name or None

    class Visitor(ast.NodeVisitor):
        def visit_If(self, node: ast.If) -> None:
            if _is_type_checking(node):
                for child in node.orelse:
                    self.visit(child)
                return
            self.generic_visit(node)

        def visit_Import(self, node: ast.Import) -> None:
            for alias in node.names:
                if alias.name.split(".")[0] in roots:
                    found.add(resolve(alias.name))

        def visit_ImportFrom(self, node: ast.ImportFrom) -> None:
            if node.level:
                base = package.split(".")
                base = base[:len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            elif node.module and node.module.split(".")[0] in roots:
                target = node.module
            else:
                return
            for alias in node.names:  # `from . import register` vs `from . import plan`
                sub = f"{target}.{alias.name}"
                found.add(sub if sub in modules else resolve(target))

    Visitor().visit(ast.parse(path.read_text(), filename=str(path)))
    found.discard(None)
    found.discard(me)
    return found


def graph(roots: tuple[str, ...] = ("builders",)) -> dict[str, set[str]]:
    files = sorted(f for root in roots for f in (REPO / root).rglob("*.py"))
    modules = {module_name(f) for f in files}
    return {module_name(f): imports_of(f, modules, roots) for f in files}


ALL_PACKAGES = ("builders", "slotmim", "evals", "slotmim_data", "study")


def test_builders_import_graph_has_no_circle():
    assert not circles_in(graph()), f"import circles among builders modules: {circles_in(graph())}"


def test_no_import_circle_within_or_across_the_four_packages():
    """builders, slotmim, evals and slotmim_data together: no circle (evals may import slotmim and
    builders, all may import slotmim_data; nothing imports back)."""
    circles = circles_in(graph(ALL_PACKAGES))
    assert not circles, f"import circles: {circles}"


def circles_in(g: dict[str, set[str]]) -> list[list[str]]:
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    circles = []

    def visit(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(g.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                circles.append(sorted(comp))

    for v in sorted(g):
        if v not in index:
            visit(v)
    return circles


def test_stages_never_import_back_up():
    bad = []
    for module, targets in graph().items():
        mine = group_of(module)
        for target in sorted(targets):
            theirs = group_of(target)
            if theirs not in MAY_IMPORT[mine]:
                bad.append(f"{module} ({mine}) imports {target} ({theirs})")
    assert not bad, "imports against the flow (see this file's docstring):\n" + "\n".join(bad)


def test_the_checker_sees_relative_and_function_level_imports(tmp_path):
    """The checker itself: a relative import inside a function counts; a TYPE_CHECKING one does not."""
    pkg = PACKAGE / "plan.py"
    found = imports_of(pkg, set(graph()))
    assert "builders.records" in found and "builders.sampling" in found
    assert "builders.sources.base" not in found and "builders.recipes" not in found  # TYPE_CHECKING only
    ego = imports_of(PACKAGE / "sources" / "ego4d" / "__init__.py", set(graph()))
    assert {"builders.records", "builders.sources", "builders.sources.ego4d.decode"} <= ego


def test_readme_layout_table_names_every_builders_module():
    """Every file of the package is named, as `path/under/builders.py` (a package as `its/folder/`),
    in the README's table of the builder's modules (the section that starts "The builder's modules")."""
    readme = (REPO / "README.md").read_text()
    start = readme.index("The builder's modules")
    end = readme.find("\n#", start)
    section = readme[start:end if end > 0 else None]
    missing = []
    for f in sorted(PACKAGE.rglob("*.py")):
        if f == PACKAGE / "__init__.py":
            continue
        rel = f.relative_to(PACKAGE)
        name = f"{rel.parent.as_posix()}/" if rel.name == "__init__.py" else rel.as_posix()  # a package: its folder
        if f"`{name}`" not in section:
            missing.append(name)
    assert not missing, f"README's table of the builder's modules does not name: {', '.join(missing)}"


SECTIONS = {  # package -> the README sentence its module table starts with
    "slotmim": "The training package's modules",
    "evals": "The evaluation package's modules",
    "slotmim_data": "The shared layer's modules",
    "study": "The study package's modules",
}


def test_nothing_imports_the_study():
    """`study` is the top of the stack: it imports the other packages, none of them imports it."""
    g = graph(ALL_PACKAGES)
    bad = sorted(f"{m} imports {t}" for m, targets in g.items() if not m.startswith("study")
                 for t in targets if t == "study" or t.startswith("study."))
    assert not bad, "imports of the study package from below it: " + ", ".join(bad)
    assert any(t.startswith("evals") for t in g["study.work"])  # the checker sees the study's own imports


def test_readme_names_every_module_of_the_other_packages():
    """Every file of slotmim/, evals/ and slotmim_data/ is named (as `path/under/package.py`, a
    subpackage as `its/folder/`) in the README's section for its package."""
    readme = (REPO / "README.md").read_text()
    missing = []
    for package, opening in SECTIONS.items():
        start = readme.index(opening)
        end = readme.find("\n\n", readme.find("\n\n", start) + 2)  # the opening line and its table
        section = readme[start:end if end > 0 else None]
        root = REPO / package
        for f in sorted(root.rglob("*.py")):
            if f == root / "__init__.py":
                continue
            rel = f.relative_to(root)
            name = f"{rel.parent.as_posix()}/" if rel.name == "__init__.py" else rel.as_posix()
            if f"`{name}`" not in section:
                missing.append(f"{package}/{name}")
    assert not missing, f"README's module tables do not name: {', '.join(missing)}"
