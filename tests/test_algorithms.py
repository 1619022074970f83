"""Learning algorithms: tiny real training runs on every registered env, determinism, weights files,
typed configs and their option tables, the shared training loop, masks and recurrent state. Every
test iterates over the registry's learners."""

from __future__ import annotations

import dataclasses
import json
import os
import re
import subprocess
import sys
import tomllib
import typing
from importlib import resources
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

import offbench
from offbench.algorithms.common import WEIGHTS_FILE, env_minibatches
from offbench.algorithms.config import LearnerConfig, config_class
from offbench.evaluation import EvalProtocol
from offbench.options import OptionError, validate_options
from offbench.pipeline import Cell, reevaluate, resolve_algo_config, run_cell
from offbench.registry import algo_registry, env_registry

LEARNERS = [e.id for e in algo_registry.entries() if e.learns]
RECURRENT = [e.id for e in algo_registry.entries() if e.learns and e.wrap_env is not None]
ENVS = env_registry.ids()
TINY_PROTOCOL = EvalProtocol(num_traces=4, budget_fracs=(0.2, 1.0), trials=1)


def tiny(algo: str) -> dict:
    """Options that shrink a learner to a few small batches (a real, short training run)."""
    entry = algo_registry.get(algo)
    options = {"frames": 1280, "num_envs": 8, "rollout": 40, "time_limit": None}
    if "minibatches" in entry.defaults:
        options["minibatches"] = 2
    if "epochs" in entry.defaults:
        options["epochs"] = 2
    if "batch_size" in entry.defaults:
        options.update(rollout=16, init_random_frames=256, batch_size=32, buffer_size=5000, updates_per_frame=0.05)
    return options


def tiny_cell(algo: str, env_id: str, seed: int = 0) -> Cell:
    return Cell(env_id, algo, seed=seed, algo_options=tiny(algo), protocol=TINY_PROTOCOL)


def test_the_registry_has_the_four_learners():
    assert {"a2c-lstm", "ppo", "ppo-lstm", "dqn"} <= set(LEARNERS)
    assert {"a2c-lstm", "ppo-lstm"} <= set(RECURRENT)


@pytest.mark.parametrize("algo", LEARNERS)
def test_learner_entries_declare_splits_load_and_valid_configs(algo):
    entry = algo_registry.get(algo)
    assert entry.splits == ("train",) and entry.load is not None
    schema = entry.option_schema()
    # Defaults, every per-env override and every preset fit the declared options.
    validate_options(schema, entry.defaults, algo)
    for env_id, values in entry.env_defaults.items():
        validate_options(schema, values, f"{algo} on {env_id}")
    for name, values in entry.presets.items():
        validate_options(schema, values, f"{algo} preset {name}")
    config = resolve_algo_config(entry, {}, "Faces-v0")
    assert config["frames"] > 0 and config["time_limit"] > 0
    typed = config_class(algo).of(config)
    assert typed.total_frames % typed.batch_frames == 0 and typed.batch_frames == config["num_envs"] * config["rollout"]


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [("gamma", 1.5, "in \\[0, 1\\]"), ("lmbda", -0.1, "in \\[0, 1\\]"), ("num_envs", 0, ">= 1"),
     ("rollout", 0, ">= 1"), ("max_grad_norm", 0.0, "> 0"), ("reward_scale", 0.0, "> 0")],
)
@pytest.mark.parametrize("algo", LEARNERS)
def test_learner_options_refuse_values_outside_their_range(algo, key, value, message):
    entry = algo_registry.get(algo)
    schema = entry.option_schema()
    if key not in schema:
        pytest.skip(f"{algo} has no option {key}")
    with pytest.raises(OptionError, match=f"'{key}'.*{message}"):
        validate_options(schema, {key: value}, algo)


@pytest.mark.parametrize("algo", LEARNERS)
def test_learning_rates_must_be_positive(algo):
    schema = algo_registry.get(algo).option_schema()
    for key in ("lr", "actor_lr", "critic_lr"):
        if key in schema:
            with pytest.raises(OptionError, match=f"'{key}'.*> 0"):
                validate_options(schema, {key: 0.0}, algo)


def _config_file(algo: str) -> tuple[str, dict]:
    text = resources.files("offbench.algorithms").joinpath("configs", f"{algo}.toml").read_text()
    return text, tomllib.loads(text)


def _fits(value, hint) -> bool:
    """Whether a value is of a config field's type (an int is a float, as in Python's typing)."""
    if hint == float | None:
        return value is None or _fits(value, float)
    if hint == tuple[int, ...]:
        return isinstance(value, tuple) and all(_fits(v, int) for v in value)
    if hint is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    return isinstance(value, hint)


