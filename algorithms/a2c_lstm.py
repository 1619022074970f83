"""A2C with LSTM actor and critic: the paper's offloading policy, on TorchRL's A2CLoss and GAE.

The paper's architecture: separate actor and critic, each LSTM(64) -> FC(256) -> head (softmax
over the 4 actions, with masked actions at probability 0; a linear value), RMSprop, gradient-norm
clip 40, gamma 0.99. The ``paper`` preset takes exactly that, with the paper's learning rates
(actor 1e-4, critic 5e-5), its minibatch of 20 envs and plain n-step returns. The default preset,
``tuned``, keeps the algorithm and changes the sizes so that it learns in a minute on one CPU core:
many envs per batch cut into a few minibatches along the env dimension (one pass, as in TorchRL's
A2C example), GAE, and a narrower FC layer (see ``configs/a2c-lstm.toml``). run.json records which
one a result used.

Reads top to bottom: make the models from the env's specs, make the collector, the advantage
module, the loss and the optimiser, then one loop of collect -> advantage -> minibatch updates ->
``collector.update_policy_weights_()`` -> log.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from torch import nn
from torchrl.envs import RewardSum
from torchrl.modules import set_recurrent_mode
from torchrl.objectives import A2CLoss
from torchrl.objectives.value import GAE

from offbench.contract import AlgoEntry, BuildContext
from offbench.algorithms.common import (
    TrainLog,
    env_minibatches,
    frames_budget,
    learner_options,
    load_algo_config,
    load_quick_frames,
    recurrent_env,
    save_weights,
    train_collector,
    train_env,
    weights_loader,
)
from offbench.algorithms.models import RecurrentActorCritic

__all__ = ["A2C_LSTM", "train_a2c"]


def build(ctx: BuildContext) -> RecurrentActorCritic:
    """The untrained policy for a cell."""
    return RecurrentActorCritic(ctx.env, int(ctx.config["lstm_hidden"]), int(ctx.config["fc_hidden"]))


def wrap_env(env: Any, policy: RecurrentActorCritic):
    """The env the actor runs in: hidden states of both LSTMs carried between steps."""
    return recurrent_env(env, policy.collector_policy())


def standardized(advantage: torch.Tensor) -> torch.Tensor:
    """Advantages with mean 0 and standard deviation 1 over a minibatch."""
    return (advantage - advantage.mean()) / (advantage.std() + 1e-8)


def train_a2c(ctx: BuildContext, policy: RecurrentActorCritic, run_dir: Path) -> dict[str, Any]:
    """Train ``policy`` in place on the train split; writes train.csv and policy.pt."""
    cfg = ctx.config
    num_envs = int(cfg["num_envs"])
    env = wrap_env(train_env(ctx, cfg), policy).append_transform(RewardSum())
    total_frames = frames_budget(cfg)
    collector = train_collector(env, policy.training_policy(), num_envs * int(cfg["rollout"]), total_frames)
    # An LSTM critic cannot be vmapped over the batch. shifted=True evaluates it once over each
    # row plus its last next-observation (every Faces episode ends by termination, so no step needs
    # a separate next value).
    advantage = GAE(
        gamma=cfg["gamma"], lmbda=cfg["lmbda"], value_network=policy.critic, deactivate_vmap=True, shifted=True
    )
    loss = A2CLoss(
        actor_network=policy.actor,
        critic_network=policy.critic,
        entropy_coeff=cfg["entropy_coeff"],
        critic_coeff=cfg["critic_coeff"],
        loss_critic_type="l2",
        functional=False,
    )
    groups = [
        {"params": policy.actor.parameters(), "lr": cfg["actor_lr"]},
        {"params": policy.critic.parameters(), "lr": cfg["critic_lr"]},
    ]
    # The paper's RMSprop; torch's starts its square average at 0, so its first steps are ten
    # times the learning rate, which the tuned preset avoids with Adam's bias correction.
    optimizer = (
        torch.optim.RMSprop(groups, alpha=0.99, eps=1e-5)
        if cfg["optimizer"] == "rmsprop"
        else torch.optim.Adam(groups, eps=1e-5)
    )
    log = TrainLog(run_dir, total_frames, time_limit=cfg.get("time_limit"), return_window=num_envs,
                   progress=ctx.progress)
    generator = torch.Generator().manual_seed(int(ctx.seed))
    try:
        for batch in collector:
            log.episodes(batch)
            # The critic's LSTM ran while collecting only to record its hidden states.
            batch = batch.exclude("critic_embed")
            # Learn on scaled rewards (returns of hundreds make the critic slow to fit).
            batch.set(("next", "reward"), batch.get(("next", "reward")) * cfg["reward_scale"])
            # Batches stay [envs, time]: the LSTMs run over each env's sequence, reset at is_init.
            with set_recurrent_mode(True):
                with torch.no_grad():
                    advantage(batch)
                for envs in env_minibatches(num_envs, int(cfg["minibatches"]), generator):
                    minibatch = batch[envs]
                    if cfg["normalize_advantage"]:
                        minibatch.set("advantage", standardized(minibatch.get("advantage")))
                    terms = loss(minibatch)
                    total = terms["loss_objective"] + terms["loss_critic"] + terms["loss_entropy"]
                    optimizer.zero_grad()
                    total.backward()
                    grad_norm = nn.utils.clip_grad_norm_(policy.parameters(), cfg["max_grad_norm"])
                    optimizer.step()
            collector.update_policy_weights_()
            log.log(
                loss_objective=terms["loss_objective"].item(),
                loss_critic=terms["loss_critic"].item(),
                entropy=terms["entropy"].item(),
                grad_norm=float(grad_norm),
            )
            if log.out_of_time():
                break
    finally:
        collector.shutdown()
        summary = log.close()
    save_weights(policy, run_dir, "a2c-lstm", cfg)
    return summary


_DEFAULTS, _ENV_DEFAULTS, _PRESETS = load_algo_config("a2c-lstm")

A2C_LSTM = AlgoEntry(
    id="a2c-lstm",
    description="the paper's A2C: LSTM actor and critic, RMSprop (preset 'paper': LSTM(64)-FC(256); default 'tuned')",
    build=build,
    train=train_a2c,
    wrap_env=wrap_env,
    load=weights_loader("a2c-lstm"),
    splits=("train",),
    defaults=_DEFAULTS,
    env_defaults=_ENV_DEFAULTS,
    presets=_PRESETS,
    options=learner_options(_DEFAULTS),
    quick_frames=load_quick_frames("a2c-lstm"),
)
