"""One way to write a scenario: shared options declared once, configs as the single source of the
defaults, one validation path, one trace loader, ``privileged`` never an option, old spellings.

Parametrised over the registry's built-in scenarios; nothing here builds a LIDAR bank (the LIDAR
entries are exercised through their validation and through replayed traces files).
"""

from __future__ import annotations

import dataclasses
import inspect
import warnings
from pathlib import Path

import pytest
import torch
from torchrl.envs.utils import check_env_specs

import offbench
from offbench.building import check_env_options
from offbench.envs.faces import FacesConfig, build_face_banks
from offbench.envs.scenario import (
    SHARED_OPTIONS,
    ScenarioConfig,
    inherited,
    make_scenario_env,
    option,
    scenario_entry,
    shared,
)
from offbench.envs.synthetic import synthetic_bank
from offbench.envs.traces import TraceBank, TraceFileError
from offbench.options import DeprecatedSpellingWarning, Option, OptionError
from offbench.registry import env_registry

#: The options every scenario has (``num_traces`` and ``horizon`` only where the bank has them).
ALWAYS_SHARED = ("reward", "loss", "alpha", "beta", "costs", "budget_fracs", "network", "traces")
BUILTIN = [entry.id for entry in env_registry.entries() if env_registry.source(entry.id).builtin]


def _constraints(declared: Option) -> tuple:
    """Everything an option allows, without its default and its doc line (which may differ)."""
    return (dataclasses.replace(declared, default=None, doc=""), declared.validator)


def test_every_builtin_scenario_is_written_the_one_way():
    assert {"Faces-v0", "Faces-Staged-v0", "Lidar-v0", "Lidar-Shared-v0", "Video-v0"} <= set(BUILTIN)
    for env_id in BUILTIN:
        config = getattr(env_registry.get(env_id).make, "config", None)
        assert isinstance(config, type) and issubclass(config, ScenarioConfig), env_id


@pytest.mark.parametrize("name", sorted(SHARED_OPTIONS))
def test_shared_options_have_identical_constraints_on_every_scenario(name):
    declared = {env_id: env_registry.get(env_id).options.get(name) for env_id in BUILTIN}
    if name in ALWAYS_SHARED:
        assert all(o is not None for o in declared.values()), declared
    expected = _constraints(SHARED_OPTIONS[name])
    for env_id, got in declared.items():
        if got is not None:
            assert _constraints(got) == expected, (env_id, name)


def test_the_shared_constraints_are_the_strictest():
    assert SHARED_OPTIONS["budget_fracs"].unique and SHARED_OPTIONS["budget_fracs"].low_open
    assert (SHARED_OPTIONS["budget_fracs"].low, SHARED_OPTIONS["budget_fracs"].high) == (0.0, 1.0)
    for env_id in BUILTIN:
        with pytest.raises(OptionError, match="lists 0.5 twice"):
            check_env_options(env_id, {"budget_fracs": [0.5, 0.5]})
        with pytest.raises(OptionError, match=r"\(0, 1\]"):
            check_env_options(env_id, {"budget_fracs": [0.0]})


@pytest.mark.parametrize("env_id", BUILTIN)
def test_option_table_is_the_config_fields_and_their_defaults(env_id):
    entry = env_registry.get(env_id)
    config = entry.make.config
    fields = {f.name: f for f in dataclasses.fields(config)}
    assert list(entry.options) == list(fields) == list(config.options())
    defaults = config()
    for name, declared in entry.options.items():
        assert declared.default == getattr(defaults, name), name
        assert declared.doc and "\n" not in declared.doc, name
        declared.check(name, declared.default)  # every default is a valid value
    # The maker's signature lists the same options with the same defaults.
    params = inspect.signature(entry.make).parameters
    assert set(params) - {"num_envs", "seed", "split", "privileged"} == set(fields)
    assert all(params[name].default == declared.default for name, declared in entry.options.items())
    with pytest.raises(dataclasses.FrozenInstanceError):
        defaults.reward = "paper-text"


def test_each_scenario_keeps_its_defaults():
    faces = env_registry.get("Faces-v0").options
    assert (faces["horizon"].default, faces["segment_mean"].default, faces["p_seen"].default) == (80, 7.0, 0.6)
    assert faces["refresh_every"].default == 3 and faces["cloud"].default == "ground-truth"
    assert env_registry.get("Lidar-v0").options["network"].default == "wifi"
    assert env_registry.get("Lidar-Shared-v0").options["network"].default == "cellular"
    assert env_registry.get("Lidar-v0").options["horizon"].default == 80
    assert env_registry.get("Video-v0").options["network"].default == "instant"


