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
from offbench.evaluation import EvalProtocol, evaluate_policy, play_schedule
from offbench.registry import BuildContext, algo_registry
from toy_links import ConstantDelayLink, RandomLink, ScriptedLink


def _play_sequences(
    env: OffloadEnv, row: int, budget: int, sequences: torch.Tensor, link_key: int = 0
) -> tuple[torch.Tensor, torch.Tensor]:
    """Play action sequences (one per env slot) on the same episode through the real env.

    Returns:
        Each sequence's return and whether every action it took was allowed by the
        ``action_mask`` the env showed at that decision (actions after the episode ends are
        ignored).
    """
    n, length = sequences.shape
    env.set_schedule(torch.full((n,), row), torch.full((n,), budget), link_keys=torch.full((n,), link_key))
    td = env.reset()
    total = torch.zeros(n, dtype=torch.float64)
    alive = torch.ones(n, dtype=torch.bool)
    valid = torch.ones(n, dtype=torch.bool)
    for k in range(length):
        allowed = td["action_mask"].gather(1, sequences[:, k : k + 1]).squeeze(1)
        valid &= allowed | ~alive
        td = env.step(TensorDict({"action": sequences[:, k]}, batch_size=[n]))["next"]
        total += torch.where(alive, td["reward"].squeeze(-1).double(), 0.0)
        alive &= ~td["done"].squeeze(-1)
    assert not alive.any(), "every sequence must finish its episode"
    return total, valid


def _all_sequences(length: int) -> torch.Tensor:
    return torch.tensor(list(itertools.product(range(4), repeat=length)), dtype=torch.int64)


def _solve_row(bank, row: int, budget: int, reward: RewardModel, protocol: str, link=None):
    rows = slice(row, row + 1)
    return solve_oracle(
        bank.label[rows], bank.robot_pred[rows], bank.robot_conf[rows], bank.cloud_pred[rows],
        bank.cloud_conf[rows], torch.tensor([budget]), reward=reward, num_classes=bank.num_classes,
        protocol=protocol, link=link,
    )


LINKS = {
    "delay2": ConstantDelayLink(2),
    "lost": ScriptedLink(delay=1, lost_at=(1, 2), timeout=2),
    "random": RandomLink(low=0, high=2, p_loss=0.25, timeout=2, p_busy=0.3),
}


def _valid_sequence_returns(make_env, row: int, budget: int, link_key: int) -> tuple[torch.Tensor, list[list[int]]]:
    """Every valid action sequence of one episode, found through the real env.

    Breadth first: each prefix is replayed from reset in its own env slot, the ``action_mask`` the
    env then shows says which actions extend it, and a prefix whose episode is done is a complete
    sequence.

    Returns:
        The return of every valid sequence and the sequences.
    """
    prefixes = torch.zeros((1, 0), dtype=torch.int64)
    returns, sequences = [], []
    while prefixes.shape[0]:
        n, depth = prefixes.shape
        env = make_env(n)
        env.set_schedule(torch.full((n,), row), torch.full((n,), budget), link_keys=torch.full((n,), link_key))
        td = env.reset()
        total = torch.zeros(n, dtype=torch.float64)
        done = torch.zeros(n, dtype=torch.bool)
        for k in range(depth):
            td = env.step(TensorDict({"action": prefixes[:, k]}, batch_size=[n]))["next"]
            total += td["reward"].squeeze(-1).double()
            done = td["done"].squeeze(-1)
        returns.append(total[done])
        sequences += prefixes[done].tolist()
        mask = td["action_mask"]
        grown = [
            torch.cat([prefixes[~done & mask[:, a]], torch.full((int((~done & mask[:, a]).sum()), 1), a)], dim=1)
            for a in range(4)
        ]
        prefixes = torch.cat(grown)
    return torch.cat(returns), sequences


