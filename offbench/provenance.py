"""Provenance: what a result was made by, so that resume can tell when it is out of date.

* :func:`canonical_json`: one text per value, whatever the key order (run ids, fingerprints).
* :func:`source_digest` and :func:`code_digest`: digests of the code behind an entry. The code is
  read statically (nothing is imported or run) and normalised (docstrings and comments dropped,
  layout ignored: the digest is over the syntax tree), so that editing a comment or a docstring
  never makes a result stale while any edit that can change a number does. An entry's digest
  covers its own modules and the harness modules every result goes through
  (:data:`RESULT_MODULES`: building the envs, playing the protocol, the env core), with what they
  import.
* :func:`versions`, :func:`library_versions`, :func:`git_commit`: the versions run.json records.
"""

from __future__ import annotations

import ast
import hashlib
import importlib.util
import json
import os
import platform
import subprocess
import sys
from pathlib import Path
from typing import Any

from offbench.version import __version__

__all__ = [
    "canonical_json",
    "RESULT_MODULES",
    "source_digest",
    "code_digest",
    "normalised_source",
    "versions",
    "library_versions",
    "cpu_description",
    "git_commit",
]

#: The harness modules a cell's numbers depend on besides its entries' own code: the module that
#: builds a cell's envs and policy and plays the protocol (it imports the evaluation, the env and
#: option checks, the run ids and the table layout), and the env core every scenario feeds. Their
#: imports inside offbench are followed, so the digest covers those too.
RESULT_MODULES = ("offbench.context", "offbench.envs.offload")


def canonical_json(obj: Any) -> str:
    """One text per value, whatever the key order: what run ids and fingerprints compare."""
    return json.dumps(obj, sort_keys=True, default=str, separators=(",", ":"))


# ----------------------------------------------------------------------- finding sources
def _spec_without_importing(name: str) -> Any:
    """``importlib.util.find_spec(name)`` where that runs no code (a top-level name, or one whose
    parent package is already imported), else None."""
    parent = name.rpartition(".")[0]
    if parent and parent not in sys.modules:
        return None
    try:
        return importlib.util.find_spec(name)
    except (ImportError, ValueError):
        return None


def _package_folders(package: str) -> list[str]:
    """The folders a package's submodules live in, found without importing anything."""
    loaded = sys.modules.get(package)
    if loaded is not None:
        return [str(folder) for folder in getattr(loaded, "__path__", None) or ()]
    parent, _, name = package.rpartition(".")
    if not parent or parent in sys.modules:
        spec = _spec_without_importing(package)
        return list(getattr(spec, "submodule_search_locations", None) or ())
    return [folder for base in _package_folders(parent) for folder in [os.path.join(base, name)]
            if os.path.isfile(os.path.join(folder, "__init__.py"))]


def _source_file(module: str) -> str | None:
    """The ``.py`` file of ``module``, found without running any code (so that reading
    ``from pkg.helper import VALUE`` never imports ``pkg.helper``): a loaded module's own file,
    else its import spec where finding that imports nothing, else a file in its package's
    folders."""
    loaded = sys.modules.get(module)
    parent, _, name = module.rpartition(".")
    if loaded is not None:
        origin = getattr(getattr(loaded, "__spec__", None), "origin", None) or getattr(loaded, "__file__", None)
    elif not parent or parent in sys.modules:
        origin = getattr(_spec_without_importing(module), "origin", None)
    elif name.isidentifier():
        candidates = (os.path.join(folder, *parts) for folder in _package_folders(parent)
                      for parts in ((name + ".py",), (name, "__init__.py")))
        origin = next((path for path in candidates if os.path.isfile(path)), None)
    else:
        origin = None
    if not isinstance(origin, str) or not origin.endswith(".py"):
        return None
    return origin


# ------------------------------------------------------------------------- reading sources
_DOCUMENTED = (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)


def _without_docstrings(tree: ast.Module) -> ast.Module:
    """The tree with the docstring of the module and of every class and function removed."""
    for node in ast.walk(tree):
        if isinstance(node, _DOCUMENTED) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant) and isinstance(first.value.value, str):
                node.body = node.body[1:]
    return tree


def _dump(tree: ast.Module) -> bytes:
    return ast.dump(_without_docstrings(tree), include_attributes=False).encode()


def normalised_source(source: bytes) -> bytes:
    """The code of a source file without its docstrings, comments and layout: a dump of its
    syntax tree without positions. A file Python cannot parse counts as its bytes."""
    try:
        tree = ast.parse(source)
    except (SyntaxError, ValueError):
        return source
    return _dump(tree)


def _imports_of(module: str, path: str, tree: ast.AST) -> set[str]:
    """Absolute names of the modules a parsed source imports (anywhere: function bodies too)."""
    package = module if path.endswith("__init__.py") else module.rpartition(".")[0]
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            try:
                base = importlib.util.resolve_name("." * node.level + (node.module or ""), package) \
                    if node.level else (node.module or "")
            except (ImportError, ValueError):
                continue
            names.add(base)
            # "from pkg import name" may name a submodule (resolved by path, never imported).
            names.update(f"{base}.{alias.name}" for alias in node.names if alias.name != "*")
    return {name for name in names if name}


