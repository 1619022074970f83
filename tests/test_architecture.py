"""The shape of the code: no import cycles, harness modules of a readable size, one run-directory schema.

Every check reads the sources (nothing is imported but the packages' locations), so it is fast
and tells exactly which modules break a rule.
"""

from __future__ import annotations

import ast
import functools
import importlib.util
from pathlib import Path

import pytest

from offbench import schema

#: The installed packages whose modules are checked (folder -> package through the package-dir mapping).
PACKAGES = ("offbench", "offbench.envs", "offbench.algorithms", "offbench.baselines")
#: offbench's own top-level modules (the harness) have at most this many lines.
HARNESS_MAX_LINES = 600


def _folder(package: str) -> Path:
    spec = importlib.util.find_spec(package)
    assert spec is not None and spec.submodule_search_locations, package
    return Path(list(spec.submodule_search_locations)[0])


def _modules() -> dict[str, Path]:
    """Every module of the checked packages, by its dotted name."""
    folders = {package: _folder(package) for package in PACKAGES}
    modules: dict[str, Path] = {}
    for package, folder in folders.items():
        for path in sorted(folder.rglob("*.py")):
            # A package's folder may hold another checked package's folder (it does not today).
            if any(other != folder and other.is_relative_to(folder) and path.is_relative_to(other)
                   for other in folders.values()):
                continue
            parts = list(path.relative_to(folder).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            modules[".".join([package, *parts])] = path
    return modules


MODULES = _modules()


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _blocks(node: ast.stmt) -> list[list[ast.stmt]]:
    """The statement lists nested in a compound statement (if, try, with, for, class, match)."""
    if isinstance(node, ast.If) and _is_type_checking(node.test):
        return [node.orelse]
    blocks = [getattr(node, field, None) or [] for field in ("body", "orelse", "finalbody")]
    blocks += [handler.body for handler in getattr(node, "handlers", None) or []]
    blocks += [case.body for case in getattr(node, "cases", None) or []]
    return blocks


def _module_level_imports(statements: list[ast.stmt]) -> list[ast.Import | ast.ImportFrom]:
    """The imports that run when the module is imported: at the top level and in the blocks and
    class bodies there, not in functions and not under ``if TYPE_CHECKING:``."""
    found: list[ast.Import | ast.ImportFrom] = []
    for node in statements:
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            found.append(node)
        elif not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            for block in _blocks(node):
                found.extend(_module_level_imports(block))
    return found


def _imported_names(module: str, path: Path, node: ast.Import | ast.ImportFrom) -> list[str]:
    if isinstance(node, ast.Import):
        return [alias.name for alias in node.names]
    if node.level:
        package = module if path.name == "__init__.py" else module.rpartition(".")[0]
        base = importlib.util.resolve_name("." * node.level + (node.module or ""), package)
    else:
        base = node.module or ""
    return [base, *(f"{base}.{alias.name}" for alias in node.names)]


def import_graph(modules: dict[str, Path]) -> dict[str, set[str]]:
    """Module -> the checked modules its module-level imports run (packages on the way
    included, the module's own ancestors left out: Python initialises those first)."""
    graph: dict[str, set[str]] = {}
    for module, path in modules.items():
        deps: set[str] = set()
        for node in _module_level_imports(ast.parse(path.read_text(encoding="utf-8")).body):
            for name in _imported_names(module, path, node):
                while name and name not in modules:  # "from pkg.mod import function"
                    name = name.rpartition(".")[0]
                while name:
                    if name in modules and name != module and not module.startswith(name + "."):
                        deps.add(name)
                    name = name.rpartition(".")[0]
        graph[module] = deps
    return graph


@functools.cache
def package_graph() -> dict[str, set[str]]:
    """The import graph of the checked packages (parsed once per session)."""
    return import_graph(MODULES)


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle as a path ``[a, b, ..., a]``, or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for dep in sorted(graph.get(node, ())):
            if state.get(dep) == 1:
                return path[path.index(dep):] + [dep]
            if dep not in state:
                cycle = visit(dep)
                if cycle:
                    return cycle
        path.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state:
            cycle = visit(node)
            if cycle:
                return cycle
    return None


def test_every_package_is_found():
    for package in PACKAGES:
        assert package in MODULES, package
    assert {"offbench.pipeline", "offbench.envs.offload", "offbench.baselines.oracle"} <= set(MODULES)


def test_there_is_no_import_cycle():
    cycle = find_cycle(package_graph())
    assert cycle is None, "module-level import cycle: " + " -> ".join(cycle)


def test_the_cycle_check_finds_a_cycle(tmp_path):
    """The checker itself: a two-module cycle through a package is found, a lazy import is not."""
    (tmp_path / "pkg").mkdir()
    files = {
        "pkg/__init__.py": "",
        "pkg/a.py": "from pkg.b import X\n",
        "pkg/b.py": "import os\nX = 1\ndef late():\n    from pkg import a\n",
        "pkg/c.py": "from pkg import d\n",
        "pkg/d.py": "if True:\n    import pkg.c\n",
    }
    for name, text in files.items():
        (tmp_path / name).write_text(text)
    modules = {name[:-3].replace("/", ".").removesuffix(".__init__"): tmp_path / name for name in files}
    graph = import_graph(modules)
    assert graph["pkg.b"] == set() and graph["pkg.a"] == {"pkg.b"}
    assert find_cycle({k: v for k, v in graph.items() if k not in ("pkg.c", "pkg.d")}) is None
    assert find_cycle(graph) == ["pkg.c", "pkg.d", "pkg.c"]


@pytest.mark.parametrize("name", sorted(p.name for p in _folder("offbench").glob("*.py")))
def test_harness_modules_stay_readable(name):
    lines = len((_folder("offbench") / name).read_text(encoding="utf-8").splitlines())
    assert lines <= HARNESS_MAX_LINES, f"offbench/{name} has {lines} lines (at most {HARNESS_MAX_LINES}): split it by job"


def _docstrings(tree: ast.AST) -> set[int]:
    ids = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant):
                ids.add(id(first.value))
    return ids


