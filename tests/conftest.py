"""Test settings: one torch thread, as offbench runs every cell (see offbench.threads), and caches
that live in a temporary directory of the test session, never in the user's.

Tiers (markers registered in pyproject.toml): ``python -m pytest`` runs everything;
``python -m pytest -m "not slow"`` is the fast tier; ``-m subprocess`` selects the tests that start
offbench in new processes. docs/ci.md gives their times.
"""

from __future__ import annotations

import os
import sys
import textwrap
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

torch.set_num_threads(1)

#: offbench's cache (the LIDAR scan tables and banks; ``offbench.envs.lidar.cache.CACHE_VARIABLE``).
#: It falls back on ``XDG_CACHE_HOME``, the cache root of matplotlib, torch and most other
#: libraries, which the session moves too.
CACHE_VARIABLE = "OFFBENCH_CACHE_DIR"
#: A directory the session's caches go to instead of a fresh temporary one (never the user's cache).
TEST_CACHE_VARIABLE = "OFFBENCH_TEST_CACHE_DIR"


@pytest.fixture(scope="session", autouse=True)
def hermetic_caches(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """Point every cache at one temporary directory of this session, for subprocesses too.

    Set in ``os.environ``, so that every ``offbench`` command a test starts inherits it. What the
    session builds (for example the default LIDAR banks, about 85 s cold) is built once and shared
    by every test that needs it; tests of the cache itself set a directory of their own.

    ``offbench run`` ends by writing a report (seconds of figures each time); the suite's runs
    skip it (``OFFBENCH_NO_REPORT``) but those of tests/test_first_hour.py, which test it.

    ``OFFBENCH_TEST_CACHE_DIR`` names another directory to use instead (CI passes the one its
    regression benchmarks then read, so that a fresh machine builds the LIDAR banks once).
    """
    chosen = os.environ.get(TEST_CACHE_VARIABLE, "").strip()
    root = Path(chosen).resolve() if chosen else tmp_path_factory.mktemp("caches")
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv(CACHE_VARIABLE, str(root / "offbench"))
        patch.setenv("XDG_CACHE_HOME", str(root / "xdg"))
        patch.setenv("OFFBENCH_NO_REPORT", "1")
        yield root


#: Test modules whose LIDAR cases run on small banks of their own (a few short drives).
SMALL_LIDAR_MODULES = {"test_lidar_env.py", "test_lidar_banks.py", "test_lidar_sim.py"}


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Mark slow every case that makes a LIDAR env at its default size outside the LIDAR modules.

    Tests parametrised over the whole registry make each env with its default options; for the
    LIDAR ids that is the full-size bank, which takes over a minute to build the first time in a
    session. The LIDAR modules test the same code on small banks, so the fast tier leaves these out.
    """
    slow = pytest.mark.slow
    for item in items:
        params = getattr(getattr(item, "callspec", None), "params", {})
        env_id = params.get("env_id")
        if isinstance(env_id, str) and env_id.startswith("Lidar") and item.path.name not in SMALL_LIDAR_MODULES:
            item.add_marker(slow)


def write_plugin(root: Path, dist: str, version: str, modules: dict[str, str], entry_points: dict[str, dict[str, str]]) -> Path:
    """Install a fake plugin distribution under ``root`` (modules + a dist-info with entry points).

    Put ``root`` on ``sys.path`` (or ``PYTHONPATH`` for a subprocess) to make it visible.
    """
    root.mkdir(parents=True, exist_ok=True)
    for name, source in modules.items():
        (root / f"{name}.py").write_text(textwrap.dedent(source))
    info = root / f"{dist.replace('-', '_')}-{version}.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {dist}\nVersion: {version}\n")
    lines = []
    for group, entries in entry_points.items():
        lines.append(f"[{group}]")
        lines += [f"{name} = {target}" for name, target in entries.items()]
    (info / "entry_points.txt").write_text("\n".join(lines) + "\n")
    return root


@pytest.fixture
def plugin(tmp_path, monkeypatch):
    """``plugin(dist, version, modules, entry_points)`` makes a fake plugin visible in this process."""
    from offbench.registry import algo_registry, env_registry

    added: list[str] = []

    def install(dist, version, modules, entry_points):
        root = write_plugin(tmp_path / f"site-{dist}", dist, version, modules, entry_points)
        monkeypatch.syspath_prepend(str(root))
        added.extend(modules)
        algo_registry.reload()
        env_registry.reload()
        return root

    yield install
    monkeypatch.undo()
    for name in added:
        sys.modules.pop(name, None)
    algo_registry.reload()
    env_registry.reload()