@pytest.mark.parametrize("algo", LEARNERS)
def test_the_option_table_is_the_config_class(algo):
    """AlgoEntry.options is derived from the learner's config class: one option per field, of the
    field's type, with a doc and the config file's default; the typed view of a resolved config
    holds the same values as the dict, of the declared types."""
    entry, cls = algo_registry.get(algo), config_class(algo)
    assert issubclass(cls, LearnerConfig) and cls.learner == algo
    names = [f.name for f in dataclasses.fields(cls)]
    assert entry.options == cls.options() and set(entry.option_schema()) == set(names)
    assert entry.defaults == cls.values().defaults and entry.quick_frames == cls.values().quick_frames
    hints = typing.get_type_hints(cls)
    for name, option in entry.option_schema().items():
        assert option.doc, f"{algo}.{name} has no doc"
        default = entry.defaults[name]
        assert option.default == (tuple(default) if isinstance(default, list) else default)
        expected = {int: "int", float: "float", bool: "bool", str: "str", tuple[int, ...]: "list[int]",
                    float | None: "float"}[hints[name]]
        assert option.kind == expected and option.nullable == (hints[name] == float | None), name
    for env_id in ENVS:
        config = resolve_algo_config(entry, {}, env_id)
        typed = cls.of(config)
        for name in names:
            value = getattr(typed, name)
            assert value == (tuple(config[name]) if isinstance(config[name], list) else config[name]), name
            assert _fits(value, hints[name]), (name, value)
        with pytest.raises(dataclasses.FrozenInstanceError):
            typed.gamma = 0.5


@pytest.mark.parametrize("algo", LEARNERS)
def test_the_config_files_hold_the_classes_fields_and_values_only(algo):
    """Every table of configs/<algo>.toml names fields of the class, [defaults] gives every field
    a value, and the file has no comments but its one-line header (the reasons are in docs)."""
    text, data = _config_file(algo)
    fields = {f.name for f in dataclasses.fields(config_class(algo))}
    assert set(data) <= {"defaults", "env", "preset", "quick"}
    assert set(data["defaults"]) == fields
    for table in [*data.get("env", {}).values(), *data.get("preset", {}).values()]:
        assert set(table) <= fields
    assert set(data.get("quick", {})) <= {"frames"}
    comments = [line for line in text.splitlines() if "#" in line]
    assert comments == text.splitlines()[:1], comments
    assert "docs/algorithms.md" in comments[0]


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [("num_envs", 2.5, "must be an integer"), ("gamma", "high", "must be a finite number in \\[0, 1\\]"),
     ("frames", True, "must be an integer >= 1"), ("rollout", -3, "must be an integer >= 1"),
     ("time_limit", float("inf"), "must be a finite number > 0"), ("reward_scale", [0.1], "must be a finite number")],
)
@pytest.mark.parametrize("algo", LEARNERS)
def test_a_value_of_the_wrong_kind_or_range_is_refused_in_one_line_naming_learner_and_key(algo, key, value, message):
    entry, cls = algo_registry.get(algo), config_class(algo)
    with pytest.raises(OptionError, match=f"^{algo}: option '{key}' {message}") as excinfo:
        resolve_algo_config(entry, {key: value}, "Faces-v0")
    assert "\n" not in str(excinfo.value)
    # The typed view refuses the same value in a resolved config (a plugin's or a hand-made one).
    config = {**resolve_algo_config(entry, {}, "Faces-v0"), key: value}
    with pytest.raises(OptionError, match=f"^{algo}: option '{key}' {message}"):
        cls.of(config)