@pytest.mark.parametrize("path", ["traces_{splt}.parquet", "runs/{name}/t.parquet", "t_{split.__class__}.parquet"])
def test_an_unknown_placeholder_is_the_same_one_line_error_on_every_scenario(path):
    messages = {}
    for env_id in BUILTIN:
        for door in ("make_env", "make"):
            with pytest.raises(OptionError) as info:
                if door == "make_env":
                    offbench.make_env(env_id, traces=path)
                else:  # the entry's own maker validates too (one path for every scenario)
                    env_registry.get(env_id).make(traces=path)
            text = str(info.value)
            assert "\n" not in text and text.startswith(f"{env_id}: ")
            messages[env_id, door] = text[len(env_id) + 2 :]
    assert len(set(messages.values())) == 1, messages
    assert "the only placeholder is {split}" in next(iter(messages.values()))


@pytest.mark.parametrize("env_id", BUILTIN)
def test_privileged_is_never_a_user_option(env_id):
    entry = env_registry.get(env_id)
    assert "privileged" not in entry.options
    for door in (lambda: check_env_options(env_id, {"privileged": True}),
                 lambda: entry.make.config.from_options({"privileged": True}, env_id)):
        with pytest.raises(OptionError, match="'privileged' cannot be set as an option") as info:
            door()
        assert "\n" not in str(info.value)
    # offbench itself still sets it for the oracle's env.
    assert inspect.signature(entry.make).parameters["privileged"].default is False


@pytest.fixture(scope="module")
def trace_files(tmp_path_factory):
    """A plain traces file and one file per split, of a bank every scenario can replay."""
    root = tmp_path_factory.mktemp("traces")
    banks = {split: synthetic_bank(num_traces=4, horizon=6, num_classes=3, seed=i)
             for i, split in enumerate(("train", "val", "test"))}
    for split, bank in banks.items():
        bank.to_parquet(root / f"t_{split}.parquet")
    return root, banks


@pytest.mark.parametrize("env_id", BUILTIN)
def test_one_trace_loader_on_every_scenario(env_id, trace_files):
    root, banks = trace_files
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # one file per split: no warning
        for split in ("train", "val", "test"):
            env = offbench.make_env(env_id, split=split, num_envs=2, traces=str(root / "t_{split}.parquet"))
            assert env.bank.digest() == banks[split].digest() and env.env_id == env_id
    check_env_specs(env)
    plain = str(root / "t_test.parquet")
    with pytest.warns(UserWarning, match="the val split replays the same traces as the test split"):
        offbench.make_env(env_id, split="val", traces=plain)
    # num_traces keeps the first traces of a replayed file on every scenario that has it.
    if "num_traces" in env_registry.get(env_id).options:
        first = offbench.make_env(env_id, traces=plain, num_traces=2).bank
        assert torch.equal(first.trace_ids, banks["test"].trace_ids[:2])
    with pytest.raises(TraceFileError, match="traces file not found"):
        offbench.make_env(env_id, split="val", traces=str(root / "missing_{split}.parquet"))
    with pytest.raises(OptionError, match="traces file not found") as info:
        check_env_options(env_id, {"traces": str(root / "missing.parquet")})
    assert str(info.value).startswith(f"{env_id}: option 'traces'")


def test_a_file_that_records_its_splits_gives_each_split_its_traces(tmp_path):
    bank = synthetic_bank(num_traces=6, horizon=5, num_classes=3, seed=4)
    recorded = dataclasses.replace(bank, provenance={"splits": {"train": [0, 1, 2], "val": [3], "test": [5, 4]}})
    path = recorded.to_parquet(tmp_path / "bank.parquet")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        test = offbench.make_env("Faces-v0", traces=str(path)).bank
        val = offbench.make_env("Video-v0", traces=str(path), split="val").bank
    assert test.trace_ids.tolist() == [5, 4] and torch.equal(test.label, bank.label[[5, 4]])
    assert val.trace_ids.tolist() == [3]


def test_cloud_oracle_is_the_old_spelling_of_ground_truth():
    with pytest.warns(DeprecatedSpellingWarning, match="'oracle' is the old spelling of 'ground-truth'") as caught:
        old = offbench.make_env("Faces-v0", cloud="oracle", num_traces=5).bank
    assert all("\n" not in str(w.message) for w in caught)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        new = offbench.make_env("Faces-v0", cloud="ground-truth", num_traces=5).bank
        default = offbench.make_env("Faces-v0", num_traces=5).bank
    assert old.digest() == new.digest() == default.digest()
    assert torch.equal(old.cloud_pred, old.label) and bool((old.cloud_conf == 1).all())
    assert old.provenance["cloud"] == "ground-truth"
    # Validation names the new spelling, and the data functions take the old one too.
    with pytest.warns(DeprecatedSpellingWarning):
        assert check_env_options("Faces-Staged-v0", {"cloud": "oracle"}) == {"cloud": "ground-truth"}
    with pytest.warns(DeprecatedSpellingWarning, match="cloud='oracle' is the old spelling"):
        banks = build_face_banks(splits={"test": 5}, cloud="oracle")
    assert banks["test"].digest() == new.digest()
    assert FacesConfig.from_options({"cloud": "svm-all"}, "Faces-v0").cloud == "svm-all"
    with pytest.raises(OptionError, match="must be one of ground-truth, svm-all"):
        check_env_options("Faces-v0", {"cloud": "human"})


