"""The Gymnasium adapter: registration, check_env over the registry, the step contract, seeding,
and the batched vector env against the single env and the TorchRL env underneath."""

from __future__ import annotations

import os
import subprocess
import sys
import warnings

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.error import ResetNeeded
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode

import offbench
from offbench.gym import OffloadGymEnv, OffloadVectorEnv, gym_id
from offbench.options import OptionError
from offbench.registry import env_registry

ENV_IDS = env_registry.ids()
#: The smallest bank of every scenario; the dynamics do not depend on the split.
SPLIT = "val"


def masked_random(rng: np.random.Generator, mask: np.ndarray) -> np.ndarray:
    """Uniform over the valid actions of each row of an int8 mask (argmax of masked uniforms)."""
    return (rng.random(mask.shape) * mask).argmax(-1)


def column(env, name: str) -> int:
    """Index of a named observation entry."""
    return env.unwrapped.observation_names.index(name)


# ------------------------------------------------------------------------------ registration
def test_every_registry_env_is_a_gymnasium_env() -> None:
    assert ENV_IDS, "the registry is empty"
    for env_id in ENV_IDS:
        spec = gymnasium.spec(gym_id(env_id))
        assert spec.namespace == "offbench"
        assert spec.kwargs == {"env_id": env_id}
        assert spec.vector_entry_point is not None


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_check_env_passes(env_id: str) -> None:
    env = gymnasium.make(gym_id(env_id))  # default options and split, as a user gets it
    core = env.unwrapped.core
    assert env.observation_space.shape == (len(core.observation_names),)
    assert env.action_space == gymnasium.spaces.Discrete(4)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    # An unbounded observation spec legitimately gives an infinite Box; nothing else may warn.
    problems = [str(w.message) for w in caught if "infinity" not in str(w.message)]
    assert not problems, problems


@pytest.mark.slow
@pytest.mark.subprocess
def test_make_in_a_fresh_interpreter_without_importing_offbench() -> None:
    code = (
        "import sys, gymnasium\n"
        "assert not any(m == 'offbench' or m.startswith('offbench.') for m in sys.modules)\n"
        "env = gymnasium.make('offbench.gym:offbench/Faces-v0', split='val')\n"
        "obs, info = env.reset(seed=0)\n"
        "obs, reward, terminated, truncated, info = env.step(2)\n"
        "envs = gymnasium.make_vec('offbench/Faces-v0', num_envs=3, split='val')\n"
        "obs3, _ = envs.reset(seed=0)\n"
        "print(type(env.unwrapped).__name__, type(envs.unwrapped).__name__, obs3.shape, info['action'])\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=600,
        env={**os.environ, "PYTHONHASHSEED": "0"},
    )
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.split() == ["OffloadGymEnv", "OffloadVectorEnv", "(3,", "12)", "2"]


# --------------------------------------------------------------------------------- options
def test_options_pass_through_gymnasium_make() -> None:
    env = gymnasium.make(gym_id("Faces-v0"), split="val", reward="paper-text")
    core = env.unwrapped.core
    reference = offbench.make_env("Faces-v0", split="val", reward="paper-text")
    assert core.reward_model.to_dict() == reference.reward_model.to_dict()
    assert core.bank.num_traces == reference.bank.num_traces == 100
    _, info = env.reset(seed=0)
    _, reward, *_, info = env.step(3)  # a cloud query: paper-text's cost is beta 7 x 8
    assert info["cloud_query"] and reward == pytest.approx(-core.reward_model.alpha * info["loss"] - 56.0)


@pytest.mark.parametrize(
    "options, words",
    [
        ({"seed": 1}, "reset(seed=...)"),
        ({"num_envs": 4}, "make_vec"),
        ({"privileged": True}, "privileged"),
        ({"split": "holdout"}, "split"),
        ({"rewrad": "paper-text"}, "rewrad"),
        ({"render_mode": "human"}, "render"),
    ],
)
def test_bad_options_fail_early_with_one_line(options: dict, words: str) -> None:
    with pytest.raises(ValueError) as excinfo:
        OffloadGymEnv("Faces-v0", **options)
    message = str(excinfo.value)
    assert words in message and "\n" not in message
    if "seed" in options:
        assert isinstance(excinfo.value, OptionError)


