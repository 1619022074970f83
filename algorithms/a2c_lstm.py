"""A2C with LSTM actor and critic: the paper's offloading policy, on TorchRL's A2CLoss and GAE.

The paper's architecture: separate actor and critic, each LSTM(64) -> FC(256) -> head (softmax
over the 4 actions, with masked actions at probability 0; a linear value), RMSprop, gradient-norm
clip 40, gamma 0.99. The ``paper`` preset also takes its learning rates (actor 1e-4, critic 5e-5),
its minibatch of 20 envs and plain n-step returns; the default is tuned to learn in minutes on two
CPU cores (see ``configs/a2c-lstm.toml``). run.json records which one a result used.

Reads top to bottom: make the models from the env's specs, make the collector, the advantage
module, the loss and the optimiser, then one loop of collect -> advantage -> update ->
``collector.update_policy_weights_()`` -> log.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torch import nn
from torchrl.envs import RewardSum
from torchrl.modules import set_recurrent_mode
from torchrl.objectives import A2CLoss
from torchrl.objectives.value import GAE

from ..registry import AlgoEntry, BuildContext
from .common import (
    TrainLog,
    finished_mean_return,
    frames_budget,
    load_algo_config,
    logits_module,
    lstm_trunk,
    masked_actor,
    mlp,
    recurrent_env,
    save_weights,
    train_collector,
    train_env,
)

__all__ = ["RecurrentActorCritic", "A2C_LSTM", "train_a2c"]


class RecurrentActorCritic(TensorDictModuleBase):
    """Separate LSTM actor and LSTM critic; acting runs the actor only.

    Args:
        env: the env (models are sized from its specs).
        lstm_hidden: LSTM width (64 in the paper).
        fc_hidden: width of the layer after the LSTM (256 in the paper).
    """

    def __init__(self, env: Any, lstm_hidden: int = 64, fc_hidden: int = 256) -> None:
        super().__init__()
        self.actor = masked_actor(
            TensorDictSequential(
                lstm_trunk(env, lstm_hidden, "actor", "actor_embed"),
                logits_module("actor_embed", lstm_hidden, (fc_hidden,)),
            )
        )
        self.critic = TensorDictSequential(
            lstm_trunk(env, lstm_hidden, "critic", "critic_embed"),
            TensorDictModule(mlp(lstm_hidden, (fc_hidden,), 1), in_keys=["critic_embed"], out_keys=["state_value"]),
        )
        self.in_keys = self.actor.in_keys
        self.out_keys = self.actor.out_keys

    def forward(self, tensordict):
        return self.actor(tensordict)

    def collector_policy(self) -> TensorDictSequential:
        """Actor and critic together, so the critic's hidden state is recorded while collecting."""
        return TensorDictSequential(self.actor, self.critic)


def build(ctx: BuildContext) -> RecurrentActorCritic:
    """The untrained policy for a cell."""
    return RecurrentActorCritic(ctx.env, int(ctx.config["lstm_hidden"]), int(ctx.config["fc_hidden"]))


def wrap_env(env: Any, policy: RecurrentActorCritic):
    """The env the actor runs in: hidden states of both LSTMs carried between steps."""
    return recurrent_env(env, policy.collector_policy())


def train_a2c(ctx: BuildContext, policy: RecurrentActorCritic, run_dir: Path) -> dict[str, Any]:
    """Train ``policy`` in place on the train split; writes train.csv and policy.pt."""
    cfg = ctx.config
    env = wrap_env(train_env(ctx, cfg), policy).append_transform(RewardSum())
    frames_per_batch = int(cfg["num_envs"]) * int(cfg["rollout"])
    total_frames = frames_budget(cfg)
    collector = train_collector(env, policy.collector_policy(), frames_per_batch, total_frames)
    # An LSTM critic cannot be vmapped over the batch: GAE runs it as a recurrent module.
    advantage = GAE(gamma=cfg["gamma"], lmbda=cfg["lmbda"], value_network=policy.critic, deactivate_vmap=True)
    loss = A2CLoss(
        actor_network=policy.actor,
        critic_network=policy.critic,
        entropy_coeff=cfg["entropy_coeff"],
        critic_coeff=cfg["critic_coeff"],
        loss_critic_type="l2",
        functional=False,
    )
    optimizer = torch.optim.RMSprop(
        [
            {"params": policy.actor.parameters(), "lr": cfg["actor_lr"]},
            {"params": policy.critic.parameters(), "lr": cfg["critic_lr"]},
        ],
        alpha=0.99,
        eps=1e-5,
    )
    log = TrainLog(run_dir, total_frames, progress=ctx.progress)
    time_limit = cfg.get("time_limit")
    frames = 0
    try:
        for batch in collector:
            frames += batch.numel()
            mean_return = finished_mean_return(batch)
            # The critic ran while collecting only to record its hidden states; GAE recomputes values.
            batch = batch.exclude("state_value", "critic_embed")
            # Learn on scaled rewards (returns of hundreds make the critic slow to fit).
            batch.set(("next", "reward"), batch.get(("next", "reward")) * cfg["reward_scale"])
            # Batches stay [envs, time]: the LSTMs run over each env's sequence, reset at is_init.
            with set_recurrent_mode(True):
                with torch.no_grad():
                    advantage(batch)
                terms = loss(batch)
            total = terms["loss_objective"] + terms["loss_critic"] + terms["loss_entropy"]
            optimizer.zero_grad()
            total.backward()
            grad_norm = nn.utils.clip_grad_norm_(policy.parameters(), cfg["max_grad_norm"])
            optimizer.step()
            collector.update_policy_weights_()
            log.log(
                frames,
                mean_return,
                loss_objective=terms["loss_objective"].item(),
                loss_critic=terms["loss_critic"].item(),
                entropy=terms["entropy"].item(),
                grad_norm=float(grad_norm),
            )
            if time_limit is not None and log.elapsed >= float(time_limit):
                break
    finally:
        collector.shutdown()
        summary = log.close()
    save_weights(policy, run_dir, {"algo": "a2c-lstm", "config": dict(cfg)})
    return summary


_DEFAULTS, _ENV_DEFAULTS, _PRESETS = load_algo_config("a2c-lstm")

A2C_LSTM = AlgoEntry(
    id="a2c-lstm",
    description="the paper's A2C: LSTM(64)-FC(256) actor and critic, RMSprop (preset 'paper' or tuned default)",
    build=build,
    train=train_a2c,
    wrap_env=wrap_env,
    defaults=_DEFAULTS,
    env_defaults=_ENV_DEFAULTS,
    presets=_PRESETS,
)