@pytest.mark.parametrize("algo", LEARNERS)
def test_the_typed_view_refuses_unknown_and_missing_keys_and_too_many_minibatches(algo):
    cls = config_class(algo)
    config = resolve_algo_config(algo_registry.get(algo), {}, "Faces-v0")
    with pytest.raises(OptionError, match=f"^{algo} has no option 'gama'; did you mean gamma"):
        cls.of({**config, "gama": 0.9})
    with pytest.raises(OptionError, match=f"^{algo}: the config lacks 'rollout'"):
        cls.of({k: v for k, v in config.items() if k != "rollout"})
    if "minibatches" in config:
        with pytest.raises(OptionError, match=f"^{algo}: option 'minibatches' \\(9\\) cannot exceed num_envs \\(8\\)"):
            cls.of({**config, "num_envs": 8, "minibatches": 9})


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda t: t.replace("[defaults]", "[defaults]\nlearning_rate = 0.1"),
         "^{algo} \\(configs/{algo}.toml \\[defaults\\]\\) has no option 'learning_rate'"),
        (lambda t: t.replace("gamma = 0.99", "gamma = 1.5"),
         "^{algo} \\(configs/{algo}.toml \\[defaults\\]\\): option 'gamma' must be a finite number in \\[0, 1\\]"),
        (lambda t: t.replace("gamma = 0.99", 'gamma = "0.99"'),
         "^{algo} \\(configs/{algo}.toml \\[defaults\\]\\): option 'gamma' must be"),
        (lambda t: t.replace("gamma = 0.99\n", ""), "^{algo}: configs/{algo}.toml \\[defaults\\] lacks 'gamma'"),
        (lambda t: t + '\n[env."Faces-v0"]\nnum_envs = 0\n',
         "^{algo} \\(configs/{algo}.toml \\[env.\"Faces-v0\"\\]\\): option 'num_envs' must be an integer >= 1"),
        (lambda t: t + "\n[preset.fast]\nrollout = 1.5\n",
         "^{algo} \\(configs/{algo}.toml \\[preset.fast\\]\\): option 'rollout' must be an integer"),
        (lambda t: t.replace("[quick]", "[quick]\nseconds = 60"), "^{algo}: configs/{algo}.toml \\[quick\\] takes frames only"),
        (lambda t: t + "\n[sweeps]\nlr = [1e-3]\n", "^{algo}: configs/{algo}.toml has a table \\[sweeps\\]"),
    ],
)
@pytest.mark.parametrize("algo", LEARNERS)
def test_a_config_file_that_does_not_fit_its_class_is_refused_in_one_line(algo, edit, message):
    cls = config_class(algo)
    text, _ = _config_file(algo)
    assert cls.parse_values(text) == cls.values()
    with pytest.raises(OptionError, match=message.format(algo=algo)) as excinfo:
        cls.parse_values(edit(text))
    assert "\n" not in str(excinfo.value)


def test_the_on_policy_loop_scales_rewards_drops_collection_keys_and_shuts_down_on_error(tmp_path):
    """The loop hands the update a batch without the dropped keys and with rewards times
    reward_scale; an update that raises still leaves train.csv written and no weights file."""
    from torchrl.envs import RewardSum

    from offbench.algorithms.common import recurrent_env, train_env
    from offbench.algorithms.loop import OnPolicyLoop
    from offbench.algorithms.ppo import PPOLSTMConfig

    entry = algo_registry.get("ppo-lstm")
    seen = {}

    class Stop(Exception):
        pass

    for scale in (1.0, 0.25):
        torch.manual_seed(0)
        config = resolve_algo_config(entry, {**tiny("ppo-lstm"), "reward_scale": scale}, "Faces-v0")
        env = offbench.make_env("Faces-v0", num_envs=2, seed=0, split="test")
        ctx = offbench.BuildContext(
            env_id="Faces-v0", env=env, seed=0, config=config,
            make_env=lambda **kw: offbench.make_env("Faces-v0", **kw),
        )
        policy = entry.build(ctx)
        cfg = PPOLSTMConfig.of(config)
        played = recurrent_env(train_env(ctx, cfg.num_envs), policy.collector_policy()).append_transform(RewardSum())
        run_dir = tmp_path / str(scale)
        run_dir.mkdir()
        loop = OnPolicyLoop(ctx, policy, run_dir, cfg, played, policy.training_policy(), drop_keys=("critic_embed",))

        def update(batch, scale=scale):
            seen[scale] = batch
            raise Stop

        with pytest.raises(Stop):
            loop.run(update)
        assert (run_dir / "train.csv").is_file() and not (run_dir / WEIGHTS_FILE).exists()
    assert "critic_embed" not in seen[1.0].keys() and ("next", "reward") in seen[1.0].keys(True)
    assert seen[1.0].batch_size == torch.Size([8, 40])
    assert torch.equal(seen[1.0]["next", "reward"] * 0.25, seen[0.25]["next", "reward"])
    assert seen[1.0]["next", "reward"].abs().sum() > 0