def test_run_directory_names_are_written_only_in_the_schema():
    """Every file name of a run directory is a constant of offbench.schema; code elsewhere imports
    it instead of spelling it (a docstring or a message may still name the file)."""
    names = {schema.RUN_FILE, schema.EPISODES_FILE, schema.TRAIN_FILE, schema.WEIGHTS_FILE,
             schema.FAILURE_FILE, schema.STAGING_DIR}
    spelled = []
    for module, path in MODULES.items():
        if module == "offbench.schema":
            continue
        tree = ast.parse(path.read_text(encoding="utf-8"))
        skip = _docstrings(tree)
        for node in ast.walk(tree):
            if isinstance(node, ast.Constant) and node.value in names and id(node) not in skip:
                spelled.append(f"{module}:{node.lineno} {node.value!r}")
    assert not spelled, "spell these with offbench.schema's constants: " + ", ".join(spelled)


#: Modules at the bottom of the harness, with the only modules they may import at module level:
#: the run directory's schema, the error formatter and the version import nothing; the contract
#: plugins import needs only the option declarations; provenance only the version; the pure
#: statistics neither pandas nor anything of offbench.
LEAVES = {
    "offbench.schema": set(),
    "offbench.errors": set(),
    "offbench.version": set(),
    "offbench.contract": {"offbench.options"},
    "offbench.provenance": {"offbench.version"},
    "offbench.stats": set(),
}


@pytest.mark.parametrize("module", sorted(LEAVES))
def test_bottom_modules_import_only_what_they_may(module):
    graph = package_graph()
    assert graph[module] <= LEAVES[module], f"{module} imports {sorted(graph[module] - LEAVES[module])}"
    imported = {name.split(".")[0] for node in _module_level_imports(ast.parse(MODULES[module].read_text()).body)
                for name in _imported_names(module, MODULES[module], node)}
    assert not {"pandas", "torch", "torchrl", "tensordict"} & imported, f"{module} imports {sorted(imported)}"
