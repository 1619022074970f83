"""PPO on TorchRL's ClipPPOLoss and GAE: an MLP policy (``ppo``) and an LSTM one (``ppo-lstm``).

Reads top to bottom: the settings (:class:`PPOConfig`, :class:`PPOLSTMConfig`), the models from
the env's specs, the training loop (:class:`~offbench.algorithms.loop.OnPolicyLoop`: collect,
scale rewards, sync weights, log, save), the advantage module, the loss and the optimiser, then
the update of one batch: advantage -> epochs of minibatch updates. Minibatches are whole env sequences
(``[envs, time]`` slices along the env dimension), so LSTM updates see the episodes in order.
Advantages are computed once per batch, before the first epoch, as in the PPO paper.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import torch
from torch import nn
from torchrl.envs import RewardSum, TransformedEnv
from torchrl.modules import set_recurrent_mode
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from offbench.algorithms.common import env_minibatches, recurrent_env, train_env, weights_loader
from offbench.algorithms.config import PolicyGradientConfig, setting
from offbench.algorithms.loop import Figures, OnPolicyLoop
from offbench.algorithms.models import MLPActorCritic, RecurrentActorCritic
from offbench.algorithms.spaces import SearchSpace, log_uniform, one_of
from offbench.contract import AlgoEntry, BuildContext

__all__ = ["ClipPPOConfig", "PPOConfig", "PPOLSTMConfig", "PPO", "PPO_LSTM", "train_ppo"]


@dataclass(frozen=True, kw_only=True)
class ClipPPOConfig(PolicyGradientConfig):
    """What both PPO learners read besides their networks."""

    lr: float = setting("learning rate", low=0.0, low_open=True)
    epochs: int = setting("passes over each batch", low=1)
    clip_epsilon: float = setting("PPO clip range", low=0.0, high=1.0, low_open=True, high_open=True)


@dataclass(frozen=True, kw_only=True)
class PPOConfig(ClipPPOConfig):
    """The settings of ppo (MLP actor and critic); their values are in ``configs/ppo.toml``."""

    learner: ClassVar[str] = "ppo"
    search_space: ClassVar[SearchSpace] = SearchSpace(
        lr=log_uniform(1e-4, 3e-3),
        entropy_coeff=log_uniform(1e-4, 5e-2),
        rollout=one_of(16, 32, 64),
        epochs=one_of(4, 8),
        minibatches=one_of(4, 8),
    )

    hidden: tuple[int, ...] = setting("hidden layer widths", low=1)


@dataclass(frozen=True, kw_only=True)
class PPOLSTMConfig(ClipPPOConfig):
    """The settings of ppo-lstm (LSTM actor and critic); their values are in ``configs/ppo-lstm.toml``."""

    learner: ClassVar[str] = "ppo-lstm"
    search_space: ClassVar[SearchSpace] = SearchSpace(
        lr=log_uniform(1e-4, 3e-3),
        entropy_coeff=log_uniform(1e-4, 5e-2),
        rollout=one_of(8, 16, 32),
        epochs=one_of(1, 2, 4),
        minibatches=one_of(4, 8, 16),
    )

    lstm_hidden: int = setting("LSTM width", low=1)
    fc_hidden: int = setting("width of the layer after the LSTM", low=1)


def _build_mlp(ctx: BuildContext) -> MLPActorCritic:
    return MLPActorCritic(ctx.env, PPOConfig.of(ctx.config).hidden)


def _build_lstm(ctx: BuildContext) -> RecurrentActorCritic:
    cfg = PPOLSTMConfig.of(ctx.config)
    return RecurrentActorCritic(ctx.env, cfg.lstm_hidden, cfg.fc_hidden)


def _wrap_lstm(env: Any, policy: RecurrentActorCritic):
    return recurrent_env(env, policy.collector_policy())


def train_ppo(ctx: BuildContext, policy: MLPActorCritic | RecurrentActorCritic, run_dir: Path) -> dict[str, Any]:
    """Train ``policy`` in place on the train split; writes train.csv and policy.pt."""
    recurrent = policy.recurrent
    cfg = (PPOLSTMConfig if recurrent else PPOConfig).of(ctx.config)
    env = train_env(ctx, cfg.num_envs)
    env = _wrap_lstm(env, policy) if recurrent else TransformedEnv(env)
    env.append_transform(RewardSum())
    loop = OnPolicyLoop(ctx, policy, run_dir, cfg, env, policy.training_policy(), drop_keys=("critic_embed",))
    # One critic call per row (plus its last next-observation): Faces episodes end by termination.
    advantage = GAE(
        gamma=cfg.gamma, lmbda=cfg.lmbda, value_network=policy.critic, deactivate_vmap=recurrent, shifted=True
    )
    loss = ClipPPOLoss(
        actor_network=policy.actor,
        critic_network=policy.critic,
        clip_epsilon=cfg.clip_epsilon,
        entropy_coeff=cfg.entropy_coeff,
        critic_coeff=cfg.critic_coeff,
        normalize_advantage=True,
        loss_critic_type="l2",
    )
    optimizer = torch.optim.Adam(policy.parameters(), lr=cfg.lr, eps=1e-5)
    generator = torch.Generator().manual_seed(ctx.seed)

    def update(batch) -> Figures:
        with set_recurrent_mode(recurrent):
            with torch.no_grad():
                advantage(batch)
            for _ in range(cfg.epochs):
                for envs in env_minibatches(cfg.num_envs, cfg.minibatches, generator):
                    terms = loss(batch[envs])
                    total = terms["loss_objective"] + terms["loss_critic"] + terms["loss_entropy"]
                    optimizer.zero_grad()
                    total.backward()
                    grad_norm = nn.utils.clip_grad_norm_(policy.parameters(), cfg.max_grad_norm)
                    optimizer.step()
        return {
            "loss_objective": terms["loss_objective"],
            "loss_critic": terms["loss_critic"],
            "entropy": terms["entropy"],
            "grad_norm": grad_norm,
        }

    return loop.run(update)


PPO = AlgoEntry(
    id="ppo",
    description="PPO (clipped) with MLP actor and critic, Adam, GAE",
    build=_build_mlp,
    train=train_ppo,
    load=weights_loader("ppo"),
    splits=("train",),
    frames_per_second=10_500,
    **PPOConfig.entry_fields(),
)
PPO_LSTM = AlgoEntry(
    id="ppo-lstm",
    description="PPO (clipped) with LSTM actor and critic, whole-sequence minibatches",
    build=_build_lstm,
    train=train_ppo,
    wrap_env=_wrap_lstm,
    load=weights_loader("ppo-lstm"),
    splits=("train",),
    frames_per_second=21_000,
    **PPOLSTMConfig.entry_fields(),
)