def test_the_paper_preset_is_the_papers_architecture_and_settings():
    entry = algo_registry.get("a2c-lstm")
    paper = resolve_algo_config(entry, {"preset": "paper"}, "Faces-v0")
    assert (paper["actor_lr"], paper["critic_lr"], paper["max_grad_norm"], paper["gamma"]) == (1e-4, 5e-5, 40.0, 0.99)
    assert (paper["lstm_hidden"], paper["fc_hidden"], paper["num_envs"], paper["lmbda"]) == (64, 256, 20, 1.0)
    env = offbench.make_env("Faces-v0", num_envs=2, seed=0, split="test")
    ctx = offbench.BuildContext(env_id="Faces-v0", env=env, seed=0, config=paper, make_env=None)
    policy = entry.build(ctx)
    shapes = {name: tuple(p.shape) for name, p in policy.actor.named_parameters()}
    assert (256, 64) in shapes.values() and (4 * 64, 64) in shapes.values()  # FC(256) after LSTM(64)
    # Per-env overrides of the tuned settings (a2c-lstm's entropy bonus on Faces-Staged-v0) do not
    # reach the paper's preset.
    staged = resolve_algo_config(entry, {"preset": "paper"}, "Faces-Staged-v0")
    assert staged == paper and paper["entropy_coeff"] == 0.01
    assert resolve_algo_config(entry, {}, "Faces-Staged-v0")["entropy_coeff"] > 0.01
    with pytest.raises(ValueError, match="option 'preset' must be one of paper, tuned, got 'fast'"):
        resolve_algo_config(entry, {"preset": "fast"}, "Faces-v0")


@pytest.mark.slow
@pytest.mark.parametrize("algo", LEARNERS)
@pytest.mark.parametrize("env_id", ENVS)
def test_tiny_training_is_reproducible_and_its_weights_reevaluate_exactly(tmp_path, algo, env_id):
    outcomes = [run_cell(tiny_cell(algo, env_id, seed=7), tmp_path / name) for name in ("a", "b")]
    for outcome in outcomes:
        assert outcome.status == "ok", outcome.error
    run = json.loads((outcomes[0].run_dir / "run.json").read_text())
    assert run["train"]["frames"] >= 1280 and run["algo_config"]["num_envs"] == 8
    assert run["train"]["time_limit_hit"] is False
    curves = [pd.read_csv(o.run_dir / "train.csv") for o in outcomes]
    assert {"frames", "wall_time", "mean_return"} <= set(curves[0].columns)
    assert len(curves[0]) and curves[0]["frames"].is_monotonic_increasing
    assert not curves[0]["mean_return"].isna().any()
    pd.testing.assert_frame_equal(curves[0].drop(columns=["wall_time"]), curves[1].drop(columns=["wall_time"]))
    tables = [pd.read_parquet(o.run_dir / "episodes.parquet") for o in outcomes]
    pd.testing.assert_frame_equal(tables[0], tables[1])
    new, stored = reevaluate(outcomes[0].run_dir)
    pd.testing.assert_frame_equal(new.reset_index(drop=True), stored.reset_index(drop=True))


@pytest.mark.slow
@pytest.mark.subprocess
def test_training_gives_the_same_numbers_in_another_process(tmp_path):
    """Same seed, another interpreter with another hash seed: the same curve and episodes."""
    cell = tiny_cell("a2c-lstm", "Faces-Staged-v0", seed=3)
    here = run_cell(cell, tmp_path / "here")
    assert here.status == "ok", here.error
    script = (
        "import sys, json; from offbench.pipeline import Cell, run_cell; from offbench.evaluation import EvalProtocol\n"
        f"cell = Cell('Faces-Staged-v0', 'a2c-lstm', seed=3, algo_options={tiny('a2c-lstm')!r}, "
        "protocol=EvalProtocol(num_traces=4, budget_fracs=(0.2, 1.0), trials=1))\n"
        "out = run_cell(cell, sys.argv[1]); assert out.status == 'ok', out.error\n"
    )
    env = {**os.environ, "PYTHONHASHSEED": "12345"}
    subprocess.run([sys.executable, "-c", script, str(tmp_path / "there")], check=True, env=env, cwd=tmp_path)
    there = tmp_path / "there" / cell.run_id
    pd.testing.assert_frame_equal(
        pd.read_csv(here.run_dir / "train.csv").drop(columns=["wall_time"]),
        pd.read_csv(there / "train.csv").drop(columns=["wall_time"]),
    )
    pd.testing.assert_frame_equal(pd.read_parquet(here.run_dir / "episodes.parquet"),
                                  pd.read_parquet(there / "episodes.parquet"))


def test_the_time_limit_is_a_cap_that_the_summary_reports(tmp_path):
    options = {**tiny("ppo"), "frames": 100_000, "time_limit": 1e-6}
    outcome = run_cell(Cell("Faces-v0", "ppo", seed=0, algo_options=options, protocol=TINY_PROTOCOL), tmp_path)
    assert outcome.status == "ok", outcome.error
    train = json.loads((outcome.run_dir / "run.json").read_text())["train"]
    # Stopped after the first batch, and says so.
    assert train["time_limit_hit"] is True and train["frames"] == 8 * 40


