"""The project's own metadata: the Python floor, one version, the tensordict pin, hermetic caches."""

from __future__ import annotations

import ast
import importlib.metadata
import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.version import Version

import offbench

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
PROJECT = PYPROJECT["project"]


def _requirement(name: str) -> Requirement:
    found = [Requirement(text) for text in PROJECT["dependencies"] if Requirement(text).name == name]
    assert len(found) == 1, f"pyproject.toml should list {name} once in [project] dependencies"
    return found[0]


def _floor(requires_python: str) -> tuple[int, int]:
    """The lowest ``major.minor`` a ``requires-python`` of the form ``>=X.Y`` admits."""
    match = re.fullmatch(r">=\s*(\d+)\.(\d+)", requires_python.strip())
    assert match, f"requires-python should be a plain '>=X.Y' floor, got {requires_python!r}"
    return int(match[1]), int(match[2])


def _unguarded_imports(tree: ast.AST, module: str) -> list[int]:
    """Lines that import ``module`` outside a ``try`` whose handlers catch ImportError."""
    guarded: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Try) and any(
            h.type is None or "ImportError" in ast.unparse(h.type) or "ModuleNotFoundError" in ast.unparse(h.type)
            for h in node.handlers
        ):
            guarded.update(id(inner) for stmt in node.body for inner in ast.walk(stmt))
    lines = []
    for node in ast.walk(tree):
        names = []
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module:
            names = [node.module]
        if any(name.split(".")[0] == module for name in names) and id(node) not in guarded:
            lines.append(node.lineno)
    return lines


def test_the_python_floor_covers_the_standard_modules_the_code_imports():
    # tomllib is in the standard library from 3.11 on; a floor of 3.10 would install and then fail
    # at the first import of the CLI. A tomli fallback (in a try/except ImportError) would allow 3.10.
    floor = _floor(PROJECT["requires-python"])
    sources = [ROOT / folder for folder in PYPROJECT["tool"]["setuptools"]["package-dir"].values()]
    needs_tomllib = {
        str(path.relative_to(ROOT)): lines
        for folder in sources
        for path in sorted(folder.rglob("*.py"))
        if (lines := _unguarded_imports(ast.parse(path.read_text()), "tomllib"))
    }
    assert needs_tomllib, "no module imports tomllib any more: requires-python may come down to 3.10"
    assert floor >= (3, 11), f"requires-python {PROJECT['requires-python']!r}, but tomllib is imported in {needs_tomllib}"
    assert sys.version_info[:2] >= floor
    installed = importlib.metadata.metadata("offbench")["Requires-Python"]
    assert _floor(installed) == floor, "the installed metadata is stale: pip install -e '.[test]'"


def test_the_import_guard_finder_sees_a_fallback():
    fallback = ast.parse("try:\n    import tomllib\nexcept ModuleNotFoundError:\n    import tomli as tomllib\n")
    plain = ast.parse("import tomllib\nfrom tomllib import loads\n")
    assert _unguarded_imports(fallback, "tomllib") == []
    assert _unguarded_imports(plain, "tomllib") == [1, 2]


def test_the_version_is_written_once():
    # pyproject.toml holds it; the package reads it from the installed metadata.
    assert offbench.__version__ == importlib.metadata.version("offbench") == PROJECT["version"]
    assert "dynamic" not in PROJECT or "version" not in PROJECT["dynamic"]
    literal = re.compile(r"""__version__\s*=\s*["']\d+\.\d+""")
    written = [str(p.relative_to(ROOT)) for p in (ROOT / "offbench").rglob("*.py") if literal.search(p.read_text())]
    assert not written, f"a version literal besides pyproject.toml's: {written}"


def test_tensordict_is_pinned_to_what_torchrl_requires():
    torchrl = _requirement("torchrl")
    installed_torchrl = Version(importlib.metadata.version("torchrl"))
    assert installed_torchrl in torchrl.specifier
    wanted = [Requirement(text) for text in importlib.metadata.requires("torchrl") or []]
    wanted = [r for r in wanted if r.name == "tensordict" and r.marker is None]
    assert len(wanted) == 1, "torchrl no longer declares its tensordict requirement"
    pin = _requirement("tensordict")
    assert pin.specifier == wanted[0].specifier, f"tensordict {pin.specifier} in pyproject.toml, torchrl {installed_torchrl} wants {wanted[0].specifier}"
    assert Version(importlib.metadata.version("tensordict")) in pin.specifier


def test_every_cache_points_into_the_session_directory(hermetic_caches):
    from offbench.envs.lidar.cache import CACHE_VARIABLE, cache_dir

    home_cache = Path.home() / ".cache"
    assert cache_dir().is_relative_to(hermetic_caches)
    assert not cache_dir().is_relative_to(home_cache)
    for variable in (CACHE_VARIABLE, "XDG_CACHE_HOME"):
        assert Path(os.environ[variable]).is_relative_to(hermetic_caches), variable


@pytest.mark.subprocess
def test_commands_started_by_tests_inherit_the_session_caches(hermetic_caches):
    from offbench.envs.lidar.cache import CACHE_VARIABLE

    code = f"import os; print(os.environ[{CACHE_VARIABLE!r}]); print(os.environ['XDG_CACHE_HOME'])"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    for line in done.stdout.split():
        assert Path(line).is_relative_to(hermetic_caches)
