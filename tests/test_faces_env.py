"""The registered scenarios as envs: specs, splits, user data, the published code's quirk."""

from __future__ import annotations

import pytest
import torch
from torchrl.envs.utils import check_env_specs

import offbench
from offbench.envs.faces_data import FaceDataConfig, generate_face_embeddings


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
