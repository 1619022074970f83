"""The networks of the policy-gradient learners, built from an env's specs.

``a2c-lstm`` and ``ppo-lstm`` share :class:`RecurrentActorCritic` (separate LSTM actor and LSTM
critic, the paper's architecture); ``ppo`` uses :class:`MLPActorCritic`. Every actor is a masked
categorical policy over the four actions, so no policy ever takes a masked action.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torch import nn
from torchrl.envs.utils import ExplorationType, exploration_type
from torchrl.modules import LSTMModule, MaskedCategorical, ProbabilisticActor, ValueOperator

__all__ = [
    "N_ACTIONS",
    "mlp",
    "lstm_trunk",
    "masked_actor",
    "MLPActorCritic",
    "RecurrentActorCritic",
    "RecurrentCollectorPolicy",
    "SegmentLSTMModule",
    "Tanh",
]

#: Actions of every offloading env: reuse robot, reuse cloud, query robot, query cloud.
N_ACTIONS = 4


def observation_size(env: Any) -> int:
    """Width of the env's ``"observation"`` vector, read from its spec."""
    return int(env.observation_spec["observation"].shape[-1])


class _SigmoidTanh(torch.autograd.Function):
    """tanh(x) = 2 sigmoid(2x) - 1, with tanh's own backward (from the output)."""

    generate_vmap_rule = True

    @staticmethod
    def forward(x):
        return torch.sigmoid(x * 2).mul_(2).sub_(1)

    @staticmethod
    def setup_context(ctx, inputs, output):
        ctx.save_for_backward(output)

    @staticmethod
    def backward(ctx, grad):
        (y,) = ctx.saved_tensors
        return torch.ops.aten.tanh_backward(grad, y)


