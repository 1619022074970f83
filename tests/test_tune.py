"""offbench tune: studies on the val split only, resumed from their SQLite file, written as a per-env override.

The studies here are tiny (a few val traces, one trial per episode, a learner trained for a few
thousand frames on small banks) but go through the real command, Optuna, training and the
evaluation protocol.
"""

from __future__ import annotations

import dataclasses
import sys
import tomllib
from importlib import resources
from pathlib import Path

import pytest

from offbench.algorithms.spaces import Dimension, SearchSpace, integers, log_uniform, one_of, search_space_of, uniform
from offbench.cli import main
from offbench.registry import algo_registry, env_registry

optuna = pytest.importorskip("optuna")

#: A small val protocol and small banks: every study below plays a few hundred episodes at most.
SMALL = ["--env-opt", "num_traces=24", "--val-traces", "6", "--val-trials", "1", "--budget-fracs", "0.2,1"]
#: ppo on a tiny batch: 16 envs, the declared space's rollouts (16..64), two pruner reports.
PPO = ["ppo", "--env", "Faces-v0", *SMALL, "--frames", "3072", "--algo-opt", "num_envs=16",
       "--reports", "2", "--prune-traces", "3"]


def _tune(args: list[str], capsys) -> tuple[int, str, str]:
    code = main(["tune", *args])
    out, err = capsys.readouterr()
    return code, out, err


def _study(study_dir: Path) -> tuple[Path, object]:
    (path,) = sorted(study_dir.glob("*.db"))
    storage = f"sqlite:///{path}"
    (name,) = optuna.study.get_all_study_names(storage)
    return path, optuna.load_study(study_name=name, storage=storage)


def toml_text(study_dir: Path) -> str:
    (path,) = study_dir.glob("*.toml")
    return path.read_text()


@pytest.fixture
def split_spy(monkeypatch):
    """Every split any env is built on while the test runs (every env goes through a registry:
    the single-robot one or the fleet one)."""
    from offbench.fleets import fleet_env_registry

    seen: list[str] = []
    for registry in (env_registry, fleet_env_registry):
        def get(env_id, real_get=registry.get):
            entry = real_get(env_id)

            def make(**kwargs):
                seen.append(kwargs["split"])
                return entry.make(**kwargs)

            return dataclasses.replace(entry, make=make)

        monkeypatch.setattr(registry, "get", get)
    return seen


# ----------------------------------------------------------------------------- the search spaces
@pytest.mark.parametrize("algo", [e.id for e in algo_registry.entries() if search_space_of(e.id) is not None])
def test_every_declared_space_fits_its_policys_options(algo):
    """Each declared dimension names an option of the policy and stays inside its range."""
    from offbench.tuning import _check_space

    entry = algo_registry.get(algo)
    space = search_space_of(algo)
    assert len(space) >= 1
    _check_space(algo, space, entry.option_schema())  # raises on a name or value the policy refuses


def test_the_learners_declare_their_spaces_on_their_config_classes():
    from offbench.algorithms.ppo import PPOConfig

    for algo in ("ppo", "ppo-lstm", "a2c-lstm", "dqn"):
        algo_registry.get(algo)
        assert search_space_of(algo) is not None, algo
    assert search_space_of("ppo") is PPOConfig.search_space
    assert set(PPOConfig.search_space.dimensions) == {"lr", "entropy_coeff", "rollout", "epochs", "minibatches"}
    assert search_space_of("all-robot") is None


def test_dimensions_from_values_and_their_samples():
    assert Dimension.from_value([16, 32]) == one_of(16, 32)
    assert Dimension.from_value({"low": 1e-4, "high": 3e-3, "log": True}) == log_uniform(1e-4, 3e-3)
    assert Dimension.from_value({"low": 1, "high": 5, "int": True}) == integers(1, 5)
    for bad, message in (({"low": 2, "high": 1}, "must be below"), ({"low": 0, "high": 1, "log": True}, "low > 0"),
                         ({"low": 0.5}, "a table of low, high"), ([], "empty"), ([1, 1], "twice"), ("x", "list of choices")):
        with pytest.raises(ValueError, match=message):
            Dimension.from_value(bad)
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    for _ in range(30):
        trial = study.ask()
        lr = log_uniform(1e-4, 3e-3).suggest(trial, "lr")
        hidden = one_of([64, 64], [128, 128]).suggest(trial, "hidden")
        assert 1e-4 <= lr <= 3e-3 and float(f"{lr:.3g}") == lr  # rounded: the written value is the one played
        assert hidden in ((64, 64), (128, 128))
    assert SearchSpace(lr=log_uniform(1e-4, 1e-3)).replace(epochs=one_of(4)).without("lr").dimensions == {"epochs": one_of(4)}
    # What a study enqueues to play the current settings first: None for a value outside the space.
    assert log_uniform(1e-4, 3e-3).encode(1e-3) == 1e-3 and log_uniform(1e-4, 3e-3).encode(0.01) is None
    assert one_of(16, 32).encode(32) == 32 and one_of(16, 32).encode(8) is None
    assert one_of([64, 64], [128, 128]).encode([64, 64]) == "[64, 64]"
    assert integers(1, 12).encode(3) == 3 and uniform(0.0, 1.0).encode(None) is None