# ---------------------------------------------------------------------------- step contract
@pytest.mark.parametrize("env_id", ENV_IDS)
def test_an_episode_follows_the_contract(env_id: str) -> None:
    env = gymnasium.make(gym_id(env_id), split=SPLIT)
    core = env.unwrapped.core
    alpha, horizon = core.reward_model.alpha, core.horizon
    env.action_space.seed(0)
    for episode in range(3):
        obs, info = env.reset(seed=episode)
        assert set(info) == {"action_mask"} and info["action_mask"].dtype == np.int8
        scored, steps, terminated = 0, 0, False
        while not terminated:
            action = int(env.action_space.sample(mask=info["action_mask"]))
            assert info["action_mask"][action] == 1
            obs, reward, terminated, truncated, info = env.step(action)
            steps += 1
            scored += info["scored"]
            assert obs in env.observation_space and not truncated
            assert "episode" not in info  # the evaluation-schedule index is hidden
            assert info["action"] == action  # a valid action is executed as taken
            assert reward == pytest.approx(-alpha * info["loss"] - info["cost"], abs=1e-5)
            assert terminated == (scored == horizon)
        assert steps >= horizon
    with pytest.raises(ResetNeeded):
        env.unwrapped.step(0)


def test_info_reports_the_executed_action() -> None:
    env = OffloadGymEnv("Faces-v0", split=SPLIT, budget_fracs=(0.1,))  # 8 cloud queries
    _, info = env.reset(seed=0)
    budget_left = column(env, "budget_left")
    queries, obs = 0, None
    for _ in range(env.core.horizon):
        obs, _, terminated, _, info = env.step(3)
        queries += info["cloud_query"]
        if info["action"] == 2:
            break
    # Without budget the cloud query ran as a robot query, and the accounting says so.
    assert info["action"] == 2 and info["robot_query"] and not info["cloud_query"]
    assert obs[budget_left] == 0 and queries == 8 and info["action_mask"][3] == 0


@pytest.mark.parametrize("bad", [4, -1, 1.5, True, "1", np.array([1, 2])])
def test_bad_actions_are_refused(bad) -> None:
    env = OffloadGymEnv("Faces-v0", split=SPLIT)
    with pytest.raises(ResetNeeded):
        env.step(0)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action must be"):
        env.step(bad)
    env.step(np.int64(2))  # NumPy integers are fine


def test_action_masks_method_matches_info() -> None:
    env = OffloadGymEnv("Faces-Staged-v0", split=SPLIT)
    _, info = env.reset(seed=1)
    for action in (2, 3, 0):
        assert np.array_equal(env.action_masks(), info["action_mask"].astype(bool))
        *_, info = env.step(action)


# ---------------------------------------------------------------------------------- seeding
def play(env, seed: int | None, episodes: int, action_seed: int = 0) -> list[np.ndarray]:
    """Observations of ``episodes`` episodes: one seeded reset, then unseeded ones."""
    rng = np.random.default_rng(action_seed)
    seen = []
    for episode in range(episodes):
        obs, info = env.reset(seed=seed if episode == 0 else None)
        seen.append(obs)
        terminated = False
        while not terminated:
            obs, _, terminated, _, info = env.step(int(masked_random(rng, info["action_mask"])))
            seen.append(obs)
    return seen


def test_reset_seed_semantics() -> None:
    env = gymnasium.make(gym_id("Faces-v0"), split=SPLIT)
    first = play(env, seed=11, episodes=3)
    again = play(env, seed=11, episodes=3)  # the same seed replays the same three episodes
    assert len(first) == len(again) and all(np.array_equal(a, b) for a, b in zip(first, again))
    other = play(env, seed=12, episodes=3)
    assert not all(np.array_equal(a, b) for a, b in zip(first, other))
    # A later reset() continues the stream: episode 2 differs from episode 1 ...
    horizon = env.unwrapped.core.horizon
    assert not all(np.array_equal(a, b) for a, b in zip(first[: horizon + 1], first[horizon + 1 :]))
    # ... and a second env with the same seed continues it the same way.
    twin = gymnasium.make(gym_id("Faces-v0"), split=SPLIT)
    assert all(np.array_equal(a, b) for a, b in zip(first, play(twin, seed=11, episodes=3)))


def test_seeded_gym_env_plays_the_torchrl_env_episodes() -> None:
    env = OffloadGymEnv("Faces-Staged-v0", split=SPLIT)
    reference = offbench.make_env("Faces-Staged-v0", seed=5, split=SPLIT)
    obs, info = env.reset(seed=5)
    td = reference.reset()
    rng = np.random.default_rng(1)
    for _ in range(2):  # two episodes: the second comes from the continued generator
        terminated = False
        assert np.array_equal(obs, td["observation"][0].numpy())
        while not terminated:
            action = int(masked_random(rng, info["action_mask"]))
            obs, reward, terminated, _, info = env.step(action)
            td = reference.step(td.set("action", torch.tensor([action])))["next"]
            assert np.array_equal(obs, td["observation"][0].numpy())
            assert reward == td["reward"].item() and terminated == td["terminated"].item()
        obs, info = env.reset()
        td = reference.reset()