@pytest.mark.slow
@pytest.mark.parametrize("protocol,horizon", [("paper", 7), ("staged", 4)])
@pytest.mark.parametrize("reward_name", ["paper-code", "paper-text"])
@pytest.mark.parametrize("link", sorted(LINKS))
def test_dp_with_a_link_matches_brute_force_through_env(protocol, horizon, reward_name, link):
    """Delays, losses and both: the oracle is the best valid sequence through the real env."""
    reward = reward_preset(reward_name)
    bank = synthetic_bank(num_traces=2, horizon=horizon, num_classes=3, seed=5, robot_accuracy=0.5)

    def make_env(n: int) -> OffloadEnv:
        return OffloadEnv(bank, num_envs=n, protocol=protocol, reward=reward, link=LINKS[link], privileged=True)

    probe = make_env(1)
    for row in range(bank.num_traces):
        for key in (3, 4):
            plan = probe.episode_link(torch.tensor([row]), torch.tensor([key]))
            for budget in sorted({1, 2, horizon}):
                returns, sequences = _valid_sequence_returns(make_env, row, budget, key)
                solution = _solve_row(bank, row, budget, reward, protocol, link=plan)
                assert solution.value.item() == pytest.approx(returns.max().item(), abs=1e-4)
                # The plan is one of the valid sequences, and earns the optimum.
                plan_actions = solution.actions[0][solution.actions[0] >= 0].tolist()
                assert plan_actions in sequences
                earned = returns[sequences.index(plan_actions)].item()
                assert earned == pytest.approx(solution.value.item(), abs=1e-4)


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
    sequences = _all_sequences(length)
    env = OffloadEnv(bank, num_envs=sequences.shape[0], protocol=protocol, reward=reward)
    for row in range(bank.num_traces):
        for budget in sorted({0, 1, horizon}):
            returns, valid = _play_sequences(env, row, budget, sequences)
            solution = _solve_row(bank, row, budget, reward, protocol)
            # The optimum over the valid sequences: the action space every policy has.
            assert solution.value.item() == pytest.approx(returns[valid].max().item(), abs=1e-4)
            # The plan itself, replayed in the env, takes only valid actions and earns the optimum.
            plan = solution.actions[0]
            plan = plan[plan >= 0]
            padded = torch.cat([plan, torch.zeros(length - plan.numel(), dtype=torch.int64)])
            replay, replay_valid = _play_sequences(env, row, budget, padded.expand(sequences.shape[0], -1).contiguous())
            assert replay_valid[0] and replay[0].item() == pytest.approx(solution.value.item(), abs=1e-4)


@pytest.mark.parametrize(
    "protocol,horizon,reward_name,budgets",
    [
        ("paper", 5, "paper-code", range(0, 6)),
        ("paper", 5, "paper-text", range(0, 6)),
        ("staged", 2, "paper-code", range(0, 3)),
        ("staged", 2, "paper-text", range(0, 3)),
    ],
)
def test_oracle_never_reuses_an_empty_cache(protocol, horizon, reward_name, budgets):
    """Where reusing the empty cache at t = 0 beats every valid start, the oracle still may not.

    The best over *all* raw sequences (masked actions executed by the conversion rules) is what
    the oracle used to return; it lies strictly above the best valid sequence on some of these
    episodes, and the oracle now equals the best valid one on every episode.
    """
    reward = reward_preset(reward_name)
    bank = synthetic_bank(num_traces=6, horizon=horizon, num_classes=3, seed=11, robot_accuracy=0.4)
    length = horizon * (3 if protocol == "staged" else 1)
    sequences = _all_sequences(length)
    env = OffloadEnv(bank, num_envs=sequences.shape[0], protocol=protocol, reward=reward)
    gaps = []
    for row in range(bank.num_traces):
        for budget in budgets:
            returns, valid = _play_sequences(env, row, budget, sequences)
            best_valid, best_any = returns[valid].max().item(), returns.max().item()
            value = _solve_row(bank, row, budget, reward, protocol).value.item()
            assert value == pytest.approx(best_valid, abs=1e-4)  # the env sums float32 rewards
            gaps.append(best_any - best_valid)
    assert max(gaps) > 0.5, "these episodes must include ones where an invalid start pays"


