"""Test settings: one torch thread, as offbench runs every cell (see offbench.threads)."""

import torch

torch.set_num_threads(1)


import sys
import textwrap
from pathlib import Path

import pytest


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