def test_unseeded_first_reset_draws_a_seed_that_replays() -> None:
    env = OffloadGymEnv("Faces-v0", split=SPLIT)
    first = play(env, seed=None, episodes=2)
    seed = env.np_random_seed
    assert isinstance(seed, int) and 0 <= seed < 2**63
    replay = play(OffloadGymEnv("Faces-v0", split=SPLIT), seed=seed, episodes=2)
    assert all(np.array_equal(a, b) for a, b in zip(first, replay))


@pytest.mark.parametrize("bad", [-1, 2**64, 1.5, "3"])
def test_bad_seeds_are_refused(bad) -> None:
    with pytest.raises(ValueError, match="seed"):
        OffloadGymEnv("Faces-v0", split=SPLIT).reset(seed=bad)


# ------------------------------------------------------------------------------- vector env
def test_make_vec_builds_one_batched_core() -> None:
    envs = gymnasium.make_vec(gym_id("Faces-v0"), num_envs=16, split=SPLIT)
    assert isinstance(envs.unwrapped, OffloadVectorEnv)
    assert list(envs.unwrapped.core.batch_size) == [16]  # one batched env, not 16 copies
    assert envs.metadata["autoreset_mode"] is AutoresetMode.NEXT_STEP
    single = OffloadGymEnv("Faces-v0", split=SPLIT)
    assert envs.single_observation_space == single.observation_space
    assert envs.single_action_space == single.action_space
    assert envs.action_space == gymnasium.spaces.MultiDiscrete([4] * 16)
    obs, info = envs.reset(seed=0)
    assert obs.shape == (16, *single.observation_space.shape) and obs in envs.observation_space
    assert info["action_mask"].shape == (16, 4) and info["action_mask"].dtype == np.int8


def test_vector_env_plays_the_batched_torchrl_env() -> None:
    """Same seed, same first observations; then the same steps, autoreset included."""
    n = 8
    envs = OffloadVectorEnv("Faces-v0", num_envs=n, split=SPLIT)
    reference = offbench.make_env("Faces-v0", num_envs=n, seed=3, split=SPLIT)
    obs, info = envs.reset(seed=3)
    td = reference.reset()
    assert np.array_equal(obs, td["observation"].numpy())
    rng = np.random.default_rng(0)
    for _ in range(2):
        for _step in range(reference.horizon):  # paper protocol: every sub-env ends after T steps
            actions = masked_random(rng, info["action_mask"])
            obs, rewards, terminated, truncated, info = envs.step(actions)
            td = reference.step(td.set("action", torch.as_tensor(actions)))["next"]
            assert np.array_equal(obs, td["observation"].numpy())
            assert np.array_equal(rewards, td["reward"].squeeze(-1).numpy().astype(np.float64))
            assert np.array_equal(terminated, td["terminated"].squeeze(-1).numpy())
            assert not truncated.any() and info["_loss"].all()
            assert np.array_equal(info["loss"], td["info", "loss"].numpy())
            assert np.array_equal(info["action"], td["info", "action"].numpy())
        assert terminated.all()
        # NextStep: this step only resets; the actions are ignored.
        obs, rewards, terminated, truncated, info = envs.step(np.full(n, 3))
        td = reference.reset()
        assert np.array_equal(obs, td["observation"].numpy())
        assert not rewards.any() and not terminated.any() and not info["_loss"].any()


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_every_sub_env_plays_as_a_single_env(env_id: str) -> None:
    """Slots of the batch do not leak into each other: each replays its episode as one env."""
    n = 6
    envs = OffloadVectorEnv(env_id, num_envs=n, split=SPLIT)
    if not hasattr(envs.core, "set_schedule"):
        pytest.skip(f"{env_id} cannot be given a fixed schedule")
    rows = torch.tensor([0, 5, 17, 42, 63, 99])
    budgets = torch.tensor([0, 8, 16, 40, 56, 80]).clamp(max=envs.core.horizon)
    envs.core.set_schedule(rows, budgets)
    obs, info = envs.reset(seed=0)
    singles = []
    for i in range(n):
        single = OffloadGymEnv(env_id, split=SPLIT)
        single.core.set_schedule(rows[i : i + 1], budgets[i : i + 1])
        single_obs, single_info = single.reset(seed=0)
        assert np.array_equal(obs[i], single_obs)
        singles.append(single)
    rng = np.random.default_rng(2)
    live = np.ones(n, dtype=bool)
    while live.any():
        actions = masked_random(rng, info["action_mask"])
        obs, rewards, terminated, _, info = envs.step(actions)
        for i in np.flatnonzero(live):
            single_obs, reward, done, _, single_info = singles[i].step(int(actions[i]))
            assert np.array_equal(obs[i], single_obs)
            assert rewards[i] == reward and terminated[i] == done
            for key in ("loss", "cost", "action", "scored", "cloud_query", "t"):
                assert info[key][i] == single_info[key], key
            assert np.array_equal(info["action_mask"][i], single_info["action_mask"])
            live[i] = not done