# ----------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (["ppp", "--env", "Faces-v0"], "did you mean ppo"),
        (["ppo", "--env", "Face-v0"], "did you mean Faces-v0"),
        (["ppo", "--env", "Faces-v0", "--trials", "0"], "--trials must be >= 1"),
        (["ppo", "--env", "Faces-v0", "--space", "lrr=[0.1, 0.2]"], "names 'lrr', which is not one of its options; did you mean lr"),
        (["ppo", "--env", "Faces-v0", "--space", "lr={low=-1, high=1}"], "does not fit its option"),
        (["ppo", "--env", "Faces-v0", "--space", "frames=[1000, 2000]"], "frames is the training budget"),
        (["ppo", "--env", "Faces-v0", "--space", "epochs={low=1, high=4}"], "'epochs' is an integer setting"),
        (["ppo", "--env", "Faces-v0", "--space", "lr=[0.001]", "--algo-opt", "lr=0.001"], "search it or fix it"),
        (["ppo", "--env", "Faces-v0", "--algo-opt", "lr=fast"], "'lr' must be"),
        (["ppo", "--env", "Faces-v0", "--frames", "10", "--quick"], "not allowed with argument"),
        (["threshold", "--env", "Faces-v0", "--quick"], "threshold does not train"),
        (["all-robot", "--env", "Faces-v0"], "all-robot declares no search space"),
        (["oracle", "--env", "Faces-v0"], "nothing to tune"),
        (["threshold", "--env", "Faces-v0", "--val-traces", "500"], "--val-traces 500: Faces-v0 has 100 val traces"),
        (["periodic", "--env", "Lidar-Fleet-v0"], "a fleet heuristic sweeps its setting on the val fleets"),
        (["bound", "--env", "Lidar-Fleet-v0"], "nothing to tune"),
        (["ppo", "--env", "Lidar-Fleet-v0"], "single-robot"),
        (["mappo", "--env", "Faces-v0"], "fleet"),
        (["mappo", "--env", "Lidar-Fleet-v0", "--env-opt", "robots=1"], "robots"),
    ],
)
def test_bad_input_is_one_line_exit_2_before_any_work(args, fragment, tmp_path, capsys):
    study_dir = tmp_path / "studies"
    code, out, err = _tune([*args, "--study-dir", str(study_dir)], capsys)
    assert code == 2, (out, err)
    assert err.startswith("offbench: error: ") and err.count("\n") == 1, err
    assert fragment in err
    assert not study_dir.exists()


def test_without_optuna_the_command_names_the_extra(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "optuna", None)  # import optuna raises ImportError
    code, _, err = _tune(["threshold", "--env", "Faces-v0", "--study-dir", str(tmp_path / "s")], capsys)
    assert code == 2
    assert err == "offbench: error: offbench tune needs optuna: pip install 'offbench[tune]'\n"
    assert not (tmp_path / "s").exists()


# ----------------------------------------------------------------------------- studies
def test_a_heuristic_study_writes_resumes_and_never_reads_test(tmp_path, capsys, split_spy):
    study_dir = tmp_path / "studies"
    args = ["threshold", "--env", "Faces-v0", *SMALL, "--study-dir", str(study_dir)]
    code, out, err = _tune([*args, "--trials", "2"], capsys)
    assert code == 0, err
    path, study = _study(study_dir)
    assert path.name.startswith("threshold__Faces-v0__") and len(study.trials) == 2
    first = [(t.number, t.value, t.user_attrs["settings"]) for t in study.trials]

    written = tomllib.loads(path.with_suffix(".toml").read_text())
    (value,) = written["env"]["Faces-v0"].values()
    best = max(study.trials, key=lambda t: t.value)
    assert written == {"env": {"Faces-v0": {"threshold": best.user_attrs["settings"]["threshold"]}}}
    assert 0.0 <= value <= 1.0
    text = path.with_suffix(".toml").read_text()
    assert f"Best validation mean return {best.value:.4f}" in text and "offbench tune threshold --env Faces-v0" in text
    assert "[algo_options.threshold]" in text  # heuristics have no config file: how to adopt it
    assert "| threshold | Faces-v0 | threshold = " in out  # the docs line

    # The same command with more trials resumes: the first two are kept, one more is run.
    code, out, _ = _tune([*args, "--trials", "3"], capsys)
    assert code == 0 and "1 trial(s) in" in out and "(2 before this session)" in out
    _, study = _study(study_dir)
    assert [(t.number, t.value, t.user_attrs["settings"]) for t in study.trials][:2] == first
    assert len(study.trials) == 3
    code, out, _ = _tune([*args, "--trials", "3"], capsys)
    assert code == 0 and "0 trial(s) in" in out

    # A changed setting is another study, in another file.
    code, _, _ = _tune([*args, "--trials", "1", "--val-trials", "2"], capsys)
    assert code == 0 and len(list(study_dir.glob("*.db"))) == 2
    assert set(split_spy) == {"val"}


