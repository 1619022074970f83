"""MAPPO and IPPO for a fleet on one uplink, on TorchRL's multi-agent modules and ClipPPOLoss.

Both learners share one policy network across the robots (``MultiAgentMLP`` with
``share_params=True``; the fleet's observation carries ``robot_index``, so a shared policy can still
tell the robots apart) that reads each robot's own observation and samples a masked categorical
action (``MaskedCategorical`` over ``("agents", "action_mask")``). They differ in the critic:

* **IPPO** (independent PPO, de Witt et al. 2020): each robot's value from its own observation
  (``centralized=False``);
* **MAPPO** (Yu et al. 2022): each robot's value from every robot's observation
  (``centralized=True``), which execution never needs.

Training: TorchRL's ``Collector`` (:func:`~offbench.algorithms.common.train_collector`) over the batched :class:`~offbench.envs.fleet.env.FleetEnv`, the
root ``done``/``terminated`` expanded to the robots (TorchRL's multi-agent convention for GAE),
rewards scaled by ``reward_scale``, GAE, then ``epochs`` passes of ``minibatches`` minibatches of
the batch's (fleet, step) rows with ``ClipPPOLoss`` keyed on the ``"agents"`` group.

Not registered in the pipeline yet: ``Lidar-Fleet-v0`` and its evaluation are still to come, so this
module trains on a FleetEnv given directly (:func:`train_fleet_ppo`) and scores a policy on a fixed
schedule (:func:`fleet_returns`).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from typing import Any

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import MaskedCategorical, MultiAgentMLP, ProbabilisticActor
from torchrl.objectives import ClipPPOLoss, ValueEstimators

from offbench.algorithms.common import train_collector
from offbench.baselines.fleet import fleet_returns
from offbench.envs.fleet.env import FLEET_GROUP, FleetEnv

__all__ = ["FleetPPOConfig", "fleet_actor_critic", "train_fleet_ppo", "fleet_returns"]

_OBS = (FLEET_GROUP, "observation")
_MASK = (FLEET_GROUP, "action_mask")
_ACTION = (FLEET_GROUP, "action")
_LOGP = (FLEET_GROUP, "action_log_prob")
_VALUE = (FLEET_GROUP, "state_value")
_REWARD = (FLEET_GROUP, "reward")


@dataclass(frozen=True)
class FleetPPOConfig:
    """The settings of one fleet PPO run (MAPPO when ``centralized``, else IPPO).

    ``frames`` counts fleet steps (each is ``robots`` robot decisions).
    """

    centralized: bool = True
    frames: int = 200_000
    rollout: int = 32
    epochs: int = 4
    minibatches: int = 4
    lr: float = 1e-3
    gamma: float = 0.99
    lmbda: float = 0.95
    clip_epsilon: float = 0.2
    entropy_coeff: float = 0.01
    critic_coeff: float = 0.5
    max_grad_norm: float = 0.5
    reward_scale: float = 0.1
    hidden: int = 64
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("frames", "rollout", "epochs", "minibatches", "hidden"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"fleet PPO {name} must be an integer >= 1, got {value!r}")
        for name in ("lr", "clip_epsilon", "reward_scale"):
            if not getattr(self, name) > 0:
                raise ValueError(f"fleet PPO {name} must be > 0, got {getattr(self, name)!r}")
        for name in ("gamma", "lmbda"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"fleet PPO {name} must lie in [0, 1], got {getattr(self, name)!r}")

    @property
    def name(self) -> str:
        return "mappo" if self.centralized else "ippo"


def fleet_actor_critic(env: FleetEnv, config: FleetPPOConfig) -> tuple[ProbabilisticActor, TensorDictModule]:
    """The shared masked policy and the critic (centralised for MAPPO) of ``env``'s robots."""
    width, robots = len(env.observation_names), env.robots

    def mlp(outputs: int, centralized: bool) -> MultiAgentMLP:
        return MultiAgentMLP(
            n_agent_inputs=width, n_agent_outputs=outputs, n_agents=robots, centralized=centralized,
            share_params=True, depth=2, num_cells=config.hidden, activation_class=nn.Tanh,
        )

    logits = TensorDictModule(mlp(4, False), in_keys=[_OBS], out_keys=[(FLEET_GROUP, "logits")])
    actor = ProbabilisticActor(
        logits,
        in_keys={"logits": (FLEET_GROUP, "logits"), "mask": _MASK},
        out_keys=[_ACTION],
        distribution_class=MaskedCategorical,
        return_log_prob=True,
        log_prob_key=_LOGP,
        spec=env.full_action_spec[_ACTION],
    )
    critic = TensorDictModule(mlp(1, config.centralized), in_keys=[_OBS], out_keys=[_VALUE])
    return actor, critic