class Tanh(nn.Module):
    """The hyperbolic tangent, computed as ``2 * sigmoid(2x) - 1``: the same function as
    :class:`torch.nn.Tanh` (to 2e-7), at a third of its cost on the CPU.

    PyTorch's CPU ``tanh`` kernel runs element by element here (about 2.6 ns per float32 on one
    core, whatever ``ATEN_CPU_CAPABILITY`` says) while ``sigmoid`` is vectorised (0.4 ns); on a
    2048 x 64 activation ``torch.tanh`` took 347 us against 110 us for this, forward and backward
    452 us against 216 us. It was the costliest kernel of a ppo update, ahead of the matrix
    products (benchmarks/profile_train.py). The backward is ``tanh_backward`` of the output, as
    for ``torch.tanh``.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return _SigmoidTanh.apply(x)


def mlp(in_features: int, hidden: tuple[int, ...], out_features: int, activation: type[nn.Module] = Tanh,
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


class SegmentLSTMModule(LSTMModule):
    """TorchRL's :class:`~torchrl.modules.LSTMModule` with a faster recurrent mode for batches
    whose rows hold several episodes.

    In recurrent mode (``set_recurrent_mode(True)``: advantages and losses over ``[envs, time]``
    batches) ``LSTMModule`` cuts every row at each ``is_init``, pads the pieces and runs the LSTM
    over a packed batch of them. When episodes end at different steps in different envs (the
    staged protocol, where episode lengths vary), every row is cut somewhere else, and the packed
    LSTM and its backward cost about 2.3 times as much as on a row without a cut. This module runs
    the same single-layer LSTM one time step at a time over all rows at once (``torch.lstm_cell``)
    and restarts a row from its recorded hidden state wherever ``is_init`` is set, which is what
    the pieces start from in ``LSTMModule``. Batches in which no row is cut (every env's episode
    ended at the same step, as on Faces-v0 where all episodes have the same length) go to
    ``LSTMModule``'s own fused path, which is faster there. The outputs agree with ``LSTMModule``'s to float
    rounding (tests/test_algorithms.py); ``("next", <state>)`` holds the true state after every
    step, where ``LSTMModule`` leaves zeros before the last (nothing reads the states of a
    recurrent-mode pass). Step mode (collection, evaluation) is ``LSTMModule``'s own.
    ``LSTMModule(recurrent_backend="scan")`` restarts at ``is_init`` the same way, but in eager
    mode on this CPU it took 0.55 s for 16 rows x 30 steps, against 0.004 s here.
    """

    def forward(self, tensordict):
        lstm = self.lstm
        if not self.recurrent_mode or lstm.num_layers != 1 or lstm.bidirectional or lstm.proj_size or not lstm.bias:
            return super().forward(tensordict)
        shape = tensordict.shape
        if tensordict.ndim == 0:
            raise ValueError("SegmentLSTMModule in recurrent mode needs a batch with a time dimension")
        if tensordict.ndim == 2:
            rows = tensordict
        else:
            rows = tensordict.unsqueeze(0) if tensordict.ndim == 1 else tensordict.reshape(-1, shape[-1])
        x = rows.get(self.in_keys[0])
        batch, steps = x.shape[:2]
        h_in = rows.get(self.in_keys[1], None)
        c_in = rows.get(self.in_keys[2], None)
        if h_in is None or c_in is None:
            h_in = c_in = x.new_zeros(batch, steps, 1, lstm.hidden_size)
        restart = rows.get("is_init").reshape(batch, steps, 1)
        if not bool(restart[:, 1:].any()):
            # No row is cut: LSTMModule runs one fused LSTM over the whole rows, which is faster.
            return super().forward(tensordict)
        weights = (lstm.weight_ih_l0, lstm.weight_hh_l0, lstm.bias_ih_l0, lstm.bias_hh_l0)
        h, c = h_in[:, 0, 0], c_in[:, 0, 0]
        hs, cs = [], []
        for t in range(steps):
            if t:
                h = torch.where(restart[:, t], h_in[:, t, 0], h)
                c = torch.where(restart[:, t], c_in[:, t, 0], c)
            h, c = torch.lstm_cell(x[:, t], (h, c), *weights)
            hs.append(h)
            cs.append(c)
        y = torch.stack(hs, 1)
        rows.set(self.out_keys[0], y)
        rows.set(self.out_keys[1], y.unsqueeze(2))
        rows.set(self.out_keys[2], torch.stack(cs, 1).unsqueeze(2))
        if rows is not tensordict:
            tensordict.update(rows.reshape(shape))
        return tensordict


def lstm_trunk(env: Any, hidden_size: int, prefix: str, out_key: str) -> LSTMModule:
    """An LSTM over ``"observation"`` with its own hidden-state keys (``<prefix>_h``, ``<prefix>_c``).

    Actor and critic each get a prefix, so their states never overwrite each other.
    """
    return SegmentLSTMModule(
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

    def training_policy(self) -> TensorDictModuleBase:
        """What the training collector runs: the actor."""
        return self.actor


class RecurrentActorCritic(TensorDictModuleBase):
    """Separate LSTM actor and LSTM critic (the paper's architecture); acting runs the actor only.

    Each network is LSTM(``lstm_hidden``) -> FC(``fc_hidden``) -> head: 4 masked logits for the
    actor, a linear value for the critic.

    Args:
        env: the env (models are sized from its specs).
        lstm_hidden: LSTM width (64 in the paper).
        fc_hidden: width of the layer after the LSTM (256 in the paper).

    The FC layers keep :class:`torch.nn.Tanh`: :class:`Tanh` made no measurable difference to these
    learners' speed (their time goes to the LSTMs), and it moves their training by float rounding,
    which alone moved quick-budget scores on Faces-Staged-v0 by up to 0.07 (README, "Current results").
    """

    recurrent = True

    def __init__(self, env: Any, lstm_hidden: int = 64, fc_hidden: int = 256) -> None:
        super().__init__()
        self.actor = masked_actor(
            TensorDictSequential(
                lstm_trunk(env, lstm_hidden, "actor", "actor_embed"),
                TensorDictModule(mlp(lstm_hidden, (fc_hidden,), N_ACTIONS, activation=nn.Tanh), in_keys=["actor_embed"],
                                 out_keys=["logits"]),
            )
        )
        self.critic_trunk = lstm_trunk(env, lstm_hidden, "critic", "critic_embed")
        self.critic = TensorDictSequential(
            self.critic_trunk,
            TensorDictModule(mlp(lstm_hidden, (fc_hidden,), 1, head_gain=1.0, activation=nn.Tanh),
                             in_keys=["critic_embed"], out_keys=["state_value"]),
        )
        self.in_keys = self.actor.in_keys
        self.out_keys = self.actor.out_keys

    def forward(self, tensordict):
        return self.actor(tensordict)

    def collector_policy(self) -> TensorDictSequential:
        """The actor and the critic's LSTM: the collector records the critic's hidden state at every
        step (a batch can start in the middle of an episode), but its value head is left for the
        learner, which recomputes every value anyway.

        This is the reference composition of TorchRL modules; training collects with
        :meth:`training_policy`, which computes the same outputs in one forward.
        """
        return TensorDictSequential(self.actor, self.critic_trunk)

    def training_policy(self) -> RecurrentCollectorPolicy:
        """What the training collector runs: :meth:`collector_policy` in one forward (same weights,
        same keys, same random draws)."""
        return RecurrentCollectorPolicy(self)


class RecurrentCollectorPolicy(TensorDictModuleBase):
    """:meth:`RecurrentActorCritic.collector_policy` as one module, for the training collector.

    One step of an LSTM over a batch of envs is a single ``torch.lstm`` call, but through
    ``TensorDictSequential(ProbabilisticActor(LSTMModule, ...), LSTMModule)`` it costs about five
    times that in per-step tensordict work (reshapes, key lookups, checks), which made collection
    most of a training iteration. This module reads the same keys, runs the same ``nn.LSTM`` and
    head modules (shared, not copied: weight updates reach it at once), zeroes the hidden states of
    envs at ``is_init`` as ``LSTMModule`` does, samples the same ``MaskedCategorical`` and writes the
    same keys, so a batch it collects is what the reference modules collect from the same seed
    (tests/test_algorithms.py checks that key by key).

    It only samples (the collector's ``ExplorationType.RANDOM``) one step of a batch of envs;
    under any other exploration type, in recurrent mode or on any other batch shape it runs the
    reference modules.
    """

    def __init__(self, model: RecurrentActorCritic) -> None:
        super().__init__()
        self.reference = model.collector_policy()
        self.actor_trunk = next(m for m in model.actor.modules() if isinstance(m, LSTMModule))
        self.actor_lstm = self.actor_trunk.lstm
        self.actor_head = next(
            m for m in model.actor.modules() if isinstance(m, TensorDictModule) and m.out_keys == ["logits"]
        ).module
        self.critic_lstm = model.critic_trunk.lstm
        self.in_keys = ["observation", "action_mask", "is_init", "actor_h", "actor_c", "critic_h", "critic_c"]
        self.out_keys = [
            "actor_embed",
            ("next", "actor_h"),
            ("next", "actor_c"),
            "logits",
            "action",
            "action_log_prob",
            "critic_embed",
            ("next", "critic_h"),
            ("next", "critic_c"),
        ]

    @staticmethod
    def _step(lstm: nn.LSTM, x: torch.Tensor, h: torch.Tensor, c: torch.Tensor, fresh: torch.Tensor):
        # Hidden states are stored [envs, layers, width]; nn.LSTM takes [layers, envs, width].
        h = torch.where(fresh, torch.zeros_like(h), h).transpose(0, 1).contiguous()
        c = torch.where(fresh, torch.zeros_like(c), c).transpose(0, 1).contiguous()
        y, (h, c) = lstm(x, (h, c))
        return y.squeeze(1), h.transpose(0, 1), c.transpose(0, 1)

    def forward(self, tensordict):
        one_step = tensordict.ndim == 1 and not self.actor_trunk.recurrent_mode
        if exploration_type() is not ExplorationType.RANDOM or not one_step:
            return self.reference(tensordict)
        x = tensordict.get("observation").unsqueeze(1)
        fresh = tensordict.get("is_init").reshape(-1, 1, 1)
        actor_embed, actor_h, actor_c = self._step(
            self.actor_lstm, x, tensordict.get("actor_h"), tensordict.get("actor_c"), fresh
        )
        critic_embed, critic_h, critic_c = self._step(
            self.critic_lstm, x, tensordict.get("critic_h"), tensordict.get("critic_c"), fresh
        )
        logits = self.actor_head(actor_embed)
        dist = MaskedCategorical(logits=logits, mask=tensordict.get("action_mask"))
        action = dist.sample()
        tensordict.set("actor_embed", actor_embed)
        tensordict.set(("next", "actor_h"), actor_h)
        tensordict.set(("next", "actor_c"), actor_c)
        tensordict.set("logits", logits)
        tensordict.set("action", action)
        tensordict.set("action_log_prob", dist.log_prob(action))
        tensordict.set("critic_embed", critic_embed)
        tensordict.set(("next", "critic_h"), critic_h)
        tensordict.set(("next", "critic_c"), critic_c)
        return tensordict