def _imported_modules(module: str, path: str, source: bytes) -> set[str]:
    """Absolute names of the modules ``module``'s source imports (anywhere in the file)."""
    try:
        tree = ast.parse(source)
    except (SyntaxError, ValueError):
        return set()
    return _imports_of(module, path, tree)


#: (module, path, content hash) -> (normalised code, imported modules): each content is parsed once.
_PARSED: dict[tuple[str, str, bytes], tuple[bytes, frozenset[str]]] = {}


def _read_source(module: str, path: str) -> tuple[bytes, frozenset[str]] | None:
    """A source file's normalised code and the modules it imports. The file is read every time
    (an edit is never missed, whatever the file system's timestamps) and parsed once per content."""
    try:
        with open(path, "rb") as handle:
            source = handle.read()
    except OSError:
        return None
    key = (module, path, hashlib.blake2b(source, digest_size=16).digest())
    parsed = _PARSED.get(key)
    if parsed is None:
        try:
            tree = ast.parse(source)
        except (SyntaxError, ValueError):  # a file Python cannot compile: its bytes still count
            parsed = (source, frozenset())
        else:
            imports = frozenset(_imports_of(module, path, tree))
            parsed = (_dump(tree), imports)
        _PARSED[key] = parsed
    return parsed


# -------------------------------------------------------------------------------- digests
def _top(module: str) -> str:
    return module.split(".")[0]


def source_digest(module: str, *also: str) -> str | None:
    """SHA-256 over the normalised code of ``module`` and of the modules of its top-level package
    that it imports, transitively (each module's name and code, in name order).

    Imports are read statically (``import``/``from ... import`` anywhere in a file, function
    bodies included), so the digest covers a learner's shared helpers and networks as well as
    its own file. Modules outside the top-level packages followed (torch, TorchRL, ...) are
    covered by the library versions of the fingerprint instead.

    Args:
        module: the module whose code is digested.
        *also: more modules to start from; imports inside their top-level packages are followed
            too.

    Returns:
        The hex digest; None if ``module`` has no source file.
    """
    if _source_file(module) is None:
        return None
    roots = [module, *also]
    tops = {_top(name) for name in roots}
    seen: dict[str, bytes] = {}
    pending = list(reversed(roots))
    while pending:
        name = pending.pop()
        if name in seen:
            continue
        path = _source_file(name)
        read = _read_source(name, path) if path is not None else None
        if read is None:
            continue
        code, imports = read
        seen[name] = code
        pending.extend(imported for imported in imports if _top(imported) in tops and imported not in seen)
    digest = hashlib.sha256()
    for name in sorted(seen):
        digest.update(f"{name}|{len(seen[name])}|".encode())
        digest.update(seen[name])
    return digest.hexdigest()


def code_digest(module: str) -> str | None:
    """The digest of the code behind an entry defined in ``module``: its own modules and the
    harness modules every result goes through (:data:`RESULT_MODULES`), with what they import
    inside their packages. None if ``module`` has no source file."""
    return source_digest(module, *RESULT_MODULES)


# ------------------------------------------------------------------------------- versions
def git_commit(path: str | Path | None = None) -> str | None:
    """The commit of the git checkout holding ``path`` (this package by default), if any.

    A ``-dirty`` suffix marks uncommitted changes.
    """
    where = Path(path) if path else Path(__file__).resolve().parent
    try:
        commit = subprocess.run(
            ["git", "-C", str(where), "rev-parse", "HEAD"],
            capture_output=True, text=True, timeout=5, check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(where), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True, text=True, timeout=5, check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return commit + ("-dirty" if dirty else "") if commit else None


def versions() -> dict[str, Any]:
    """Versions of offbench and the libraries that decide its numbers, the platform and the git
    commit (what run.json records)."""
    # Imported here: torch and TorchRL take seconds to import, and reading the versions is the
    # only use this module has for them.
    import numpy
    import pandas
    import tensordict
    import torch
    import torchrl

    return {
        "offbench": __version__,
        "torch": torch.__version__,
        "torchrl": torchrl.__version__,
        "tensordict": tensordict.__version__,
        "numpy": numpy.__version__,
        "pandas": pandas.__version__,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "cpu": cpu_description(),
        "git_commit": git_commit(),
    }


def cpu_description() -> str:
    """The CPU model and the vector instruction set torch's kernels dispatch to (``AVX2``,
    ``AVX512``, ...): the same library versions on another instruction set may round a learner's
    floating-point sums differently, so run.json records it beside the versions."""
    import torch

    model = platform.processor() or ""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as cpuinfo:
            model = next((line.split(":", 1)[1].strip() for line in cpuinfo if line.startswith("model name")), model)
    except OSError:
        pass
    return f"{model or 'unknown CPU'} (torch CPU capability {torch.backends.cpu.get_cpu_capability()})"


def library_versions() -> dict[str, Any]:
    """The versions of :func:`versions` that decide a cell's numbers (resume compares them): all
    but the platform, the CPU and the git commit."""
    return {k: v for k, v in versions().items() if k not in ("platform", "cpu", "git_commit")}
