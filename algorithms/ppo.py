"""PPO on TorchRL's ClipPPOLoss and GAE: an MLP policy (``ppo``) and an LSTM one (``ppo-lstm``).

Reads top to bottom: make the models from the env's specs, the collector, the advantage module,
the loss and the optimiser, then one loop of collect -> advantage -> epochs of minibatch updates
-> ``collector.update_policy_weights_()`` -> log. Minibatches are whole env sequences
(``[envs, time]`` slices along the env dimension), so LSTM updates see the episodes in order.
Advantages are computed once per batch, before the first epoch, as in the PPO paper.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from torch import nn
from torchrl.envs import RewardSum, TransformedEnv
from torchrl.modules import set_recurrent_mode
from torchrl.objectives import ClipPPOLoss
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
from offbench.algorithms.models import MLPActorCritic, RecurrentActorCritic

__all__ = ["PPO", "PPO_LSTM", "train_ppo"]


def _build_mlp(ctx: BuildContext) -> MLPActorCritic:
    return MLPActorCritic(ctx.env, tuple(int(h) for h in ctx.config["hidden"]))


def _build_lstm(ctx: BuildContext) -> RecurrentActorCritic:
    return RecurrentActorCritic(ctx.env, int(ctx.config["lstm_hidden"]), int(ctx.config["fc_hidden"]))


def _wrap_lstm(env: Any, policy: RecurrentActorCritic):
    return recurrent_env(env, policy.collector_policy())


def train_ppo(ctx: BuildContext, policy: MLPActorCritic | RecurrentActorCritic, run_dir: Path) -> dict[str, Any]:
    """Train ``policy`` in place on the train split; writes train.csv and policy.pt."""
    cfg = ctx.config
    recurrent = policy.recurrent
    num_envs = int(cfg["num_envs"])
    env = train_env(ctx, cfg)
    env = _wrap_lstm(env, policy) if recurrent else TransformedEnv(env)
    env.append_transform(RewardSum())
    total_frames = frames_budget(cfg)
    collector = train_collector(env, policy.training_policy(), num_envs * int(cfg["rollout"]), total_frames)
    # One critic call per row (plus its last next-observation): Faces episodes end by termination.
    advantage = GAE(
        gamma=cfg["gamma"], lmbda=cfg["lmbda"], value_network=policy.critic, deactivate_vmap=recurrent, shifted=True
    )
    loss = ClipPPOLoss(
        actor_network=policy.actor,
        critic_network=policy.critic,
        clip_epsilon=cfg["clip_epsilon"],
        entropy_coeff=cfg["entropy_coeff"],
        critic_coeff=cfg["critic_coeff"],
        normalize_advantage=True,
        loss_critic_type="l2",
    )
    optimizer = torch.optim.Adam(policy.parameters(), lr=cfg["lr"], eps=1e-5)
    log = TrainLog(run_dir, total_frames, time_limit=cfg.get("time_limit"), return_window=num_envs,
                   progress=ctx.progress)
    generator = torch.Generator().manual_seed(int(ctx.seed))
    try:
        for batch in collector:
            log.episodes(batch)
            batch = batch.exclude("critic_embed")
            batch.set(("next", "reward"), batch.get(("next", "reward")) * cfg["reward_scale"])
            with set_recurrent_mode(recurrent):
                with torch.no_grad():
                    advantage(batch)
                for _ in range(int(cfg["epochs"])):
                    for envs in env_minibatches(num_envs, int(cfg["minibatches"]), generator):
                        terms = loss(batch[envs])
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
    save_weights(policy, run_dir, "ppo-lstm" if recurrent else "ppo", cfg)
    return summary


_MLP_DEFAULTS, _MLP_ENV, _MLP_PRESETS = load_algo_config("ppo")
_LSTM_DEFAULTS, _LSTM_ENV, _LSTM_PRESETS = load_algo_config("ppo-lstm")

PPO = AlgoEntry(
    id="ppo",
    description="PPO (clipped) with MLP actor and critic, Adam, GAE",
    build=_build_mlp,
    train=train_ppo,
    load=weights_loader("ppo"),
    splits=("train",),
    defaults=_MLP_DEFAULTS,
    env_defaults=_MLP_ENV,
    presets=_MLP_PRESETS,
    options=learner_options(_MLP_DEFAULTS),
    quick_frames=load_quick_frames("ppo"),
)
PPO_LSTM = AlgoEntry(
    id="ppo-lstm",
    description="PPO (clipped) with LSTM actor and critic, whole-sequence minibatches",
    build=_build_lstm,
    train=train_ppo,
    wrap_env=_wrap_lstm,
    load=weights_loader("ppo-lstm"),
    splits=("train",),
    defaults=_LSTM_DEFAULTS,
    env_defaults=_LSTM_ENV,
    presets=_LSTM_PRESETS,
    options=learner_options(_LSTM_DEFAULTS),
    quick_frames=load_quick_frames("ppo-lstm"),
)
