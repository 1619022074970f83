"""The registered scenarios as envs: specs, splits, user data, the published code's quirk."""

from __future__ import annotations

import dataclasses
import inspect
import warnings

import pytest
import torch
from torchrl.envs.utils import check_env_specs

import offbench
from offbench.envs.faces import (
    FACES_OPTIONS,
    FACES_STAGED_V0,
    FACES_V0,
    FaceDataConfig,
    FacesConfig,
    generate_face_embeddings,
    make_faces,
)
from offbench.envs.traces import TraceFileError
from offbench.options import OptionError, validate_options

# Set by offbench for every env (num_envs, seed, split, privileged), never options.
_NOT_OPTIONS = {"num_envs", "seed", "split", "privileged"}


@pytest.mark.parametrize("env_id", offbench.list_envs())
@pytest.mark.parametrize("privileged", [False, True])
def test_check_env_specs_for_every_registered_env(env_id, privileged):
    env = offbench.make_env(env_id, num_envs=4, seed=1, privileged=privileged)
    check_env_specs(env)


def test_splits_are_disjoint_and_documented():
    test = offbench.make_env("Faces-v0", split="test").bank
    val = offbench.make_env("Faces-v0", split="val").bank
    train = offbench.make_env("Faces-v0", split="train").bank
    assert (test.num_traces, val.num_traces, train.num_traces) == (100, 100, 2000)
    assert test.provenance["image_split"] == "test" and train.provenance["image_split"] == "train"
    assert val.provenance["image_split"] == "train" and val.provenance["split"] == "val"
    # Test faces are different images: no test embedding appears in the training bank.
    test_rows = {tuple(v) for v in test.embedding[:5].reshape(-1, test.embedding.shape[-1]).tolist()}
    train_rows = {tuple(v) for v in train.embedding[:200].reshape(-1, train.embedding.shape[-1]).tolist()}
    assert not test_rows & train_rows
    assert not torch.equal(val.label[:10], train.label[:10])


def test_staged_env_and_reward_presets():
    env = offbench.make_env("Faces-Staged-v0", reward="paper-text")
    assert env.protocol == "staged" and env.reward_model.preset == "paper-text"
    assert "robot_queried" in env.observation_names
    quirk = offbench.make_env("Faces-Staged-v0", initial_cloud_label=True, num_envs=3)
    assert quirk.reset()["action_mask"][:, 1].all()


def test_user_embeddings_file(tmp_path):
    data = generate_face_embeddings(FaceDataConfig(seed=3))
    path = data.to_parquet(tmp_path / "my_faces.parquet")
    env = offbench.make_env("Faces-v0", embeddings=str(path), num_envs=2)
    assert env.bank.provenance["data"]["kind"] != "synthetic"
    check_env_specs(env)
    with pytest.raises(ValueError, match="embeddings"):
        offbench.make_env("Faces-v0", embeddings=str(tmp_path / "missing.parquet"))


# ------------------------------------------------------------------------------------- options
def test_every_field_of_the_config_is_declared_and_nothing_else():
    fields = {f.name for f in dataclasses.fields(FacesConfig)}
    assert set(FACES_OPTIONS) == fields
    for entry in (FACES_V0, FACES_STAGED_V0):
        # What the registered maker takes is exactly what is declared.
        taken = set(inspect.signature(entry.make).parameters) - _NOT_OPTIONS
        assert set(entry.options) == taken == fields, entry.id
    # The defaults the streams are generated with are the config's (written once).
    assert FacesConfig().horizon == 80 and FacesConfig().segment_mean == 7.0
    assert FacesConfig().p_seen == 0.6 and FacesConfig().refresh_every == 3


def test_declared_defaults_are_the_config_defaults():
    defaults = FacesConfig()
    for name, option in FACES_OPTIONS.items():
        assert option.default == getattr(defaults, name), name
        assert option.doc and "\n" not in option.doc, name
        # Every default is itself a valid value of its declaration.
        option.check(name, option.default)


def test_make_faces_is_the_registered_maker_with_a_protocol():
    direct = make_faces(protocol="staged", num_traces=3, seed=2)
    registered = offbench.make_env("Faces-Staged-v0", num_traces=3, seed=2)
    assert direct.env_id == "Faces-Staged-v0" and direct.protocol == "staged"
    assert direct.bank.digest() == registered.bank.digest()
    with pytest.raises(OptionError, match="Faces-v0: option 'horizon'"):
        make_faces(horizon=0)


