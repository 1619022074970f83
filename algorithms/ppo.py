"""PPO on TorchRL's ClipPPOLoss and GAE: an MLP policy (``ppo``) and an LSTM one (``ppo-lstm``).

Reads top to bottom: make the models from the env's specs, the collector, the advantage module,
the loss and the optimiser, then one loop of collect -> advantage -> epochs of minibatch updates
-> ``collector.update_policy_weights_()`` -> log. Minibatches are whole env sequences
(``[envs, time]`` slices along the env dimension), so LSTM updates see the episodes in order.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torch import nn
from torchrl.envs import RewardSum, TransformedEnv
from torchrl.modules import ValueOperator, set_recurrent_mode
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from ..registry import AlgoEntry, BuildContext
from .a2c_lstm import RecurrentActorCritic
from .common import (
    TrainLog,
    finished_mean_return,
    frames_budget,
    load_algo_config,
    masked_actor,
    mlp,
    recurrent_env,
    save_weights,
    train_collector,
    train_env,
)

__all__ = ["MLPActorCritic", "PPO", "PPO_LSTM", "train_ppo"]


class MLPActorCritic(TensorDictModuleBase):
    """MLP actor (masked categorical) and MLP critic over ``"observation"``; acting runs the actor.

    Args:
        env: the env (models are sized from its specs).
        hidden: widths of the hidden layers.
    """

    def __init__(self, env: Any, hidden: tuple[int, ...] = (128, 128)) -> None:
        super().__init__()
        n_obs = env.observation_spec["observation"].shape[-1]
        self.actor = masked_actor(
            TensorDictModule(mlp(n_obs, hidden, 4), in_keys=["observation"], out_keys=["logits"])
        )
        self.critic = ValueOperator(mlp(n_obs, hidden, 1), in_keys=["observation"])
        self.in_keys = self.actor.in_keys
        self.out_keys = self.actor.out_keys

    def forward(self, tensordict):
        return self.actor(tensordict)

    def collector_policy(self) -> TensorDictModuleBase:
        """The module the collector runs (the actor: an MLP critic keeps no state)."""
        return self.actor


def _build_mlp(ctx: BuildContext) -> MLPActorCritic:
    return MLPActorCritic(ctx.env, tuple(int(h) for h in ctx.config["hidden"]))


def _build_lstm(ctx: BuildContext) -> RecurrentActorCritic:
    return RecurrentActorCritic(ctx.env, int(ctx.config["lstm_hidden"]), int(ctx.config["fc_hidden"]))


def _wrap_lstm(env: Any, policy: RecurrentActorCritic):
    return recurrent_env(env, policy.collector_policy())


def train_ppo(ctx: BuildContext, policy: MLPActorCritic | RecurrentActorCritic, run_dir: Path) -> dict[str, Any]:
    """Train ``policy`` in place on the train split; writes train.csv and policy.pt."""
    cfg = ctx.config
    recurrent = isinstance(policy, RecurrentActorCritic)
    env = train_env(ctx, cfg)
    env = _wrap_lstm(env, policy) if recurrent else TransformedEnv(env)
    env.append_transform(RewardSum())
    num_envs = int(cfg["num_envs"])
    frames_per_batch = num_envs * int(cfg["rollout"])
    total_frames = frames_budget(cfg)
    collector = train_collector(env, policy.collector_policy(), frames_per_batch, total_frames)
    advantage = GAE(
        gamma=cfg["gamma"], lmbda=cfg["lmbda"], value_network=policy.critic, deactivate_vmap=recurrent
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
    log = TrainLog(run_dir, total_frames, progress=ctx.progress)
    generator = torch.Generator().manual_seed(int(ctx.seed))
    minibatch_envs = max(1, num_envs // int(cfg["minibatches"]))
    time_limit = cfg.get("time_limit")
    frames = 0
    try:
        for batch in collector:
            frames += batch.numel()
            mean_return = finished_mean_return(batch)
            batch = batch.exclude("state_value", "critic_embed")
            batch.set(("next", "reward"), batch.get(("next", "reward")) * cfg["reward_scale"])
            with set_recurrent_mode(recurrent):
                for _ in range(int(cfg["epochs"])):
                    # Fresh advantages each epoch: the critic moved during the previous one.
                    with torch.no_grad():
                        advantage(batch)
                    order = torch.randperm(num_envs, generator=generator)
                    for start in range(0, num_envs, minibatch_envs):
                        sub = batch[order[start : start + minibatch_envs]]
                        terms = loss(sub)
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
    save_weights(policy, run_dir, {"algo": "ppo-lstm" if recurrent else "ppo", "config": dict(cfg)})
    return summary


_MLP_DEFAULTS, _MLP_ENV, _MLP_PRESETS = load_algo_config("ppo")
_LSTM_DEFAULTS, _LSTM_ENV, _LSTM_PRESETS = load_algo_config("ppo-lstm")

PPO = AlgoEntry(
    id="ppo",
    description="PPO (clipped) with MLP actor and critic, Adam, GAE",
    build=_build_mlp,
    train=train_ppo,
    defaults=_MLP_DEFAULTS,
    env_defaults=_MLP_ENV,
    presets=_MLP_PRESETS,
)
PPO_LSTM = AlgoEntry(
    id="ppo-lstm",
    description="PPO (clipped) with LSTM(64)-FC(256) actor and critic, whole-sequence minibatches",
    build=_build_lstm,
    train=train_ppo,
    wrap_env=_wrap_lstm,
    defaults=_LSTM_DEFAULTS,
    env_defaults=_LSTM_ENV,
    presets=_LSTM_PRESETS,
)
