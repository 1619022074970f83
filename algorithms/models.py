"""The networks of the policy-gradient learners, built from an env's specs.

``a2c-lstm`` and ``ppo-lstm`` share :class:`RecurrentActorCritic` (separate LSTM actor and LSTM
critic, the paper's architecture); ``ppo`` uses :class:`MLPActorCritic`. Every actor is a masked
categorical policy over the four actions, so no policy ever takes a masked action.
"""

from __future__ import annotations

import math
from typing import Any

from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torch import nn
from torchrl.modules import LSTMModule, MaskedCategorical, ProbabilisticActor, ValueOperator

__all__ = [
    "N_ACTIONS",
    "mlp",
    "lstm_trunk",
    "masked_actor",
    "MLPActorCritic",
    "RecurrentActorCritic",
]

#: Actions of every offloading env: reuse robot, reuse cloud, query robot, query cloud.
N_ACTIONS = 4


def observation_size(env: Any) -> int:
    """Width of the env's ``"observation"`` vector, read from its spec."""
    return int(env.observation_spec["observation"].shape[-1])


def mlp(in_features: int, hidden: tuple[int, ...], out_features: int, activation: type[nn.Module] = nn.Tanh,
        head_gain: float = 0.01) -> nn.Sequential:
    """A plain MLP with orthogonal initialisation (the paper's initialiser).

    Args:
        in_features: input width.
        hidden: widths of the hidden layers (may be empty: a linear map).
        out_features: output width.
        activation: the non-linearity after each hidden layer.
        head_gain: gain of the last layer; small for policy logits, so that the untrained policy is
            near uniform, 1 for values.
    """
    layers: list[nn.Module] = []
    width = in_features
    for size in hidden:
        linear = nn.Linear(width, size)
        nn.init.orthogonal_(linear.weight, gain=math.sqrt(2))
        nn.init.zeros_(linear.bias)
        layers += [linear, activation()]
        width = size
    head = nn.Linear(width, out_features)
    nn.init.orthogonal_(head.weight, gain=head_gain)
    nn.init.zeros_(head.bias)
    layers.append(head)
    return nn.Sequential(*layers)


def lstm_trunk(env: Any, hidden_size: int, prefix: str, out_key: str) -> LSTMModule:
    """An LSTM over ``"observation"`` with its own hidden-state keys (``<prefix>_h``, ``<prefix>_c``).

    Actor and critic each get a prefix, so their states never overwrite each other.
    """
    return LSTMModule(
        input_size=observation_size(env),
        hidden_size=hidden_size,
        in_keys=["observation", f"{prefix}_h", f"{prefix}_c"],
        out_keys=[out_key, ("next", f"{prefix}_h"), ("next", f"{prefix}_c")],
    )


def masked_actor(module: TensorDictModuleBase) -> ProbabilisticActor:
    """A categorical policy over ``logits`` that gives masked actions zero probability."""
    return ProbabilisticActor(
        module,
        in_keys={"logits": "logits", "mask": "action_mask"},
        out_keys=["action"],
        distribution_class=MaskedCategorical,
        return_log_prob=True,
    )


class MLPActorCritic(TensorDictModuleBase):
    """MLP actor (masked categorical) and MLP critic over ``"observation"``; acting runs the actor.

    Args:
        env: the env (models are sized from its specs).
        hidden: widths of the hidden layers of each network.
    """

    recurrent = False

    def __init__(self, env: Any, hidden: tuple[int, ...] = (64, 64)) -> None:
        super().__init__()
        n_obs = observation_size(env)
        self.actor = masked_actor(
            TensorDictModule(mlp(n_obs, hidden, N_ACTIONS), in_keys=["observation"], out_keys=["logits"])
        )
        self.critic = ValueOperator(mlp(n_obs, hidden, 1, head_gain=1.0), in_keys=["observation"])
        self.in_keys = self.actor.in_keys
        self.out_keys = self.actor.out_keys

    def forward(self, tensordict):
        return self.actor(tensordict)

    def collector_policy(self) -> TensorDictModuleBase:
        """The module the collector runs: the actor (an MLP critic keeps no state)."""
        return self.actor


class RecurrentActorCritic(TensorDictModuleBase):
    """Separate LSTM actor and LSTM critic (the paper's architecture); acting runs the actor only.

    Each network is LSTM(``lstm_hidden``) -> FC(``fc_hidden``) -> head: 4 masked logits for the
    actor, a linear value for the critic.

    Args:
        env: the env (models are sized from its specs).
        lstm_hidden: LSTM width (64 in the paper).
        fc_hidden: width of the layer after the LSTM (256 in the paper).
    """

    recurrent = True

    def __init__(self, env: Any, lstm_hidden: int = 64, fc_hidden: int = 256) -> None:
        super().__init__()
        self.actor = masked_actor(
            TensorDictSequential(
                lstm_trunk(env, lstm_hidden, "actor", "actor_embed"),
                TensorDictModule(mlp(lstm_hidden, (fc_hidden,), N_ACTIONS), in_keys=["actor_embed"],
                                 out_keys=["logits"]),
            )
        )
        self.critic_trunk = lstm_trunk(env, lstm_hidden, "critic", "critic_embed")
        self.critic = TensorDictSequential(
            self.critic_trunk,
            TensorDictModule(mlp(lstm_hidden, (fc_hidden,), 1, head_gain=1.0), in_keys=["critic_embed"],
                             out_keys=["state_value"]),
        )
        self.in_keys = self.actor.in_keys
        self.out_keys = self.actor.out_keys

    def forward(self, tensordict):
        return self.actor(tensordict)

    def collector_policy(self) -> TensorDictSequential:
        """The actor and the critic's LSTM: the collector records the critic's hidden state at every
        step (a batch can start in the middle of an episode), but its value head is left for the
        learner, which recomputes every value anyway."""
        return TensorDictSequential(self.actor, self.critic_trunk)