def test_oracle_plans_on_faces_take_no_masked_action():
    """Faces test traces at budgets 0..5 and under paper-text: every plan step is allowed."""
    for reward, budgets in (("paper-code", range(0, 6)), ("paper-text", (0, 8, 40))):
        for env_id in ("Faces-v0", "Faces-Staged-v0"):
            env = offbench.make_env(env_id, num_envs=20 * len(budgets), reward=reward, num_traces=20)
            rows = torch.arange(20).repeat_interleave(len(budgets))
            budget = torch.tensor(list(budgets)).repeat(20)
            bank = env.bank
            sol = solve_oracle(
                bank.label[rows], bank.robot_pred[rows], bank.robot_conf[rows], bank.cloud_pred[rows],
                bank.cloud_conf[rows], budget, reward=env.reward_model, num_classes=bank.num_classes,
                protocol=env.protocol,
            )
            env.set_schedule(rows, budget)
            td = env.reset()
            total = torch.zeros(rows.numel(), dtype=torch.float64)
            alive = torch.ones(rows.numel(), dtype=torch.bool)
            for k in range(sol.actions.shape[1]):
                action = sol.actions[:, k].clamp(min=0)
                allowed = td["action_mask"].gather(1, action[:, None]).squeeze(1)
                assert (allowed | ~alive).all(), (env_id, reward, k)
                td = env.step(TensorDict({"action": action}, batch_size=env.batch_size))["next"]
                total += torch.where(alive, td["reward"].squeeze(-1).double(), 0.0)
                alive &= ~td["done"].squeeze(-1)
            assert not alive.any()
            assert torch.allclose(total, sol.value, atol=1e-3)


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
    for _trial, part in frame.groupby("trial"):
        assert torch.allclose(torch.tensor(part["return"].to_numpy()), dp.value, atol=1e-3)


def test_oracle_needs_privileged_env_and_others_never_read_it():
    env = offbench.make_env("Faces-v0", num_envs=2)
    with pytest.raises(ValueError, match="privileged"):
        OraclePolicy(env)
    ctx = BuildContext(env_id="Faces-v0", env=env, seed=0, config={}, make_env=lambda **kw: None)
    for entry in algo_registry.entries():
        if entry.privileged or entry.learns or entry.used_splits:
            continue  # tuned and learned policies need ctx.make_env, which this context lacks
        policy = entry.build(ctx)
        keys = [k if isinstance(k, str) else k[0] for k in policy.in_keys]
        assert "privileged" not in keys, entry.id


@pytest.mark.slow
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


@pytest.mark.slow
@pytest.mark.parametrize("protocol", ["paper", "staged"])
def test_no_policy_beats_the_oracle_with_a_delayed_link(protocol):
    """Every heuristic, and random over seeds, on every episode of a congested Faces env."""
    from offbench.baselines.heuristics import (
        AllCloudPolicy,
        AllRobotPolicy,
        BudgetAwarePolicy,
        PercentilePolicy,
        RandomPolicy,
        ThresholdPolicy,
    )

    faces = offbench.make_env("Faces-v0", num_traces=20)
    link = RandomLink(low=1, high=5, p_loss=0.1, timeout=4, p_busy=0.2)
    protocol_ = EvalProtocol(num_traces=20, budget_fracs=(0.1, 0.2, 0.5, 1.0), trials=1)
    rows, _, budgets = protocol_.trial_schedule(faces.horizon)
    env = OffloadEnv(faces.bank, num_envs=rows.numel(), protocol=protocol, link=link, privileged=True)
    oracle = play_schedule(env, OraclePolicy(env), rows, budgets)
    dp = solve_oracle(
        faces.bank.label[rows], faces.bank.robot_pred[rows], faces.bank.robot_conf[rows],
        faces.bank.cloud_pred[rows], faces.bank.cloud_conf[rows], budgets, reward=env.reward_model,
        num_classes=faces.bank.num_classes, protocol=protocol,
        link=env.episode_link(rows, faces.bank.trace_ids[rows]),
    )
    # The oracle as a policy earns the DP's value on every episode, through the collector.
    assert torch.allclose(torch.tensor(oracle["return"].to_numpy()), dp.value, atol=1e-3)
    instant = solve_oracle(
        faces.bank.label[rows], faces.bank.robot_pred[rows], faces.bank.robot_conf[rows],
        faces.bank.cloud_pred[rows], faces.bank.cloud_conf[rows], budgets, reward=env.reward_model,
        num_classes=faces.bank.num_classes, protocol=protocol,
    )
    assert (dp.value <= instant.value + 1e-9).all() and (dp.value < instant.value - 1).any()
    policies = {
        "all-robot": AllRobotPolicy(env),
        "all-cloud": AllCloudPolicy(env),
        "threshold": ThresholdPolicy(env, 0.6),
        "percentile": PercentilePolicy(env, faces.bank.robot_conf),
        "budget-aware": BudgetAwarePolicy(env, 0.25),
        **{f"random-{seed}": RandomPolicy(env, seed=seed) for seed in range(4)},
    }
    for name, policy in policies.items():
        frame = play_schedule(env, policy, rows, budgets)
        gap = torch.tensor(frame["return"].to_numpy()) - dp.value
        assert gap.max().item() <= 1e-3, (name, gap.max().item())