@pytest.fixture(scope="module")
def trained_runs(tmp_path_factory):
    """One tiny finished run per learner on Faces-v0."""
    root = tmp_path_factory.mktemp("trained")
    runs = {}
    for algo in LEARNERS:
        outcome = run_cell(tiny_cell(algo, "Faces-v0"), root)
        assert outcome.status == "ok", outcome.error
        runs[algo] = outcome.run_dir
    return runs


def _fresh_policy(algo: str, run_dir, **overrides):
    entry = algo_registry.get(algo)
    config = {**json.loads((run_dir / "run.json").read_text())["algo_config"], **overrides}
    env = offbench.make_env("Faces-v0", num_envs=2, seed=0, split="test")
    return entry, entry.build(offbench.BuildContext(env_id="Faces-v0", env=env, seed=0, config=config, make_env=None))


def _one_line_error(excinfo, path) -> str:
    message = str(excinfo.value)
    assert "\n" not in message and str(path) in message
    return message


@pytest.mark.parametrize("algo", LEARNERS)
def test_load_restores_the_trained_weights(trained_runs, algo):
    entry, policy = _fresh_policy(algo, trained_runs[algo])
    meta = entry.load(policy, trained_runs[algo])
    saved = torch.load(trained_runs[algo] / WEIGHTS_FILE, weights_only=True)["state_dict"]
    assert meta["algo"] == algo
    for name, tensor in policy.state_dict().items():
        assert torch.equal(tensor, saved[name])


@pytest.mark.parametrize("algo", LEARNERS)
def test_load_refuses_a_truncated_file(tmp_path, trained_runs, algo):
    path = tmp_path / WEIGHTS_FILE
    path.write_bytes((trained_runs[algo] / WEIGHTS_FILE).read_bytes()[:-200])
    entry, policy = _fresh_policy(algo, trained_runs[algo])
    with pytest.raises(ValueError) as excinfo:
        entry.load(policy, tmp_path)
    assert "truncated" in _one_line_error(excinfo, path)


@pytest.mark.parametrize("algo", LEARNERS)
def test_load_refuses_a_tampered_file(tmp_path, trained_runs, algo):
    payload = torch.load(trained_runs[algo] / WEIGHTS_FILE, weights_only=True)
    name = next(iter(payload["state_dict"]))
    payload["state_dict"][name] = payload["state_dict"][name] + 1.0
    torch.save(payload, tmp_path / WEIGHTS_FILE)
    entry, policy = _fresh_policy(algo, trained_runs[algo])
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    with pytest.raises(ValueError) as excinfo:
        entry.load(policy, tmp_path)
    assert "modified" in _one_line_error(excinfo, tmp_path / WEIGHTS_FILE)
    assert all(torch.equal(v, before[k]) for k, v in policy.state_dict().items())  # nothing was loaded


@pytest.mark.parametrize("algo", LEARNERS)
def test_load_refuses_weights_of_another_learner_or_architecture(trained_runs, algo):
    entry, policy = _fresh_policy(algo, trained_runs[algo])
    other = next(a for a in LEARNERS if a != algo)
    with pytest.raises(ValueError) as excinfo:
        entry.load(policy, trained_runs[other])
    assert f"weights of '{other}'" in _one_line_error(excinfo, trained_runs[other] / WEIGHTS_FILE)
    width = {"hidden": [16]} if "hidden" in entry.defaults else {"lstm_hidden": 16}
    _, narrower = _fresh_policy(algo, trained_runs[algo], **width)
    with pytest.raises(ValueError) as excinfo:
        entry.load(narrower, trained_runs[algo])
    assert "does not fit this policy" in _one_line_error(excinfo, trained_runs[algo] / WEIGHTS_FILE)


def test_offbench_evaluate_refuses_a_missing_weights_file(tmp_path):
    outcome = run_cell(tiny_cell("ppo", "Faces-v0"), tmp_path)
    assert outcome.status == "ok", outcome.error
    (outcome.run_dir / WEIGHTS_FILE).unlink()
    with pytest.raises(ValueError, match="no weights file"):
        reevaluate(outcome.run_dir)


def test_env_minibatches_cover_every_env_once_and_refuse_too_many():
    generator = torch.Generator().manual_seed(0)
    parts = list(env_minibatches(10, 3, generator))
    assert len(parts) == 3 and sorted(torch.cat(parts).tolist()) == list(range(10))
    with pytest.raises(ValueError, match="minibatches \\(11\\) cannot exceed num_envs \\(10\\)"):
        list(env_minibatches(10, 11, generator))


