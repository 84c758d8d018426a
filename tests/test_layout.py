"""The builder's import graph, read from the source with `ast`: no import circle, the stages never
reach back up into the readers (`sources/`), the packages form a strict stack (`stack_violations`), and the
README's layout tables name every module.

The package stack (DESIGN.md), bottom to top: the core (`slotmim_core`); `builders` and `slotmim` on it;
`evals` on them; the viewer (`viewer`, `builders serve`) and the study (`study`) at the top. An import may
only go down: never up, never sideways (`builders` and `slotmim` do not import each other). Every way a
module gets loaded counts: module-level, function-level and `TYPE_CHECKING` imports, and string loads through
`importlib.import_module` / `__import__` (the registries').

Function-level imports of the packages' own modules stay under a cap (`FUNCTION_LEVEL_IMPORTS_CAP`), each with
a one-line reason comment on its line (`function_level_imports`).

The flow is reader -> plan -> content checks -> shard writer -> catalog, with `build.py` as the
driver. Groups and what each may import (besides the standard library and third-party packages):

| group    | modules                                                    | may import              |
| -------- | ---------------------------------------------------------- | ----------------------- |
| core     | records, schemas, listing, recipes, the package            | core                    |
| readers  | sources/**                                                 | core, readers           |
| tools    | sampling, images, shards, runner, shard_task, hashing      | core, tools             |
| stages   | plan, content                                              | core, tools, stages     |
| driver   | build, stats, verify, query, sample_data, anything new     | all but cli             |
| cli      | cli                                                        | all                     |
"""

from __future__ import annotations

import ast
import io
import re
import tokenize
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "builders"