def train_fleet_ppo(env: FleetEnv, config: FleetPPOConfig) -> tuple[ProbabilisticActor, list[dict[str, Any]]]:
    """Train the fleet's shared policy; returns it and one log row per batch.

    The log rows hold ``frames`` (fleet steps so far), ``robot_steps``, ``mean_reward`` (per robot
    and step, unscaled), ``loss_objective``, ``loss_critic``, ``loss_entropy`` and ``seconds``.
    """
    torch.manual_seed(config.seed)
    env.set_seed(config.seed)
    actor, critic = fleet_actor_critic(env, config)
    loss = ClipPPOLoss(
        actor, critic, clip_epsilon=config.clip_epsilon, entropy_coeff=config.entropy_coeff,
        critic_coeff=config.critic_coeff, normalize_advantage=True,
        normalize_advantage_exclude_dims=(-2,),  # each robot's advantages normalised on their own
    )
    loss.set_keys(reward=_REWARD, action=_ACTION, sample_log_prob=_LOGP, value=_VALUE,
                  done=(FLEET_GROUP, "done"), terminated=(FLEET_GROUP, "terminated"))
    loss.make_value_estimator(ValueEstimators.GAE, gamma=config.gamma, lmbda=config.lmbda)
    optimiser = torch.optim.Adam(loss.parameters(), lr=config.lr)
    batch = env.num_envs * config.rollout
    collector = train_collector(env, actor, batch, config.frames)
    history: list[dict[str, Any]] = []
    frames, start = 0, time.perf_counter()
    for data in collector:
        shape = data.get(("next",) + _REWARD).shape
        for key in ("done", "terminated"):
            data.set(("next", FLEET_GROUP, key), data.get(("next", key)).unsqueeze(-1).expand(shape))
        mean_reward = float(data.get(("next",) + _REWARD).mean())
        data.set(("next",) + _REWARD, data.get(("next",) + _REWARD) * config.reward_scale)
        with torch.no_grad():
            loss.value_estimator(data, params=loss.critic_network_params, target_params=loss.target_critic_network_params)
        flat = data.reshape(-1)
        size = max(1, flat.shape[0] // config.minibatches)
        parts: dict[str, float] = {}
        for _ in range(config.epochs):
            order = torch.randperm(flat.shape[0])
            for i in range(config.minibatches):
                terms = loss(flat[order[i * size:(i + 1) * size]])
                total = terms["loss_objective"] + terms["loss_critic"] + terms["loss_entropy"]
                optimiser.zero_grad()
                total.backward()
                nn.utils.clip_grad_norm_(loss.parameters(), config.max_grad_norm)
                optimiser.step()
                parts = {k: float(terms[k].detach()) for k in ("loss_objective", "loss_critic", "loss_entropy")}
        collector.update_policy_weights_()
        frames += data.numel()
        history.append({"frames": frames, "robot_steps": frames * env.robots, "mean_reward": mean_reward,
                        **parts, "seconds": round(time.perf_counter() - start, 3)})
    collector.shutdown()
    actor.fleet_ppo_config = asdict(config)
    return actor, history