@pytest.mark.slow
@pytest.mark.parametrize("algo", LEARNERS)
@pytest.mark.parametrize("env_id", ENVS)
def test_learned_policies_never_take_masked_actions(algo, env_id):
    env = offbench.make_env(env_id, num_envs=16, seed=3, split="train")
    entry = algo_registry.get(algo)
    ctx = offbench.BuildContext(env_id=env_id, env=env, seed=0, config=resolve_algo_config(entry, {}, env_id), make_env=None)
    policy = entry.build(ctx)
    played = entry.wrap_env(env, policy) if entry.wrap_env else env
    for exploration in (ExplorationType.RANDOM, ExplorationType.DETERMINISTIC):
        with set_exploration_type(exploration), torch.no_grad():
            data = played.rollout(200, policy, break_when_any_done=False)
        taken = data["action_mask"].gather(-1, data["action"].unsqueeze(-1))
        assert taken.all(), f"{algo} took a masked action under {exploration}"


@pytest.mark.parametrize("algo", RECURRENT)
def test_recurrent_state_is_reset_between_episodes(algo):
    env = offbench.make_env("Faces-v0", num_envs=2, seed=0, split="test")
    env.set_schedule(torch.tensor([3, 5, 3, 5]), torch.tensor([8, 8, 8, 8]))  # slot 0 plays trace 3 twice
    entry = algo_registry.get(algo)
    config = resolve_algo_config(entry, {}, "Faces-v0")
    policy = entry.build(offbench.BuildContext(env_id="Faces-v0", env=env, seed=0, config=config, make_env=None))
    played = entry.wrap_env(env, policy)
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        data = played.rollout(2 * env.horizon, policy, break_when_any_done=False)
    first, second = data[:, 0], data[:, env.horizon]
    assert second["is_init"].all()
    assert torch.equal(first["observation"], second["observation"])
    # Same observation at the start of each episode and a fresh hidden state: the same logits.
    assert torch.allclose(first["logits"], second["logits"])
    assert torch.count_nonzero(data[:, env.horizon - 1]["actor_h"]) > 0


@pytest.mark.parametrize("env_id", ["Faces-Staged-v0", "Lidar-Shared-v0"])
def test_the_training_collector_policy_collects_what_the_reference_modules_collect(env_id):
    """RecurrentActorCritic.training_policy() (one forward) against collector_policy() (the TorchRL
    composition): from one seed, every key of every collected batch is equal, bit for bit, across
    episode ends (is_init) and batch boundaries, and after a weight update."""
    from torchrl.envs import RewardSum

    from offbench.algorithms.common import recurrent_env, train_collector
    from offbench.algorithms.models import RecurrentActorCritic

    def collect(fast: bool) -> list:
        torch.manual_seed(0)
        env = offbench.make_env(env_id, num_envs=16, seed=1, split="train")
        model = RecurrentActorCritic(env, 16, 16)
        played = recurrent_env(env, model.collector_policy()).append_transform(RewardSum())
        module = model.training_policy() if fast else model.collector_policy()
        collector = train_collector(played, module, 16 * 30, 16 * 30 * 4)
        batches = []
        for i, batch in enumerate(collector):
            batches.append(batch.clone())
            if i == 1:
                with torch.no_grad():
                    for parameter in model.parameters():
                        parameter.add_(0.05 * torch.randn_like(parameter))
                collector.update_policy_weights_()
        collector.shutdown()
        return batches

    reference, fast = collect(False), collect(True)
    assert len(reference) == len(fast) == 4
    assert any(bool(b["is_init"][:, 1:].any()) for b in reference), "no episode ended inside a batch"
    for a, b in zip(reference, fast):
        keys = set(a.keys(True, True))
        assert keys == set(b.keys(True, True))
        for key in keys:
            assert torch.equal(a[key], b[key]), key


def test_the_training_collector_policy_defers_to_the_reference_outside_sampling():
    from offbench.algorithms.common import recurrent_env
    from offbench.algorithms.models import RecurrentActorCritic

    env = offbench.make_env("Faces-v0", num_envs=4, seed=0, split="train")
    model = RecurrentActorCritic(env, 8, 8)
    played = recurrent_env(env, model.collector_policy())
    td = played.reset()
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        a = model.training_policy()(td.clone())
        b = model.collector_policy()(td.clone())
    assert torch.equal(a["action"], b["action"])
    assert torch.equal(a["action"], a["logits"].masked_fill(~a["action_mask"], -float("inf")).argmax(-1))