@pytest.mark.parametrize(
    ("name", "value", "match"),
    [
        ("reward", "paper", "must be one of paper-code, paper-text"),
        ("loss", "l2", "must be one of zero-one, cross-entropy"),
        ("alpha", -1.0, ">= 0"),
        ("beta", float("nan"), "finite"),
        ("costs", [0.0, 0.0, 1.0], "exactly 4 values"),
        ("costs", [0.0, 0.0, -1.0, 5.0], ">= 0"),
        ("budget_fracs", [0.0, 0.5], r"\(0, 1\]"),
        ("budget_fracs", [0.5, 1.5], r"\(0, 1\]"),
        ("budget_fracs", [0.5, 0.5], "twice"),
        ("num_traces", 0, ">= 1"),
        ("horizon", 2.5, "integer"),
        ("segment_mean", -1.0, ">= 0"),
        ("p_seen", 1.5, r"\[0, 1\]"),
        ("refresh_every", 0, ">= 1"),
        ("cloud", "human", "ground-truth, svm-all"),
        ("data_seed", -1, ">= 0"),
        ("embeddings", "faces_{split}.parquet", "one embeddings file holds every split"),
        ("embeddings", "faces_{name}.parquet", "placeholder {name}"),
        ("traces", "traces_{splt}.parquet", "placeholder {splt}"),
        ("traces", "traces_{split.__class__}.parquet", "placeholder"),
        ("initial_cloud_label", 1, "true or false"),
    ],
)
def test_bad_option_values_are_refused_in_one_line(name, value, match):
    with pytest.raises(OptionError, match=match) as info:
        validate_options(FACES_OPTIONS, {name: value}, "Faces-v0")
    assert "\n" not in str(info.value) and str(info.value).startswith("Faces-v0")


def test_values_at_the_edges_of_the_declarations_build_envs(tmp_path):
    # The declared ranges are not wider than what make_faces accepts.
    edges = {
        "reward": "paper-text", "loss": "cross-entropy", "alpha": 0, "beta": 0.0,
        "costs": [0, 0, 0, 0], "budget_fracs": [1.0], "num_traces": 1, "horizon": 1,
        "segment_mean": 0.0, "p_seen": 1.0, "refresh_every": 1, "cloud": "svm-all", "data_seed": 0,
        "initial_cloud_label": True,
    }
    options = validate_options(FACES_OPTIONS, edges, "Faces-Staged-v0")
    env = offbench.make_env("Faces-Staged-v0", num_envs=2, privileged=True, **options)
    assert env.bank.num_traces == 1 and env.bank.horizon == 1
    check_env_specs(env)
    p_seen_zero = validate_options(FACES_OPTIONS, {"p_seen": 0.0, "num_traces": 2}, "Faces-v0")
    assert not offbench.make_env("Faces-v0", **p_seen_zero).bank.label.lt(10).any()
    accepted = validate_options(FACES_OPTIONS, {"traces": "t_{split}.parquet"}, "Faces-v0")
    assert accepted == {"traces": "t_{split}.parquet"}


# ------------------------------------------------------------------------------ traces files
def test_traces_option_replays_one_file_per_split(tmp_path):
    for split in ("val", "test"):
        bank = offbench.make_env("Faces-v0", split=split, num_traces=3).bank
        bank.to_parquet(tmp_path / f"faces_{split}.parquet")
    pattern = str(tmp_path / "faces_{split}.parquet")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for split in ("val", "test"):
            replayed = offbench.make_env("Faces-Staged-v0", split=split, traces=pattern).bank
            assert replayed.digest() == offbench.make_env("Faces-v0", split=split, num_traces=3).bank.digest()
    with pytest.warns(UserWarning, match="replays the same traces as the test split"):
        offbench.make_env("Faces-v0", split="val", traces=str(tmp_path / "faces_test.parquet"))
    with pytest.raises(ValueError, match="placeholder {spilt}"):
        offbench.make_env("Faces-v0", traces=str(tmp_path / "faces_{spilt}.parquet"))
    with pytest.raises(TraceFileError, match="not found"):
        offbench.make_env("Faces-v0", split="train", traces=pattern)