@pytest.mark.slow
def test_a_learner_study_trains_reports_and_writes_a_loadable_override(tmp_path, capsys, split_spy):
    from offbench.algorithms.ppo import PPOConfig

    study_dir = tmp_path / "studies"
    code, out, err = _tune([*PPO, "--trials", "2", "--study-dir", str(study_dir)], capsys)
    assert code == 0, err
    _, study = _study(study_dir)
    assert [t.state for t in study.trials] == [optuna.trial.TrialState.COMPLETE] * 2
    # The first trial plays the current settings (the config file's), so the study compares with them.
    assert study.trials[0].user_attrs["current"] is True
    assert study.trials[0].user_attrs["settings"] == {"lr": 0.001, "entropy_coeff": 0.01, "rollout": 32,
                                                      "epochs": 8, "minibatches": 8}
    assert "the current settings: trial 0" in out and "current settings" in toml_text(study_dir)
    for trial in study.trials:
        assert list(trial.intermediate_values) == [1]  # one report, at half the budget
        assert trial.user_attrs["train"]["frames"] >= 3072 // 2
    assert set(split_spy) == {"train", "val"}

    # The written override loads through the learner's config file format and class.
    (toml,) = study_dir.glob("*.toml")
    text = resources.files("offbench.algorithms").joinpath("configs", "ppo.toml").read_text()
    values = PPOConfig.parse_values(text + "\n" + toml.read_text())
    override = values.env_defaults["Faces-v0"]
    best = max(study.trials, key=lambda t: (t.value, -t.number))
    # The table holds what differs from [defaults] (not the budget), and gives the best trial's config.
    assert override["num_envs"] == 16 and "frames" not in override
    assert all(values.defaults[k] != v for k, v in override.items())
    adopted = {**values.defaults, **override}
    assert adopted == {**values.defaults, "num_envs": 16, **best.user_attrs["settings"]}
    assert PPOConfig.of(adopted).minibatches <= 16
    assert "| ppo | Faces-v0 | num_envs = 16" in out and "3,072 frames (custom)" in out


def test_pruner_reports_leave_training_unchanged(tmp_path, split_spy):
    """The same trial with and without intermediate val reports trains the same policy: the
    final val return is identical to the last bit."""
    from offbench.tuning import _Objective, plan_study

    def final(reports: int) -> tuple[float, dict]:
        spec = plan_study("ppo", "Faces-v0", env_options={"num_traces": 24}, algo_options={"num_envs": 16},
                          frames=2048, val_traces=4, val_trials=1, budget_fracs=[0.5], prune_traces=3,
                          reports=reports)
        trial = optuna.trial.FixedTrial({"lr": 0.002, "entropy_coeff": 0.01, "rollout": 16, "epochs": 4,
                                         "minibatches": 4})
        return _Objective(spec, optuna)(trial), trial.user_attrs

    with_reports, attrs = final(4)
    without, plain = final(0)
    assert {"report_1_frames", "report_2_frames", "report_3_frames"} <= set(attrs)
    assert not any(k.startswith("report_") for k in plain)
    assert with_reports == without
    assert set(split_spy) == {"train", "val"}


def test_a_space_the_config_class_refuses_is_infeasible_not_trained(tmp_path, capsys):
    """minibatches above num_envs: the trial is recorded as infeasible with the class's reason."""
    study_dir = tmp_path / "studies"
    args = [arg if arg != "num_envs=16" else "num_envs=2" for arg in PPO]
    args += ["--space", "minibatches=[4]", "--trials", "1", "--study-dir", str(study_dir)]
    code, out, _ = _tune(args, capsys)
    assert code == 1 and "no trial completed" in out
    assert "infeasible (ppo: option 'minibatches' (4) cannot exceed num_envs (2)" in out
    _, study = _study(study_dir)
    assert study.trials[0].state == optuna.trial.TrialState.PRUNED