GROUPS = {
    "core": {"builders", "builders.records", "builders.schemas", "builders.listing", "builders.recipes"},
    "tools": {"builders.sampling", "builders.images", "builders.shards", "builders.runner", "builders.shard_task",
              "builders.hashing"},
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


ALL_PACKAGES = ("builders", "slotmim", "evals", "slotmim_core", "viewer", "study")  # a missing folder: no files


def test_builders_import_graph_has_no_circle():
    assert not circles_in(graph()), f"import circles among builders modules: {circles_in(graph())}"


def test_no_import_circle_within_or_across_the_packages():
    """builders, slotmim, evals, slotmim_core, viewer (and study) together: no circle, counting every way a
    module gets loaded at run time or for the type checker (`load_graph`: module-level, function-level,
    `TYPE_CHECKING` imports and `importlib` string loads)."""
    circles = circle_report(load_graph(REPO))
    assert not circles, "import circles (each edge: file:line, how):\n" + "\n".join(circles)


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
    assert {"builders.records", "builders.sources.base", "builders.sources.ego4d.decode"} <= ego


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
    "slotmim_core": "The shared layer's modules",
    "viewer": "The viewer's modules",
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
    """Every file of slotmim/, evals/, slotmim_core/ and viewer/ is named (as `path/under/package.py`, a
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


STACK = {"slotmim_core": 0, "builders": 1, "slotmim": 1, "evals": 2, "viewer": 3, "study": 3}  # level: may import lower
LOADERS = {"import_module", "__import__"}  # importlib.import_module(...), import_module(...), __import__(...)


def loads_of(path: Path, module: str) -> list[tuple[int, str, str]]:
    """(line, absolute module name, how) for every load of another module in the file: ``import`` and
    ``from ... import`` anywhere (how: "module-level", "function-level" or "TYPE_CHECKING") and string loads
    (how: "importlib"; an f-string counts by its literal head, `f"slotmim.methods.{name}"` -> slotmim.methods.,
    `f"{__name__}.{x}"` -> this module). Relative imports stay inside their package and are left out."""
    found: list[tuple[int, str, str]] = []

    def string_load(call: ast.Call) -> str | None:
        func = call.func
        name = func.attr if isinstance(func, ast.Attribute) else func.id if isinstance(func, ast.Name) else None
        if name not in LOADERS or not call.args:
            return None
        arg = call.args[0]
        if isinstance(arg, ast.Constant) and isinstance(arg.value, str) and not arg.value.startswith("."):
            return arg.value
        if isinstance(arg, ast.JoinedStr) and arg.values:
            head = arg.values[0]
            if isinstance(head, ast.Constant) and "." in head.value:  # the package is spelled out
                return head.value
            if isinstance(head, ast.FormattedValue) and getattr(head.value, "id", None) == "__name__":
                return module
        return None

    def walk(node: ast.AST, how: str) -> None:
        if isinstance(node, ast.Import):
            found.extend((node.lineno, alias.name, how) for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and not node.level and node.module:
            found.append((node.lineno, node.module, how))
        elif isinstance(node, ast.Call) and (target := string_load(node)) is not None:
            found.append((node.lineno, target, "importlib"))
        inner = "function-level" if how == "module-level" and isinstance(
            node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)) else how
        for child in ast.iter_child_nodes(node):
            guarded = isinstance(node, ast.If) and _is_type_checking(node) and child in node.body
            walk(child, "TYPE_CHECKING" if guarded else inner)

    walk(ast.parse(path.read_text(), filename=str(path)), "module-level")
    return found


def member_loads_of(path: Path, module: str) -> list[tuple[int, str, str]]:
    """`loads_of` plus what it leaves out for the stack check but a circle needs: relative imports (made
    absolute) and, for ``from X import name``, the candidate submodule ``X.name`` (kept when it is a module)."""
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found = loads_of(path, module)

    def walk(node: ast.AST, how: str) -> None:
        if isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                base = ".".join(parts[:len(parts) - (node.level - 1)] + ([node.module] if node.module else []))
                found.append((node.lineno, base, how))
            found.extend((node.lineno, f"{base}.{alias.name}", how) for alias in node.names)
        inner = "function-level" if how == "module-level" and isinstance(
            node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)) else how
        for child in ast.iter_child_nodes(node):
            guarded = isinstance(node, ast.If) and _is_type_checking(node) and child in node.body
            walk(child, "TYPE_CHECKING" if guarded else inner)

    walk(ast.parse(path.read_text(), filename=str(path)), "module-level")
    return found


def load_graph(root: Path, packages: tuple[str, ...] = ALL_PACKAGES) -> dict[str, dict[str, str]]:
    """module -> {module it loads: "path:line how"} over ``root``'s packages, every kind of load counted
    (`member_loads_of`); a name resolves to the longest known module it starts with, and a string load of a
    package prefix (``f"slotmim.methods.{name}"``) to every module under it."""
    files = {}
    for package in packages:
        for f in sorted((root / package).rglob("*.py")):
            parts = list(f.relative_to(root).with_suffix("").parts)
            files[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = f
    out: dict[str, dict[str, str]] = {}
    for module, f in files.items():
        edges = out.setdefault(module, {})
        for line, target, how in member_loads_of(f, module):
            if target.endswith("."):
                hits = [m for m in files if m.startswith(target)]
            else:
                name = target
                while name and name not in files:
                    name = name.rpartition(".")[0]
                hits = [name] if name else []
            for hit in hits:
                if hit != module:
                    edges.setdefault(hit, f"{f.relative_to(root).as_posix()}:{line} {how}")
    return out


def circle_report(g: dict[str, dict[str, str]]) -> list[str]:
    """One line per circle: its modules, then each edge inside it with where and how it is loaded."""
    lines = []
    for circle in circles_in({m: set(t) for m, t in g.items()}):
        members = set(circle)
        edges = [f"{m} -> {t} ({where})" for m in circle for t, where in sorted(g[m].items()) if t in members]
        lines.append(f"{', '.join(circle)}: " + "; ".join(edges))
    return lines


def test_the_circle_checker_sees_function_level_and_importlib_edges(tmp_path):
    """The checker on a throwaway tree: a circle closed by a function-level import, one closed by an
    `importlib` load (an f-string of a package prefix), one closed by a `TYPE_CHECKING` import and one by a
    relative import are each reported; a tree without them has none."""
    files = {
        "slotmim/__init__.py": "",
        "slotmim/config.py": "def validate():\n    from slotmim.methods import check  # closes a circle\n",
        "slotmim/methods/__init__.py": "from slotmim.config import validate\n\n\ndef check():\n    pass\n",
        "slotmim/data.py": "import importlib\n\n\ndef stream(name):\n"
                           "    return importlib.import_module(f'slotmim.streams.{name}')\n",
        "slotmim/streams/__init__.py": "",
        "slotmim/streams/two.py": "from slotmim.data import stream\n",
        "evals/__init__.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from evals.b import B\n",
        "evals/b.py": "import evals\n",
        "builders/__init__.py": "",
        "builders/plan.py": "from builders import records\n",
        "builders/records.py": "from .plan import Plan\n",
    }
    for rel, text in files.items():
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(text)
    assert circle_report(load_graph(tmp_path)) == [
        "builders.plan, builders.records: builders.plan -> builders.records (builders/plan.py:1 module-level); "
        "builders.records -> builders.plan (builders/records.py:1 module-level)",
        "evals, evals.b: evals -> evals.b (evals/__init__.py:3 TYPE_CHECKING); "
        "evals.b -> evals (evals/b.py:1 module-level)",
        "slotmim.config, slotmim.methods: slotmim.config -> slotmim.methods (slotmim/config.py:2 function-level); "
        "slotmim.methods -> slotmim.config (slotmim/methods/__init__.py:1 module-level)",
        "slotmim.data, slotmim.streams.two: slotmim.data -> slotmim.streams.two (slotmim/data.py:5 importlib); "
        "slotmim.streams.two -> slotmim.data (slotmim/streams/two.py:1 module-level)",
    ]
    for rel in ("slotmim/config.py", "slotmim/data.py", "evals/__init__.py", "builders/records.py"):
        (tmp_path / rel).write_text("import os\n")
    assert circle_report(load_graph(tmp_path)) == []


def stack_violations(root: Path) -> list[str]:
    """Every load under ``root``'s stack packages (those of STACK that exist there) that goes up the stack or
    sideways, as "path:line: PKG imports MODULE (how; up|sideways)"."""
    bad = []
    for package, level in STACK.items():
        for f in sorted((root / package).rglob("*.py")):
            parts = list(f.relative_to(root).with_suffix("").parts)
            module = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            for line, target, how in loads_of(f, module):
                top = target.split(".")[0]
                if top in STACK and top != package and STACK[top] >= level:
                    way = "up" if STACK[top] > level else "sideways"
                    bad.append(f"{f.relative_to(root).as_posix()}:{line}: {package} imports {target.rstrip('.')} "
                               f"({how}; {way})")
    return bad


def test_the_packages_form_a_strict_stack():
    bad = stack_violations(REPO)
    assert not bad, "imports that go up or sideways in the package stack (see this file's docstring):\n" + \
        "\n".join(bad)


def test_the_stack_checker_sees_every_kind_of_load(tmp_path):
    """The checker on a throwaway tree: an upward function-level import, an upward `importlib` load (plain and
    f-string), a sideways `TYPE_CHECKING` import and a sideways module-level one are each reported; the
    allowed downward imports, relative imports and this-package loads are not."""
    files = {
        "slotmim_core/__init__.py": "import os\n",
        "slotmim_core/core.py": "def late():\n    from evals.report import tables  # up\n    return tables\n",
        "builders/__init__.py": "from slotmim_core import core\nfrom . import plan\n",
        "builders/plan.py": "import importlib\n\n\ndef reader(name):\n"
                            "    return importlib.import_module(f'{__name__}.{name}')\n",
        "builders/load.py": "import importlib\nREG = importlib.import_module('viewer.app')  # up\n",
        "slotmim/__init__.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n"
                               "    from builders.plan import Plan  # sideways\nelse:\n    Plan = None\n",
        "slotmim/methods.py": "from importlib import import_module\n\n\ndef method(name):\n"
                              "    return import_module(f'evals.methods.{name}')  # up\n",
        "slotmim/loader.py": "import builders.plan  # sideways\n",
        "evals/__init__.py": "import builders\nfrom slotmim import methods\nfrom slotmim_core.core import late\n",
        "viewer/__init__.py": "import evals\nfrom builders import plan\n\n\ndef f():\n    import slotmim_core\n",
    }
    for rel, text in files.items():
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(text)
    assert stack_violations(tmp_path) == [
        "slotmim_core/core.py:2: slotmim_core imports evals.report (function-level; up)",
        "builders/load.py:2: builders imports viewer.app (importlib; up)",
        "slotmim/__init__.py:3: slotmim imports builders.plan (TYPE_CHECKING; sideways)",
        "slotmim/loader.py:1: slotmim imports builders.plan (module-level; sideways)",
        "slotmim/methods.py:5: slotmim imports evals.methods (importlib; up)",
    ]
    (tmp_path / "study").mkdir()  # the top of the stack, beside the viewer: the viewer may not import it
    (tmp_path / "study" / "__init__.py").write_text("import viewer\nimport evals\n")
    assert stack_violations(tmp_path)[-1] == "study/__init__.py:1: study imports viewer (module-level; sideways)"


# Function-level imports of the packages' own modules over all of them (issue 20: 96, then 37, now 8). Each one
# hides an edge of the import graph, so each says why on its line; lower the cap when one goes away.
FUNCTION_LEVEL_IMPORTS_CAP = 8
_DIRECTIVES = re.compile(r"noqa(:\s*[A-Z]+[0-9]+(\s*,\s*[A-Z]+[0-9]+)*)?"  # noqa: X123, Y4
                         r"|type:\s*ignore(\[[^\]]*\])?|pragma:\s*no\s+cover")


def _reason(comment: str | None) -> str | None:
    """A comment's reason: its text without linter directives (`noqa: X`, `type: ignore`, `pragma: no cover`),
    when at least two words remain."""
    if comment is None:
        return None
    text = _DIRECTIVES.sub("", comment.lstrip("#")).strip(" -:;,")
    return text if len(re.findall(r"[A-Za-z]{2,}", text)) >= 2 else None


def function_level_imports(root: Path, packages: tuple[str, ...] = ALL_PACKAGES) -> list[tuple[str, str | None]]:
    """("path:line", reason or None) for every import of the packages' own modules (a relative import is one)
    inside a function, in path and line order. The reason is the comment on the import's first line, which
    for ``from x import (`` is the line of the opening parenthesis."""
    found = []
    for package in packages:
        for f in sorted((root / package).rglob("*.py")):
            text = f.read_text()
            comments = {tok.start[0]: tok.string for tok in tokenize.generate_tokens(io.StringIO(text).readline)
                        if tok.type == tokenize.COMMENT}
            lines = set()
            for fn in ast.walk(ast.parse(text, filename=str(f))):
                if not isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
                    continue
                for node in ast.walk(fn):
                    own = (isinstance(node, ast.ImportFrom) and (node.level or (node.module or "").split(".")[0]
                                                                  in packages)) or \
                        (isinstance(node, ast.Import) and any(a.name.split(".")[0] in packages for a in node.names))
                    if own:
                        lines.add(node.lineno)  # a function nested in another is walked twice: once per line
            found.extend((f"{f.relative_to(root).as_posix()}:{line}", _reason(comments.get(line)))
                         for line in sorted(lines))
    return found


def test_function_level_imports_of_own_modules_are_few_and_each_says_why():
    found = function_level_imports(REPO)
    silent = [where for where, reason in found if reason is None]
    assert not silent, ("function-level imports of the project's own modules without a one-line reason comment "
                        "on their line (an optional extra, start-up time; never a circle): " + ", ".join(silent))
    assert len(found) <= FUNCTION_LEVEL_IMPORTS_CAP, (
        f"{len(found)} function-level imports of own modules, more than the cap {FUNCTION_LEVEL_IMPORTS_CAP}: import "
        "at the top of the module (a CLI keeps torch off its start-up by loading its commands module once):\n"
        + "\n".join(f"{where}  # {reason}" for where, reason in found))


def test_the_function_level_import_checker_on_a_throwaway_tree(tmp_path):
    """The checker itself: own imports inside functions (absolute, relative, in a method, in a nested function,
    multi-line) are found with their reasons; one without a comment, with a linter directive only or with the
    comment on a later line of a multi-line import has none; module-level, `TYPE_CHECKING` and third-party
    imports are not counted."""
    files = {
        "builders/__init__.py": "",
        "builders/cli.py": (
            "import json\nfrom builders import records\n\n\n"
            "def run():\n"
            "    import torch  # third party: not counted\n"
            "    from builders import build  # start-up time: the driver loads pyarrow\n"
            "    from . import plan\n"
            "    from builders.query import (  # start-up time: duckdb\n        run,\n    )\n"
            "    from builders.stats import (\n        stats,  # duckdb, said too late\n    )\n"
            "    import builders.verify  # noqa: PLC0415\n"
            "    return torch, build, plan, run, stats, builders.verify\n"),
        "slotmim/__init__.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from slotmim import x\n",
        "slotmim/train.py": (
            "class Loop:\n"
            "    def step(self):\n"
            "        def inner():\n"
            "            from slotmim_core import log  # noqa: PLC0415 - an optional extra\n"
            "            return log\n"
            "        return inner\n"),
    }
    for rel, text in files.items():
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(text)
    assert function_level_imports(tmp_path) == [
        ("builders/cli.py:7", "start-up time: the driver loads pyarrow"),
        ("builders/cli.py:8", None),
        ("builders/cli.py:9", "start-up time: duckdb"),
        ("builders/cli.py:12", None),
        ("builders/cli.py:15", None),
        ("slotmim/train.py:4", "an optional extra"),
    ]


def test_the_commands_help_loads_no_heavy_package():
    """`--help` of the three console scripts (their entry points, as pyproject.toml names them) imports neither
    torch nor DuckDB nor pyarrow: each CLI module is a front that loads its commands module only to run one."""
    import os
    import subprocess
    import sys
    import tomllib

    scripts = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
    for name in ("builders", "slotmim-train", "slotmim-eval"):
        module, function = scripts[name].split(":")
        code = (f"import sys\nsys.argv = [{name!r}, '--help']\nfrom {module} import {function} as entry\n"
                "try:\n    entry()\nexcept SystemExit as exc:\n    assert exc.code in (0, None), exc.code\n"
                "print(sorted(m for m in ('torch', 'duckdb', 'pyarrow', 'timm') if m in sys.modules))")
        proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=120,
                              env={**os.environ, "PYTHONPATH": str(REPO)})
        assert proc.returncode == 0, proc.stderr
        assert "Usage:" in proc.stdout and proc.stdout.splitlines()[-1] == "[]", (name, proc.stdout[-300:])
