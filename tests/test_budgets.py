"""Training budgets mean what they say: full by default, quick on request, flags override only themselves."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest

from offbench import api
from offbench.building import resolve_algo_config
from offbench.grid import DEFAULT_ENVS, QUICK_TRAIN, quick_train
from offbench.pipeline import _train_budget
from offbench.registry import RegistrationError, algo_registry, env_registry

ROOT = Path(__file__).resolve().parents[1]
LEARNERS = [e.id for e in algo_registry.entries() if e.learns]


def _learner_configs(plan):
    out = {}
    for checked in plan.cells:
        entry = algo_registry.get(checked.cell.algo)
        if entry.learns:
            config = resolve_algo_config(entry, checked.cell.algo_options, checked.cell.env_id)
            out[checked.cell.algo] = (config, _train_budget(entry, checked.cell, config)["name"])
    return out


@pytest.fixture(scope="module")
def learner():
    assert LEARNERS, "no learning algorithm is registered"
    return LEARNERS[0]


def test_naming_a_learner_trains_it_with_its_full_default_budget(tmp_path, learner):
    plan = api.plan(envs=["Faces-v0"], algos=[learner], seeds=[0], out=tmp_path)
    config, name = _learner_configs(plan)[learner]
    entry = algo_registry.get(learner)
    assert config["frames"] == entry.defaults["frames"] and name == "default"
    assert config.get("time_limit") == entry.defaults.get("time_limit")


def test_quick_selects_the_quick_budget(tmp_path, learner):
    plan = api.plan(envs=["Faces-v0"], algos=[learner], seeds=[0], out=tmp_path, quick=True)
    config, name = _learner_configs(plan)[learner]
    assert config["frames"] == quick_train(algo_registry.get(learner))["frames"] and name == "quick"


def test_frames_and_time_limit_each_override_only_themselves(tmp_path, learner):
    entry = algo_registry.get(learner)
    limited = _learner_configs(api.plan(envs=["Faces-v0"], algos=[learner], seeds=[0], out=tmp_path, time_limit=123.0))
    config, name = limited[learner]
    assert config["time_limit"] == 123.0 and config["frames"] == entry.defaults["frames"] and name == "custom"
    framed = _learner_configs(api.plan(envs=["Faces-v0"], algos=[learner], seeds=[0], out=tmp_path, frames=5000))
    config, name = framed[learner]
    assert config["frames"] == 5000 and config.get("time_limit") == entry.defaults.get("time_limit")
    quick_limited = _learner_configs(
        api.plan(envs=["Faces-v0"], algos=[learner], seeds=[0], out=tmp_path, quick=True, time_limit=50.0)
    )
    config, _ = quick_limited[learner]
    assert config["frames"] == quick_train(entry)["frames"] and config["time_limit"] == 50.0


def test_the_default_benchmark_and_its_grid_file_use_the_quick_budget(tmp_path):
    default = api.make_grid()
    assert default.budget == "quick" and default.seeds == [0, 1, 2]
    assert set(default.envs) == set(DEFAULT_ENVS) and default.algos == ["all"]
    assert set(DEFAULT_ENVS) == {e.id for e in env_registry.entries() if env_registry.source(e.id).builtin}
    from_file = api.make_grid(ROOT / "benchmarks" / "grids" / "default.toml")
    assert from_file.budget == "quick" and from_file.envs == list(DEFAULT_ENVS) and from_file.seeds == [0, 1, 2]
    full = api.make_grid(ROOT / "benchmarks" / "grids" / "full.toml")
    assert full.budget == "default" and full.envs == list(DEFAULT_ENVS) and full.seeds == [0, 1, 2]
    for algo in LEARNERS:
        assert from_file.train_options(algo) == quick_train(algo_registry.get(algo))
        assert full.train_options(algo) == {}
    # Naming an env or a policy leaves the default benchmark: full budgets.
    assert api.make_grid(envs=["Faces-v0"]).budget == "default"


def test_each_learner_has_its_own_quick_budget_and_plugins_fall_back_to_quick_train():
    for algo in LEARNERS:
        entry = algo_registry.get(algo)
        frames = quick_train(entry)["frames"]
        assert 0 < frames <= entry.defaults["frames"]
        if entry.quick_frames is not None:
            assert frames == entry.quick_frames
    plugin = replace(algo_registry.get(LEARNERS[0]), id="plugin-learner", quick_frames=None)
    assert quick_train(plugin) == QUICK_TRAIN


@pytest.mark.parametrize("bad", [0, -5, 2.5, True, "1000"])
def test_a_bad_quick_budget_is_refused_at_registration(bad):
    with pytest.raises(RegistrationError, match="quick_frames must be a positive int"):
        replace(algo_registry.get(LEARNERS[0]), id="plugin-learner", quick_frames=bad)
    with pytest.raises(RegistrationError, match="quick_frames is for learners"):
        replace(algo_registry.get("all-robot"), id="plugin-policy", quick_frames=1000)


def _budget_line(grid, learners):
    from offbench.progress import budget_lines

    return "\n".join(budget_lines(grid, learners))


def test_the_run_header_names_every_learners_quick_frames():
    quick = api.make_grid(envs=["Faces-v0"], algos=LEARNERS, quick=True)
    line = _budget_line(quick, LEARNERS)
    assert line.startswith("learning algorithms train with the QUICK budget")
    width = max(map(len, LEARNERS))
    for a in LEARNERS:  # one learner per line, so the list never breaks inside a line
        assert f"\n  {a:<{width}}  {quick_train(algo_registry.get(a))['frames']:,} frames" in line
    capped = api.make_grid(envs=["Faces-v0"], algos=LEARNERS, quick=True, time_limit=50.0)
    assert "the QUICK budget; time_limit=50.0 (" in _budget_line(capped, LEARNERS)
    assert "full default budgets" in _budget_line(api.make_grid(envs=["Faces-v0"], algos=LEARNERS), LEARNERS)
    # A learner's own frames option wins over the grid's budget, and the header says so.
    own = api.make_grid(envs=["Faces-v0"], algos=LEARNERS, quick=True, algo_options={LEARNERS[0]: {"frames": 12_345}})
    line = _budget_line(own, LEARNERS)
    assert f"  {LEARNERS[0]:<{width}}  12,345 frames ({LEARNERS[0]}.frames=12,345 from the algorithm options)" in line
    own = api.make_grid(envs=["Faces-v0"], algos=LEARNERS, algo_options={LEARNERS[0]: {"frames": 12_345}})
    assert f"({LEARNERS[0]}.frames=12,345 from the algorithm options)" in _budget_line(own, LEARNERS)
    no_cap = api.make_grid(envs=["Faces-v0"], algos=LEARNERS, quick=True, algo_options={LEARNERS[0]: {"time_limit": None}})
    assert f"({LEARNERS[0]}.time_limit=none from the algorithm options)" in _budget_line(no_cap, LEARNERS)
