"""A2C with LSTM actor and critic: the paper's offloading policy, on TorchRL's A2CLoss and GAE.

The paper's architecture: separate actor and critic, each LSTM(64) -> FC(256) -> head (softmax
over the 4 actions, with masked actions at probability 0; a linear value), RMSprop, gradient-norm
clip 40, gamma 0.99. The ``paper`` preset takes exactly that, with the paper's learning rates
(actor 1e-4, critic 5e-5), its minibatch of 20 envs and plain n-step returns. The default preset,
``tuned``, keeps the algorithm and changes the sizes so that it learns in a minute on one CPU core:
many envs per batch cut into a few minibatches along the env dimension (one pass, as in TorchRL's
A2C example), GAE, and a narrower FC layer (values in ``configs/a2c-lstm.toml``, reasons and
sweeps in ``docs/algorithms.md``). run.json records which one a result used.

Reads top to bottom: the settings (:class:`A2CLSTMConfig`), the models from the env's specs, the
training loop (:class:`~offbench.algorithms.loop.OnPolicyLoop`: collect, scale rewards, sync
weights, log, save), the advantage module, the loss and the optimiser, then the update of one
batch: advantage -> minibatch updates.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import torch
from torch import nn
from torchrl.envs import RewardSum
from torchrl.modules import set_recurrent_mode
from torchrl.objectives import A2CLoss
from torchrl.objectives.value import GAE

from offbench.algorithms.common import env_minibatches, recurrent_env, train_env, weights_loader
from offbench.algorithms.config import PolicyGradientConfig, setting
from offbench.algorithms.loop import Figures, OnPolicyLoop
from offbench.algorithms.models import RecurrentActorCritic
from offbench.algorithms.spaces import SearchSpace, log_uniform, one_of
from offbench.contract import AlgoEntry, BuildContext

__all__ = ["A2CLSTMConfig", "A2C_LSTM", "train_a2c"]


@dataclass(frozen=True, kw_only=True)
class A2CLSTMConfig(PolicyGradientConfig):
    """The settings of a2c-lstm; their values are in ``configs/a2c-lstm.toml``."""

    learner: ClassVar[str] = "a2c-lstm"
    search_space: ClassVar[SearchSpace] = SearchSpace(
        actor_lr=log_uniform(1e-4, 3e-3),
        critic_lr=log_uniform(1e-4, 3e-3),
        entropy_coeff=log_uniform(1e-3, 1e-1),
        rollout=one_of(16, 32, 64),
        minibatches=one_of(2, 4, 8),
    )

    preset: str = setting("named set of values ('paper': the paper's settings; 'tuned': the defaults)")
    actor_lr: float = setting("actor learning rate", low=0.0, low_open=True)
    critic_lr: float = setting("critic learning rate", low=0.0, low_open=True)
    optimizer: str = setting("the optimiser", choices=("adam", "rmsprop"))
    normalize_advantage: bool = setting("standardise advantages per minibatch")
    lstm_hidden: int = setting("LSTM width", low=1)
    fc_hidden: int = setting("width of the layer after the LSTM", low=1)


def build(ctx: BuildContext) -> RecurrentActorCritic:
    """The untrained policy for a cell."""
    cfg = A2CLSTMConfig.of(ctx.config)
    return RecurrentActorCritic(ctx.env, cfg.lstm_hidden, cfg.fc_hidden)


def wrap_env(env: Any, policy: RecurrentActorCritic):
    """The env the actor runs in: hidden states of both LSTMs carried between steps."""
    return recurrent_env(env, policy.collector_policy())


def standardized(advantage: torch.Tensor) -> torch.Tensor:
    """Advantages with mean 0 and standard deviation 1 over a minibatch."""
    return (advantage - advantage.mean()) / (advantage.std() + 1e-8)


def train_a2c(ctx: BuildContext, policy: RecurrentActorCritic, run_dir: Path) -> dict[str, Any]:
    """Train ``policy`` in place on the train split; writes train.csv and policy.pt."""
    cfg = A2CLSTMConfig.of(ctx.config)
    env = wrap_env(train_env(ctx, cfg.num_envs), policy).append_transform(RewardSum())
    # The critic's LSTM runs while collecting only to record its hidden states.
    loop = OnPolicyLoop(ctx, policy, run_dir, cfg, env, policy.training_policy(), drop_keys=("critic_embed",))
    # An LSTM critic cannot be vmapped over the batch. shifted=True evaluates it once over each
    # row plus its last next-observation (every Faces episode ends by termination, so no step needs
    # a separate next value).
    advantage = GAE(
        gamma=cfg.gamma, lmbda=cfg.lmbda, value_network=policy.critic, deactivate_vmap=True, shifted=True
    )
    loss = A2CLoss(
        actor_network=policy.actor,
        critic_network=policy.critic,
        entropy_coeff=cfg.entropy_coeff,
        critic_coeff=cfg.critic_coeff,
        loss_critic_type="l2",
        functional=False,
    )
    groups = [
        {"params": policy.actor.parameters(), "lr": cfg.actor_lr},
        {"params": policy.critic.parameters(), "lr": cfg.critic_lr},
    ]
    # The paper's RMSprop; torch's starts its square average at 0, so its first steps are ten
    # times the learning rate, which the tuned preset avoids with Adam's bias correction.
    optimizer = (
        torch.optim.RMSprop(groups, alpha=0.99, eps=1e-5)
        if cfg.optimizer == "rmsprop"
        else torch.optim.Adam(groups, eps=1e-5)
    )
    generator = torch.Generator().manual_seed(ctx.seed)

    def update(batch) -> Figures:
        # Batches stay [envs, time]: the LSTMs run over each env's sequence, reset at is_init.
        with set_recurrent_mode(True):
            with torch.no_grad():
                advantage(batch)
            for envs in env_minibatches(cfg.num_envs, cfg.minibatches, generator):
                minibatch = batch[envs]
                if cfg.normalize_advantage:
                    minibatch.set("advantage", standardized(minibatch.get("advantage")))
                terms = loss(minibatch)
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


A2C_LSTM = AlgoEntry(
    id="a2c-lstm",
    description="the paper's A2C: LSTM actor and critic, RMSprop (preset 'paper': LSTM(64)-FC(256); default 'tuned')",
    build=build,
    train=train_a2c,
    wrap_env=wrap_env,
    load=weights_loader("a2c-lstm"),
    splits=("train",),
    frames_per_second=20_000,
    **A2CLSTMConfig.entry_fields(),
)