def test_an_option_alias_is_replaced_with_a_one_line_note():
    declared = Option("str", default="new", choices=("new", "other"), aliases={"old": "new"})
    assert declared.aliases == (("old", "new"),) and hash(declared)
    with pytest.warns(DeprecatedSpellingWarning, match="option 'x': 'old' is the old spelling of 'new'") as caught:
        assert declared.check("x", "old") == "new"
    assert len(caught) == 1 and "\n" not in str(caught[0].message)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert declared.check("x", "other") == "other"
    for bad in ({"old": "missing"}, {"other": "new"}):
        with pytest.raises(ValueError, match="alias"):
            Option("str", choices=("new", "other"), aliases=bad)


# -------------------------------------------------------------- a scenario written from scratch
@dataclasses.dataclass(frozen=True)
class BlinkConfig(ScenarioConfig):
    """A toy scenario's options (the way docs/plugins.md writes one)."""

    horizon: int = shared("horizon", 12)
    num_traces: int | None = shared("num_traces")
    accuracy: float = option("float", 0.6, low=0.0, high=1.0, doc="probability that the robot is right")
    data_seed: int = option("int", 0, low=0, doc="seed of the traces")


def blink_bank(config: BlinkConfig, split: str) -> TraceBank:
    seed = config.data_seed * 3 + ("train", "val", "test").index(split)
    return synthetic_bank(num_traces=config.num_traces or 8, horizon=config.horizon, num_classes=4,
                          seed=seed, robot_accuracy=config.accuracy)


BLINK_V0 = scenario_entry("Blink-v0", "a toy stream", BlinkConfig, blink_bank)


def test_a_new_scenario_is_its_dataclass_and_its_data_source():
    assert set(BLINK_V0.options) == set(SHARED_OPTIONS) | {"accuracy", "data_seed"}
    env = BLINK_V0.make(num_envs=3, seed=1, split="val", privileged=True, horizon=5, accuracy=0.9)
    check_env_specs(env)
    assert env.env_id == "Blink-v0" and env.bank.horizon == 5 and "privileged" in env.reset().keys()
    assert env.reward_model.preset == "paper-code"
    for bad, match in (({"accuracy": 2.0}, r"'accuracy' must be a finite number in \[0, 1\]"),
                       ({"horizon": 0}, "'horizon' must be an integer >= 1"),
                       ({"acuracy": 0.5}, "did you mean accuracy")):
        with pytest.raises(OptionError, match=match) as info:
            BLINK_V0.make(**bad)
        assert str(info.value).startswith("Blink-v0") and "\n" not in str(info.value)
    # The shared helper is also the door for building one outside a registry entry.
    direct = make_scenario_env(BlinkConfig(reward="paper-text"), blink_bank, env_id="Blink-v0", protocol="staged")
    assert direct.protocol == "staged" and direct.reward_model.preset == "paper-text"
    with pytest.raises(ValueError, match="unknown split 'holdout'"):
        make_scenario_env(BlinkConfig(), blink_bank, env_id="Blink-v0", split="holdout")


def test_the_scenario_of_docs_plugins_builds_and_validates():
    text = (Path(__file__).resolve().parents[1] / "docs" / "plugins.md").read_text()
    code = text.split("# mypkg/scenario.py\n", 1)[1].split("```", 1)[0]
    namespace: dict = {}
    exec(compile(code, "docs/plugins.md", "exec"), namespace)
    entry = namespace["BLINK_V0"]
    env = entry.make(num_envs=2, split="train", privileged=True, num_traces=3)
    check_env_specs(env)
    assert env.bank.num_traces == 3 and env.bank.horizon == 40
    with pytest.raises(OptionError, match="Blink-v0: option 'accuracy'"):
        entry.make(accuracy=-0.1)


def test_a_config_field_without_a_declaration_is_refused():
    @dataclasses.dataclass(frozen=True)
    class Undeclared(ScenarioConfig):
        speed: float = 1.0

    with pytest.raises(TypeError, match="Undeclared.speed is not declared as an option"):
        Undeclared.options()
    with pytest.raises(KeyError, match="'speed' is not a shared scenario option"):
        shared("speed")


def test_an_inherited_option_keeps_its_constraints_with_a_new_default():
    @dataclasses.dataclass(frozen=True)
    class Harder(FacesConfig):
        p_seen: float = inherited(FacesConfig, "p_seen", 0.5)

    declared, base = Harder.options()["p_seen"], FacesConfig.options()["p_seen"]
    assert declared.default == Harder().p_seen == 0.5 and base.default == 0.6
    assert _constraints(declared) == _constraints(base) and declared.doc == base.doc
    with pytest.raises(KeyError, match="FacesConfig has no option 'p_unseen'"):
        inherited(FacesConfig, "p_unseen", 0.5)


def test_the_old_module_names_still_import():
    from offbench.envs import budget, network
    from offbench.envs.links import interface

    assert network.Link is interface.Link and network.LinkPlan is interface.LinkPlan
    assert network.FixedBudget is budget.FixedBudget and network.InstantLink is interface.InstantLink