def test_every_documented_tune_command_plans(monkeypatch, tmp_path, capsys):
    """Each `offbench tune` line of the README's and docs' code blocks parses and passes every check
    (the study itself is stubbed out)."""
    import shlex

    import offbench.tune_command

    root = Path(__file__).resolve().parents[1]
    lines, fenced = [], False
    for doc in [root / "README.md", *sorted((root / "docs").glob("*.md"))]:
        for line in doc.read_text(encoding="utf-8").splitlines():
            if line.lstrip().startswith("```"):
                fenced = not fenced
            elif fenced and line.strip().startswith("offbench tune"):
                lines.append(line.split("  #")[0].strip())
    assert len(lines) >= 4

    def stop(spec, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(offbench.tune_command, "run_study", stop)
    for line in lines:
        code, _, err = _tune([*shlex.split(line)[2:], "--study-dir", str(tmp_path)], capsys)
        assert code == 130, (line, err)


def test_the_override_holds_what_differs_from_the_defaults(tmp_path):
    """The table gives the best trial's config on the env: only what differs from [defaults], an
    empty table when nothing does, and a warning when a preset would replace its values."""
    from offbench.tune_command import override_text, override_values
    from offbench.tuning import StudyResult, plan_study

    def result(algo, settings, **kwargs):
        spec = plan_study(algo, "Faces-Staged-v0", quick=True, **kwargs)
        best = {"number": 3, "value": -50.0, "settings": settings}
        return StudyResult(spec, tmp_path / f"{spec.name}.db", {"complete": 4, "pruned": 0, "infeasible": 0, "failed": 0},
                           best, 4, 0)

    same = result("ppo", {"lr": 0.001, "entropy_coeff": 0.01, "rollout": 32, "epochs": 8, "minibatches": 8})
    assert override_values(same) == {}
    assert "(Empty: the best settings are the defaults" in override_text(same, "offbench tune ppo")
    assert "| ppo | Faces-Staged-v0 | none (the defaults) |" in override_text(same, "offbench tune ppo")
    # a2c-lstm's existing Faces-Staged-v0 table (num_envs 1024 is not searched) is kept in the new one.
    a2c = result("a2c-lstm", {"actor_lr": 0.002, "critic_lr": 0.001, "entropy_coeff": 0.05, "rollout": 16,
                              "minibatches": 4})
    assert override_values(a2c) == {"num_envs": 1024, "rollout": 16, "actor_lr": 0.002, "entropy_coeff": 0.05}
    assert "Warning" not in override_text(a2c, "offbench tune a2c-lstm")
    paper = result("a2c-lstm", {"entropy_coeff": 0.03}, algo_options={"preset": "paper"},
                   space={"entropy_coeff": {"low": 0.001, "high": 0.1, "log": True}})
    assert "# Warning: the preset replaces entropy_coeff" in override_text(paper, "offbench tune a2c-lstm")


# ----------------------------------------------------------------------------- fleet learners
#: A tiny LIDAR fleet: 2 robots, 20-step traces, 6 val fleets.
FLEET = ["--env", "Lidar-Fleet-v0", "--env-opt", "robots=2", "--env-opt", "drive_steps=60", "--env-opt", "horizon=20",
         "--env-opt", "eval_stride=20", "--env-opt", "drives={fit = 3, train = 1, val = 2, test = 1}",
         "--val-trials", "1", "--budget-fracs", "0.2,1"]


def test_a_fleet_learner_study_trains_on_train_scores_val_fleets_and_writes_an_override(tmp_path, capsys, split_spy):
    study_dir = tmp_path / "studies"
    code, out, err = _tune(["ippo", *FLEET, "--frames", "64", "--algo-opt", "num_envs=2", "--algo-opt", "rollout=8",
                            "--trials", "2", "--study-dir", str(study_dir)], capsys)
    assert code == 0, err
    assert "no trial is pruned" in out
    _, study = _study(study_dir)
    assert [t.state for t in study.trials] == [optuna.trial.TrialState.COMPLETE] * 2
    assert study.trials[0].user_attrs["current"] is True  # the defaults first
    assert set(study.trials[1].user_attrs["settings"]) == {"lr", "entropy_coeff", "gamma", "reward_scale"}
    assert all(t.user_attrs["train"]["frames"] >= 64 for t in study.trials)
    assert set(split_spy) == {"train", "val"}  # never test
    text = toml_text(study_dir)
    assert "ippo is a fleet learner without a config file" in text and '[env."Lidar-Fleet-v0"]' in text
    values = tomllib.loads(text)["env"]["Lidar-Fleet-v0"]
    assert values["num_envs"] == 2 and values["rollout"] == 8 and "frames" not in values