def test_the_training_collector_policy_zeroes_the_state_of_fresh_episodes():
    """Given stale hidden states, envs flagged is_init start from zeros, as with LSTMModule."""
    from offbench.algorithms.common import recurrent_env
    from offbench.algorithms.models import RecurrentActorCritic

    env = offbench.make_env("Faces-v0", num_envs=6, seed=0, split="train")
    model = RecurrentActorCritic(env, 8, 8)
    td = recurrent_env(env, model.collector_policy()).reset()
    for key in ("actor_h", "actor_c", "critic_h", "critic_c"):
        td.set(key, torch.randn_like(td.get(key)))
    td.set("is_init", torch.tensor([True, False, True, False, False, True]).unsqueeze(-1))
    outputs = []
    for module in (model.training_policy(), model.collector_policy()):
        torch.manual_seed(0)
        with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
            outputs.append(module(td.clone()))
    fast, reference = outputs
    for key in ("action", "action_log_prob", "logits", ("next", "actor_h"), ("next", "critic_c"), "critic_embed"):
        assert torch.allclose(fast[key], reference[key], atol=1e-6), key
    stale = td.clone()
    stale.set("is_init", torch.zeros_like(td.get("is_init")))
    with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
        ignored = model.training_policy()(stale)
    assert not torch.allclose(ignored["logits"][0], fast["logits"][0])


def test_the_sigmoid_tanh_is_torchs_tanh_in_value_and_gradient():
    """models.Tanh (2 sigmoid(2x) - 1) against torch.tanh: values and gradients to float32 rounding
    over the whole range, including saturation; an exact gradient in float64; under vmap."""
    from offbench.algorithms.models import Tanh, _SigmoidTanh, mlp

    x = torch.cat([torch.linspace(-30, 30, 20001), torch.tensor([0.0, 1e-8, -1e-8])]).requires_grad_()
    ours, theirs = Tanh()(x), torch.tanh(x)
    assert (ours - theirs).abs().max() < 3e-7
    assert ours.abs().max() <= 1.0
    g = torch.randn_like(x)
    (grad_ours,) = torch.autograd.grad(ours, x, g)
    (grad_theirs,) = torch.autograd.grad(theirs, x, g)
    assert torch.allclose(grad_ours, grad_theirs, atol=2e-6)
    assert torch.autograd.gradcheck(_SigmoidTanh.apply, (torch.randn(40, dtype=torch.float64, requires_grad=True),))
    batch = torch.randn(3, 6)
    assert torch.allclose(torch.func.vmap(Tanh())(batch), torch.tanh(batch), atol=3e-7)
    assert isinstance(mlp(4, (8,), 2)[1], Tanh)  # the policy-gradient MLPs use it


@pytest.mark.parametrize("mode", ["recurrent", "recurrent-uncut", "step", "rows-3d", "one-row", "no-state", "no-bias"])
def test_the_segment_lstm_computes_what_torchrls_lstm_module_computes(mode):
    """SegmentLSTMModule against LSTMModule on the same nn.LSTM: rows cut at random steps by
    is_init, recorded (non-zero) hidden states, outputs and gradients; batches of other shapes,
    without recorded states, or an LSTM it does not step itself (no bias) as well."""
    from tensordict import TensorDict
    from torchrl.modules import LSTMModule, set_recurrent_mode

    from offbench.algorithms.models import SegmentLSTMModule

    torch.manual_seed(0)
    keys = dict(in_keys=["o", "h", "c"], out_keys=["e", ("next", "h"), ("next", "c")])
    segment = SegmentLSTMModule(input_size=5, hidden_size=7, bias=mode != "no-bias", **keys)
    reference = LSTMModule(lstm=segment.lstm, **keys)
    rows, steps = 9, 12
    is_init = torch.zeros(rows, steps, 1, dtype=torch.bool)
    is_init[:, 0] = True
    if mode != "recurrent-uncut":
        for row in range(rows):
            is_init[row, torch.randint(1, steps, (row % 3 or 1,))] = True  # 1 or 2 cuts per row
    data = TensorDict({"o": torch.randn(rows, steps, 5), "h": torch.randn(rows, steps, 1, 7),
                       "c": torch.randn(rows, steps, 1, 7), "is_init": is_init}, [rows, steps])
    if mode == "step":
        data = data[:, 3]
    elif mode == "rows-3d":
        data = data[:8].reshape(2, 4, steps)
    elif mode == "one-row":
        data = data[1]
    elif mode == "no-state":
        data = data.exclude("h", "c")
    outputs, grads = [], []
    for module in (segment, reference):
        module.zero_grad()
        with set_recurrent_mode(mode != "step"):
            out = module(data.clone())
        out["e"].pow(2).sum().backward()
        outputs.append(out)
        grads.append([p.grad.clone() for p in segment.lstm.parameters()])
    assert outputs[0]["e"].shape == outputs[1]["e"].shape == (*data.shape, 7)
    assert torch.allclose(outputs[0]["e"], outputs[1]["e"], atol=1e-6)
    # The state after the last step is what both give (LSTMModule leaves zeros before it).
    last = (slice(None),) * (data.ndim - 1) + (-1,) if mode != "step" else (...,)
    for key in (("next", "h"), ("next", "c")):
        assert torch.allclose(outputs[0][key][last], outputs[1][key][last], atol=1e-6)
    for a, b in zip(*grads):
        assert torch.allclose(a, b, atol=1e-5)