def test_one_sub_env_is_the_single_env() -> None:
    envs = gymnasium.make_vec(gym_id("Faces-Staged-v0"), num_envs=1, split=SPLIT)
    env = gymnasium.make(gym_id("Faces-Staged-v0"), split=SPLIT)
    obs_v, info_v = envs.reset(seed=9)
    obs, info = env.reset(seed=9)
    rng = np.random.default_rng(3)
    for _ in range(3):  # three episodes; the vector env autoresets, the single env is reset
        terminated = False
        while not terminated:
            assert np.array_equal(obs_v[0], obs)
            action = int(masked_random(rng, info["action_mask"]))
            obs_v, rewards, terms, _, info_v = envs.step(np.array([action]))
            obs, reward, terminated, _, info = env.step(action)
            assert rewards[0] == reward and terms[0] == terminated
            assert all(info_v[k][0] == v for k, v in info.items() if k != "action_mask")
        obs_v, *_ = envs.step(np.array([0]))
        obs, info = env.reset()


def test_next_step_autoreset_restarts_ended_sub_envs() -> None:
    n = 16
    envs = OffloadVectorEnv("Faces-Staged-v0", num_envs=n, split=SPLIT)
    obs, info = envs.reset(seed=4)
    frac, left, time_left = (column(envs, k) for k in ("budget_frac", "budget_left", "time_left"))
    rng = np.random.default_rng(4)
    restarted = 0
    for _ in range(4 * envs.core.horizon):
        actions = masked_random(rng, info["action_mask"])
        obs, rewards, terminated, _, info = envs.step(actions)
        if terminated.any():
            ended = terminated.copy()
            assert (obs[ended, time_left] == 0).all()  # the last observation of the episode
            # The reset step: ask the cloud everywhere; the restarted sub-envs ignore it.
            obs, rewards, terminated, _, info = envs.step(np.full(n, 3))
            assert not rewards[ended].any() and not terminated[ended].any()
            assert not info["_loss"][ended].any() and info["_loss"][~ended].all()
            assert (obs[ended, time_left] == 1).all()
            assert np.array_equal(obs[ended, left], obs[ended, frac])  # no budget spent
            restarted += int(ended.sum())
    assert restarted >= n  # staged episodes end at different steps: partial resets happened


def test_same_step_autoreset_matches_torchrl_step_and_maybe_reset() -> None:
    n = 8
    envs = OffloadVectorEnv("Faces-Staged-v0", num_envs=n, autoreset_mode="SameStep", split=SPLIT)
    assert envs.metadata["autoreset_mode"] is AutoresetMode.SAME_STEP
    reference = offbench.make_env("Faces-Staged-v0", num_envs=n, seed=6, split=SPLIT)
    obs, info = envs.reset(seed=6)
    root = reference.reset()
    time_left = column(envs, "time_left")
    rng = np.random.default_rng(6)
    finished = 0
    for _ in range(4 * reference.horizon):
        actions = masked_random(rng, info["action_mask"])
        obs, rewards, terminated, _, info = envs.step(actions)
        out, root = reference.step_and_maybe_reset(root.set("action", torch.as_tensor(actions)))
        assert np.array_equal(obs, root["observation"].numpy())
        assert np.array_equal(rewards, out["next", "reward"].squeeze(-1).numpy().astype(np.float64))
        assert np.array_equal(terminated, out["next", "terminated"].squeeze(-1).numpy())
        if terminated.any():
            assert np.array_equal(info["_final_obs"], terminated)
            for i in np.flatnonzero(terminated):
                assert info["final_obs"][i][time_left] == 0
            final = info["final_info"]
            assert np.array_equal(final["_loss"], terminated)
            assert np.array_equal(final["loss"][terminated], out["next", "info", "loss"].numpy()[terminated])
            assert not info["_loss"][terminated].any() and (obs[terminated, time_left] == 1).all()
            finished += int(terminated.sum())
        else:
            assert "final_obs" not in info and info["_loss"].all()
    assert finished >= n


