"""A run's recorded code digests against the code registered now (offbench.currency)."""

from __future__ import annotations

import json

from offbench.currency import other_code, other_code_note, results_other_code
from offbench.fleets import fleet_algo_registry, fleet_env_registry
from offbench.registry import algo_registry, env_registry


def _run(env_id: str, algo: str, algos=algo_registry, envs=env_registry, algo_code: str | None = None,
         env_code: str | None = None) -> dict:
    return {
        "config": {"env_id": env_id, "algo": algo},
        "fingerprint": {
            "algo_source": {"code": algo_code or algos.source(algo).code_digest()},
            "env_source": {"code": env_code or envs.source(env_id).code_digest()},
        },
    }


def test_runs_of_the_installed_code_are_current_single_robot_and_fleet():
    runs = {
        "a": _run("Faces-v0", "all-robot"),
        "b": _run("Lidar-v0", "calibrated"),
        "f": _run("Lidar-Fleet-v0", "staggered", fleet_algo_registry, fleet_env_registry),
    }
    assert other_code(runs) == {}
    assert other_code_note(runs) is None


def test_a_changed_policy_or_scenario_is_named():
    runs = {
        "p": _run("Faces-v0", "all-robot", algo_code="0" * 64),
        "s": _run("Faces-v0", "periodic", env_code="1" * 64),
        "both": _run("Faces-v0", "stream", algo_code="0" * 64, env_code="1" * 64),
        # a fleet policy's digest is compared with the fleet registry's, not the single-robot one
        "fleet": _run("Lidar-Fleet-v0", "all-robot", fleet_algo_registry, fleet_env_registry,
                      algo_code=algo_registry.source("all-robot").code_digest()),
        "ok": _run("Video-v0", "oracle"),
    }
    assert other_code(runs) == {"p": "policy", "s": "scenario", "both": "policy and scenario", "fleet": "policy"}
    note = other_code_note(runs, "these tables")
    assert note.startswith("note: 4 of 5 runs of these tables") and "\n" not in note
    assert "and 1 more" in note and "offbench run" in note


def test_runs_with_nothing_to_compare_are_left_out(tmp_path):
    runs = {
        "plugin": _run("Faces-v0", "all-robot") | {"config": {"env_id": "Faces-v0", "algo": "not-installed"}},
        "old": {"config": {"env_id": "Faces-v0", "algo": "all-robot"}},  # no fingerprint
        "odd": {"config": "?", "fingerprint": {}},
    }
    assert other_code(runs) == {}
    (tmp_path / "Faces-v0__x__seed0").mkdir()
    (tmp_path / "Faces-v0__x__seed0" / "run.json").write_text(json.dumps(_run("Faces-v0", "stream", env_code="2" * 64)))
    (tmp_path / "Faces-v0__y__seed0").mkdir()
    (tmp_path / "Faces-v0__y__seed0" / "run.json").write_text("{not json")
    assert "Faces-v0__x__seed0: scenario" in results_other_code(tmp_path)
    assert results_other_code(tmp_path / "empty") is None
