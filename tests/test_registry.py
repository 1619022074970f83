"""Registries: built-ins through entry points, plugins the same way, clear errors on unknown ids."""

from __future__ import annotations

import sys
import textwrap

import pytest

import offbench
from offbench.registry import AlgoEntry, EnvEntry, UnknownIdError, algo_registry, env_registry

BUILTIN_ALGOS = {"random", "all-robot", "all-cloud", "threshold", "percentile", "budget-aware", "oracle"}


def test_builtins_are_registered_through_entry_points():
    assert {"Faces-v0", "Faces-Staged-v0"} <= set(offbench.list_envs())
    assert BUILTIN_ALGOS <= set(offbench.list_algorithms())
    assert algo_registry.get("oracle").privileged
    assert not any(algo_registry.get(a).privileged for a in BUILTIN_ALGOS - {"oracle"})


def test_unknown_ids_suggest_close_matches():
    with pytest.raises(UnknownIdError, match=r"unknown env 'Face-v0'; did you mean Faces-v0"):
        offbench.make_env("Face-v0")
    with pytest.raises(UnknownIdError, match=r"did you mean all-robot"):
        algo_registry.get("all_robot")


def test_make_env_rejects_unknown_options_and_splits():
    with pytest.raises(ValueError, match="has no option"):
        offbench.make_env("Faces-v0", rewards="paper-code")
    with pytest.raises(ValueError, match="unknown split"):
        offbench.make_env("Faces-v0", split="dev")


def test_entry_ids_are_validated():
    with pytest.raises(ValueError, match="Name-vN"):
        EnvEntry(id="faces", description="", make=lambda **k: None)
    with pytest.raises(ValueError, match="lower-case"):
        AlgoEntry(id="MyAlgo", description="", build=lambda ctx: None)


def test_plugin_registers_through_entry_points(tmp_path, monkeypatch):
    (tmp_path / "offbench_demo_plugin.py").write_text(
        textwrap.dedent(
            '''
            from offbench.registry import AlgoEntry
            from offbench.baselines.heuristics import AllRobotPolicy

            DEMO = AlgoEntry(id="demo-robot", description="a plugin policy",
                             build=lambda ctx: AllRobotPolicy(ctx.env))
            '''
        )
    )
    dist = tmp_path / "offbench_demo_plugin-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: offbench-demo-plugin\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text("[offbench.algorithms]\ndemo-robot = offbench_demo_plugin:DEMO\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    algo_registry.reload()
    try:
        assert "demo-robot" in offbench.list_algorithms()
        assert algo_registry.get("demo-robot").description == "a plugin policy"
    finally:
        monkeypatch.undo()
        sys.modules.pop("offbench_demo_plugin", None)
        algo_registry.reload()
    assert "demo-robot" not in offbench.list_algorithms()


def test_in_process_registration():
    entry = EnvEntry(id="Tiny-v0", description="tiny", make=lambda **kwargs: kwargs)
    offbench.register_env(entry)
    try:
        assert "Tiny-v0" in offbench.list_envs()
        with pytest.raises(ValueError, match="already registered"):
            offbench.register_env(entry)
    finally:
        env_registry.unregister("Tiny-v0")
