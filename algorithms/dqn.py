"""Double DQN on TorchRL's DQNLoss, with a target network, a replay buffer and masked epsilon-greedy.

Reads top to bottom: make the Q-network from the env's specs, the exploration module (epsilon
greedy that only ever picks valid actions), the collector, the replay buffer, the loss and its
target-network updater, then one loop of collect -> extend the buffer -> gradient steps ->
target update -> ``collector.update_policy_weights_()`` -> log. Masked actions get the lowest
Q-value, so neither acting nor the double-DQN target ever chooses one.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torch import nn
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import RandomSampler
from torchrl.envs import RewardSum, TransformedEnv
from torchrl.modules import EGreedyModule, QValueActor
from torchrl.objectives import DQNLoss, SoftUpdate

from offbench.contract import AlgoEntry, BuildContext
from offbench.algorithms.common import (
    TrainLog,
    frames_budget,
    learner_options,
    load_algo_config,
    load_quick_frames,
    save_weights,
    train_collector,
    train_env,
    weights_loader,
)
from offbench.algorithms.models import N_ACTIONS, mlp, observation_size

__all__ = ["QPolicy", "DQN", "train_dqn"]

#: What a transition needs for the double-DQN target; the rest of a batch stays out of the buffer.
TRANSITION_KEYS = (
    "observation",
    "action_mask",
    "action",
    ("next", "observation"),
    ("next", "action_mask"),
    ("next", "reward"),
    ("next", "done"),
    ("next", "terminated"),
)


class QPolicy(TensorDictModuleBase):
    """A masked Q-value actor over ``"observation"``: acts greedily on valid actions.

    Args:
        env: the env (sized from its specs).
        hidden: widths of the hidden layers.
    """

    def __init__(self, env: Any, hidden: tuple[int, ...] = (128, 128)) -> None:
        super().__init__()
        net = mlp(observation_size(env), hidden, N_ACTIONS, activation=nn.ReLU, head_gain=1.0)
        self.qnet = QValueActor(
            net,
            in_keys=["observation"],
            spec=env.action_spec_unbatched,
            action_space="categorical",
            action_mask_key="action_mask",
        )
        self.in_keys = self.qnet.in_keys
        self.out_keys = self.qnet.out_keys

    def forward(self, tensordict):
        return self.qnet(tensordict)


def build(ctx: BuildContext) -> QPolicy:
    """The untrained Q-policy for a cell."""
    return QPolicy(ctx.env, tuple(int(h) for h in ctx.config["hidden"]))


def train_dqn(ctx: BuildContext, policy: QPolicy, run_dir: Path) -> dict[str, Any]:
    """Train ``policy`` in place on the train split; writes train.csv and policy.pt."""
    cfg = ctx.config
    env = TransformedEnv(train_env(ctx, cfg), RewardSum())
    total_frames = frames_budget(cfg)
    frames_per_batch = int(cfg["num_envs"]) * int(cfg["rollout"])
    # Epsilon anneals once per batch (EGreedyModule.step costs a loop iteration per frame).
    explore = EGreedyModule(
        env.action_spec_unbatched,
        eps_init=cfg["eps_init"],
        eps_end=cfg["eps_end"],
        annealing_num_steps=max(1, int(cfg["eps_frames"]) // frames_per_batch),
        action_mask_key="action_mask",
    )
    # Random frames come in whole batches (the collector would round them up anyway).
    init_random_frames = -(-int(cfg["init_random_frames"]) // frames_per_batch) * frames_per_batch
    collector = train_collector(
        env,
        TensorDictSequential(policy.qnet, explore),
        frames_per_batch,
        total_frames,
        init_random_frames=init_random_frames,
    )
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(int(cfg["buffer_size"])), sampler=RandomSampler())
    batch_size = int(cfg["batch_size"])
    loss = DQNLoss(policy.qnet, delay_value=True, double_dqn=True, loss_function="smooth_l1",
                   action_space=env.action_spec_unbatched)
    loss.make_value_estimator(gamma=cfg["gamma"])
    target = SoftUpdate(loss, tau=cfg["target_tau"])
    optimizer = torch.optim.Adam(loss.parameters(), lr=cfg["lr"])
    log = TrainLog(run_dir, total_frames, time_limit=cfg.get("time_limit"), return_window=int(cfg["num_envs"]),
                   progress=ctx.progress)
    updates_per_batch = max(1, round(frames_per_batch * cfg["updates_per_frame"]))
    value = torch.tensor(0.0)
    try:
        for batch in collector:
            frames = log.episodes(batch)
            batch.set(("next", "reward"), batch.get(("next", "reward")) * cfg["reward_scale"])
            buffer.extend(batch.select(*TRANSITION_KEYS).reshape(-1))
            explore.step()
            if frames >= init_random_frames:
                # The buffer does not change during a batch's updates, so their minibatches are drawn
                # in one call: the same indices as one draw per update, without the per-call cost.
                for minibatch in buffer.sample(batch_size * updates_per_batch).split(batch_size):
                    terms = loss(minibatch)
                    value = terms["loss"]
                    optimizer.zero_grad()
                    value.backward()
                    nn.utils.clip_grad_norm_(loss.parameters(), cfg["max_grad_norm"])
                    optimizer.step()
                # One soft update per batch: target_tau is the rate per batch of updates.
                target.step()
            collector.update_policy_weights_()
            log.log(loss=value.item(), epsilon=float(explore.eps))
            if log.out_of_time():
                break
    finally:
        collector.shutdown()
        summary = log.close()
    save_weights(policy, run_dir, "dqn", cfg)
    return summary


_DEFAULTS, _ENV_DEFAULTS, _PRESETS = load_algo_config("dqn")

DQN = AlgoEntry(
    id="dqn",
    description="double DQN with a target network, replay buffer and masked epsilon-greedy",
    build=build,
    train=train_dqn,
    load=weights_loader("dqn"),
    splits=("train",),
    defaults=_DEFAULTS,
    env_defaults=_ENV_DEFAULTS,
    presets=_PRESETS,
    options=learner_options(_DEFAULTS),
    quick_frames=load_quick_frames("dqn"),
)