@pytest.mark.slow
def test_learning_moves_the_score_on_an_easy_variant(tmp_path):
    """Long segments (one face per episode) make "ask the cloud once, then reuse" easy to learn."""
    easy = {"segment_mean": 200.0, "horizon": 20}
    protocol = EvalProtocol(num_traces=50, budget_fracs=(0.2, 1.0), trials=1)
    learned = run_cell(
        Cell("Faces-v0", "a2c-lstm", seed=0, env_options=easy, protocol=protocol,
             algo_options={"frames": 40_960, "num_envs": 64, "rollout": 20, "minibatches": 2, "time_limit": None,
                           "actor_lr": 3e-3, "critic_lr": 3e-3}),
        tmp_path,
    )
    random = run_cell(Cell("Faces-v0", "random", seed=0, env_options=easy, protocol=protocol), tmp_path)
    assert learned.status == "ok" and random.status == "ok", (learned.error, random.error)
    a = pd.read_parquet(learned.run_dir / "episodes.parquet").sort_values("episode")["return"].to_numpy()
    b = pd.read_parquet(random.run_dir / "episodes.parquet").sort_values("episode")["return"].to_numpy()
    diff = a - b
    # Paired over identical episodes; five standard errors above zero cannot happen by chance.
    standard_error = diff.std(ddof=1) / np.sqrt(len(diff))
    assert diff.mean() > 5 * standard_error and diff.mean() > 10.0, (diff.mean(), standard_error)


def test_config_precedence_defaults_env_preset_user():
    from offbench.registry import AlgoEntry

    entry = AlgoEntry(
        id="demo-learner",
        description="",
        build=lambda ctx: None,
        defaults={"lr": 1.0, "frames": 10, "preset": "base"},
        env_defaults={"Faces-Staged-v0": {"lr": 2.0}},
        presets={"base": {}, "paper": {"lr": 3.0, "frames": 20}},
    )
    assert resolve_algo_config(entry, {}, "Faces-v0")["lr"] == 1.0
    assert resolve_algo_config(entry, {}, "Faces-Staged-v0")["lr"] == 2.0
    assert resolve_algo_config(entry, {"preset": "paper"}, "Faces-Staged-v0")["lr"] == 3.0
    assert resolve_algo_config(entry, {"preset": "paper", "lr": 4.0}, "Faces-v0") == {"lr": 4.0, "frames": 20, "preset": "paper"}
    with pytest.raises(ValueError, match="has no option"):
        resolve_algo_config(entry, {"learning_rate": 1.0}, "Faces-v0")


def _override_values(text: str) -> dict:
    """The settings of an override cell, ``k = v, k = v`` (TOML values), as a dict."""
    return tomllib.loads("\n".join(part.strip() for part in re.split(r",\s*(?=[a-z_]+ = )", text)))


def test_every_per_env_override_names_its_study_in_docs():
    """Each [env."<id>"] table of algorithms/configs/*.toml has its row in docs/algorithms.md's table
    "Per-env overrides and the studies that chose them", with the same values."""
    root = resources.files("offbench.algorithms") / "configs"
    docs = (Path(__file__).resolve().parents[1] / "docs" / "algorithms.md").read_text()
    section = docs.split("### Per-env overrides and the studies that chose them", 1)[1].split("\n## ", 1)[0]
    rows = {}
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) >= 3 and cells[0] not in ("learner", "---"):
            rows[(cells[0], cells[1])] = cells[2]
    for path in sorted(root.iterdir()):
        if not path.name.endswith(".toml"):
            continue
        learner = path.name[: -len(".toml")]
        for env_id, table in tomllib.loads(path.read_text()).get("env", {}).items():
            assert (learner, env_id) in rows, f"{learner} on {env_id}: no row in docs/algorithms.md's override table"
            assert _override_values(rows[(learner, env_id)]) == table, (learner, env_id)