def test_disabled_autoreset_needs_a_masked_reset() -> None:
    n = 8
    envs = OffloadVectorEnv("Faces-Staged-v0", num_envs=n, autoreset_mode=AutoresetMode.DISABLED, split=SPLIT)
    obs, info = envs.reset(seed=2)
    with pytest.raises(ValueError, match="reset_mask"):
        envs.reset(options={"reset_mask": np.ones(n, dtype=int)})
    time_left = column(envs, "time_left")
    rng = np.random.default_rng(2)
    terminated = np.zeros(n, dtype=bool)
    while not terminated.any():
        obs, _, terminated, _, info = envs.step(masked_random(rng, info["action_mask"]))
    with pytest.raises(ResetNeeded, match="reset_mask"):
        envs.step(masked_random(rng, info["action_mask"]))
    before = obs.copy()
    obs, info = envs.reset(options={"reset_mask": terminated})
    assert (obs[terminated, time_left] == 1).all()
    assert np.array_equal(obs[~terminated], before[~terminated])  # the others keep their episode
    envs.step(masked_random(rng, info["action_mask"]))


def test_vector_seeding() -> None:
    def run(envs, seed):
        rng = np.random.default_rng(0)
        obs, info = envs.reset(seed=seed)
        seen = [obs]
        for _ in range(envs.core.horizon + 5):
            obs, *_, info = envs.step(masked_random(rng, info["action_mask"]))
            seen.append(obs)
        return np.stack(seen)

    envs = OffloadVectorEnv("Faces-v0", num_envs=4, split=SPLIT)
    assert np.array_equal(run(envs, 8), run(envs, 8))
    assert not np.array_equal(run(envs, 8), run(envs, 9))
    with pytest.raises(ValueError, match="one integer seed"):
        envs.reset(seed=[1, 2, 3, 4])
    unseeded = OffloadVectorEnv("Faces-v0", num_envs=4, split=SPLIT)
    first, _ = unseeded.reset()
    replay, _ = OffloadVectorEnv("Faces-v0", num_envs=4, split=SPLIT).reset(seed=unseeded.np_random_seed)
    assert np.array_equal(first, replay)


@pytest.mark.parametrize(
    "bad", [np.zeros(3, dtype=int), np.full(4, 4), np.full(4, -1), np.zeros(4), [[0, 1], [2, 3]]]
)
def test_vector_refuses_bad_actions(bad) -> None:
    envs = OffloadVectorEnv("Faces-v0", num_envs=4, split=SPLIT)
    with pytest.raises(ResetNeeded):
        envs.step(np.zeros(4, dtype=int))
    envs.reset(seed=0)
    with pytest.raises(ValueError, match="actions must"):
        envs.step(bad)


def test_bad_autoreset_mode_names_the_choices() -> None:
    with pytest.raises(ValueError, match="NextStep"):
        OffloadVectorEnv("Faces-v0", num_envs=2, autoreset_mode="sometimes", split=SPLIT)


def test_record_episode_statistics_sees_the_returns() -> None:
    """Gymnasium's own vector wrapper works on top (it relies on the NextStep autoreset)."""
    n = 4
    envs = gymnasium.wrappers.vector.RecordEpisodeStatistics(
        gymnasium.make_vec(gym_id("Faces-v0"), num_envs=n, split=SPLIT)
    )
    _, info = envs.reset(seed=1)
    rng = np.random.default_rng(1)
    returns = np.zeros(n)
    for _ in range(envs.unwrapped.core.horizon):
        _, rewards, terminated, _, info = envs.step(masked_random(rng, info["action_mask"]))
        returns += rewards
    assert terminated.all()
    assert np.allclose(info["episode"]["r"], returns) and (info["episode"]["l"] == 80).all()


def test_sync_vectorization_still_works() -> None:
    """Gymnasium's generic SyncVectorEnv of single envs (N copies) is available too."""
    envs = gymnasium.make_vec(gym_id("Faces-v0"), num_envs=2, vectorization_mode="sync", split=SPLIT)
    obs, info = envs.reset(seed=0)  # SyncVectorEnv seeds sub-env i with seed + i
    single, _ = OffloadGymEnv("Faces-v0", split=SPLIT).reset(seed=1)
    assert np.array_equal(obs[1], single) and info["action_mask"].shape == (2, 4)
