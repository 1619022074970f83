"""Double DQN on TorchRL's DQNLoss, with a target network, a replay buffer and masked epsilon-greedy.

Reads top to bottom: the settings (:class:`DQNConfig`), the Q-network from the env's specs, the
exploration module (epsilon greedy that only ever picks valid actions), the training loop
(:class:`~offbench.algorithms.loop.OffPolicyLoop`: collect, scale rewards, extend the replay
buffer, sync weights, log, save), the loss and its target-network updater, then the update after
each batch: anneal epsilon -> gradient steps -> target update. Masked actions get the lowest
Q-value, so neither acting nor the double-DQN target ever chooses one.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import torch
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torch import nn
from torchrl.data import TensorDictReplayBuffer
from torchrl.envs import RewardSum, TransformedEnv
from torchrl.modules import EGreedyModule, QValueActor
from torchrl.objectives import DQNLoss, SoftUpdate

from offbench.algorithms.common import train_env, weights_loader
from offbench.algorithms.config import LearnerConfig, setting
from offbench.algorithms.loop import Figures, OffPolicyLoop
from offbench.algorithms.models import N_ACTIONS, mlp, observation_size
from offbench.algorithms.spaces import SearchSpace, log_uniform, one_of
from offbench.contract import AlgoEntry, BuildContext

__all__ = ["DQNConfig", "QPolicy", "DQN", "train_dqn"]


@dataclass(frozen=True, kw_only=True)
class DQNConfig(LearnerConfig):
    """The settings of dqn; their values are in ``configs/dqn.toml``."""

    learner: ClassVar[str] = "dqn"
    search_space: ClassVar[SearchSpace] = SearchSpace(
        lr=log_uniform(1e-4, 3e-3),
        target_tau=log_uniform(5e-3, 2e-1),
        eps_frames=one_of(100_000, 200_000, 400_000),
        batch_size=one_of(256, 512, 1024),
    )

    lr: float = setting("learning rate", low=0.0, low_open=True)
    hidden: tuple[int, ...] = setting("hidden layer widths", low=1)
    init_random_frames: int = setting("frames of random actions before learning starts", low=0)
    buffer_size: int = setting("replay buffer capacity", low=1)
    batch_size: int = setting("transitions per gradient step", low=1)
    updates_per_frame: float = setting("gradient steps per collected frame", low=0.0, low_open=True)
    target_tau: float = setting("soft target-network update rate", low=0.0, high=1.0, low_open=True)
    eps_init: float = setting("initial exploration rate", low=0.0, high=1.0)
    eps_end: float = setting("final exploration rate", low=0.0, high=1.0)
    eps_frames: int = setting("frames over which exploration anneals", low=1)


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
    return QPolicy(ctx.env, DQNConfig.of(ctx.config).hidden)


def train_dqn(ctx: BuildContext, policy: QPolicy, run_dir: Path) -> dict[str, Any]:
    """Train ``policy`` in place on the train split; writes train.csv and policy.pt."""
    cfg = DQNConfig.of(ctx.config)
    env = TransformedEnv(train_env(ctx, cfg.num_envs), RewardSum())
    # Epsilon anneals once per batch (EGreedyModule.step costs a loop iteration per frame).
    explore = EGreedyModule(
        env.action_spec_unbatched,
        eps_init=cfg.eps_init,
        eps_end=cfg.eps_end,
        annealing_num_steps=max(1, cfg.eps_frames // cfg.batch_frames),
        action_mask_key="action_mask",
    )
    # Random frames come in whole batches (the collector would round them up anyway).
    init_random_frames = -(-cfg.init_random_frames // cfg.batch_frames) * cfg.batch_frames
    loop = OffPolicyLoop(
        ctx,
        policy,
        run_dir,
        cfg,
        env,
        TensorDictSequential(policy.qnet, explore),
        buffer_size=cfg.buffer_size,
        keys=TRANSITION_KEYS,
        init_random_frames=init_random_frames,
    )
    loss = DQNLoss(policy.qnet, delay_value=True, double_dqn=True, loss_function="smooth_l1",
                   action_space=env.action_spec_unbatched)
    loss.make_value_estimator(gamma=cfg.gamma)
    target = SoftUpdate(loss, tau=cfg.target_tau)
    optimizer = torch.optim.Adam(loss.parameters(), lr=cfg.lr)
    updates_per_batch = max(1, round(cfg.batch_frames * cfg.updates_per_frame))
    value = torch.tensor(0.0)

    def update(buffer: TensorDictReplayBuffer, frames: int) -> Figures:
        nonlocal value
        explore.step()
        if frames >= init_random_frames:
            # The buffer does not change during a batch's updates, so their minibatches are drawn
            # in one call: the same indices as one draw per update, without the per-call cost.
            for minibatch in buffer.sample(cfg.batch_size * updates_per_batch).split(cfg.batch_size):
                terms = loss(minibatch)
                value = terms["loss"]
                optimizer.zero_grad()
                value.backward()
                nn.utils.clip_grad_norm_(loss.parameters(), cfg.max_grad_norm)
                optimizer.step()
            # One soft update per batch: target_tau is the rate per batch of updates.
            target.step()
        return {"loss": value, "epsilon": explore.eps}

    return loop.run(update)


DQN = AlgoEntry(
    id="dqn",
    description="double DQN with a target network, replay buffer and masked epsilon-greedy",
    build=build,
    train=train_dqn,
    load=weights_loader("dqn"),
    splits=("train",),
    frames_per_second=8_500,
    **DQNConfig.entry_fields(),
)
