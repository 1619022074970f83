"""The oracle against brute force through the real env, and against every other policy."""

from __future__ import annotations

import itertools

import pytest
import torch
from tensordict import TensorDict

import offbench
from offbench.baselines.oracle import OraclePolicy
from offbench.baselines.oracle_dp import solve_oracle
from offbench.envs.offload import OffloadEnv
from offbench.envs.rewards import RewardModel, reward_preset
from offbench.envs.synthetic import synthetic_bank
from offbench.evaluation import EvalProtocol, evaluate_policy
from offbench.registry import BuildContext, algo_registry


def _brute_force_returns(env: OffloadEnv, row: int, budget: int, sequences: torch.Tensor) -> torch.Tensor:
    """Play every action sequence (one per env slot) on the same episode; return each return."""
    n, length = sequences.shape
    env.set_schedule(torch.full((n,), row), torch.full((n,), budget))
    env.reset()
    total = torch.zeros(n, dtype=torch.float64)
    alive = torch.ones(n, dtype=torch.bool)
    for k in range(length):
        out = env.step(TensorDict({"action": sequences[:, k]}, batch_size=[n]))["next"]
        total += torch.where(alive, out["reward"].squeeze(-1).double(), 0.0)
        alive &= ~out["done"].squeeze(-1)
    assert not alive.any(), "every sequence must finish its episode"
    return total


@pytest.mark.parametrize("protocol,horizon", [("paper", 5), ("staged", 2)])
@pytest.mark.parametrize(
    "reward",
    [
        reward_preset("paper-code"),
        reward_preset("paper-text"),
        reward_preset("paper-code", loss="cross-entropy"),
        RewardModel(alpha=3.0, beta=1.0, costs=(0.5, 0.2, 1.0, 2.0)),
    ],
    ids=["code", "text", "code-ce", "custom"],
)
def test_dp_matches_brute_force_through_env(protocol, horizon, reward):
    bank = synthetic_bank(num_traces=3, horizon=horizon, num_classes=3, seed=7, robot_accuracy=0.5)
    length = horizon * (3 if protocol == "staged" else 1)
    sequences = torch.tensor(list(itertools.product(range(4), repeat=length)), dtype=torch.int64)
    env = OffloadEnv(bank, num_envs=sequences.shape[0], protocol=protocol, reward=reward)
    for row in range(bank.num_traces):
        for budget in sorted({0, 1, horizon}):
            returns = _brute_force_returns(env, row, budget, sequences)
            solution = solve_oracle(
                bank.label[row : row + 1], bank.robot_pred[row : row + 1], bank.robot_conf[row : row + 1],
                bank.cloud_pred[row : row + 1], bank.cloud_conf[row : row + 1], torch.tensor([budget]),
                reward=reward, num_classes=bank.num_classes, protocol=protocol,
            )
            assert solution.value.item() == pytest.approx(returns.max().item(), abs=1e-4)
            # The plan itself, replayed in the env, earns the optimum.
            plan = solution.actions[0]
            plan = plan[plan >= 0]
            padded = torch.cat([plan, torch.zeros(length - plan.numel(), dtype=torch.int64)])
            replay = _brute_force_returns(env, row, budget, padded.expand(sequences.shape[0], -1).contiguous())
            assert replay[0].item() == pytest.approx(solution.value.item(), abs=1e-4)


@pytest.mark.parametrize("protocol", ["paper", "staged"])
def test_oracle_policy_through_collector_earns_dp_value(protocol):
    bank = synthetic_bank(num_traces=6, horizon=10, num_classes=4, seed=3)
    protocol_ = EvalProtocol(num_traces=6, budget_fracs=(0.1, 0.5, 1.0), trials=2)
    env = OffloadEnv(bank, num_envs=protocol_.episodes_per_trial, protocol=protocol, privileged=True)
    frame = evaluate_policy(env, OraclePolicy(env), protocol_)
    rows, _, budgets = protocol_.trial_schedule(env.horizon)
    dp = solve_oracle(
        bank.label[rows], bank.robot_pred[rows], bank.robot_conf[rows], bank.cloud_pred[rows],
        bank.cloud_conf[rows], budgets, reward=env.reward_model, num_classes=4, protocol=protocol,
    )
    for trial, part in frame.groupby("trial"):
        assert torch.allclose(torch.tensor(part["return"].to_numpy()), dp.value, atol=1e-3)


def test_oracle_needs_privileged_env_and_others_never_read_it():
    env = offbench.make_env("Faces-v0", num_envs=2)
    with pytest.raises(ValueError, match="privileged"):
        OraclePolicy(env)
    ctx = BuildContext(env_id="Faces-v0", env=env, seed=0, config={}, make_env=lambda **kw: None)
    for entry in algo_registry.entries():
        if entry.privileged or entry.learns or entry.id in ("threshold", "percentile", "budget-aware"):
            continue
        policy = entry.build(ctx)
        keys = [k if isinstance(k, str) else k[0] for k in policy.in_keys]
        assert "privileged" not in keys, entry.id


@pytest.mark.parametrize("env_id", ["Faces-v0", "Faces-Staged-v0"])
def test_no_policy_beats_the_oracle_on_any_episode(env_id):
    from offbench.pipeline import Cell, run_cell
    from offbench.results import load_episodes

    protocol = EvalProtocol(num_traces=20, trials=2)
    import tempfile

    with tempfile.TemporaryDirectory() as out:
        for entry in algo_registry.entries():
            if entry.learns:
                continue  # learned policies are checked by their own tests
            outcome = run_cell(Cell(env_id, entry.id, seed=1, protocol=protocol), out)
            assert outcome.status == "ok", outcome.error
        episodes, failed = load_episodes(out)
    assert not failed
    key = ["trace_id", "budget_frac", "trial"]
    oracle = episodes[episodes.algo == "oracle"].set_index(key)["return"]
    others = episodes[episodes.algo != "oracle"].join(oracle.rename("oracle"), on=key)
    assert others["oracle"].notna().all()
    worst = (others["return"] - others["oracle"]).max()
    assert worst <= 1e-3, others.loc[(others["return"] - others["oracle"]).idxmax()]
    assert set(others.algo) == {e.id for e in algo_registry.entries() if not e.learns} - {"oracle"}
