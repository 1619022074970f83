"""Reward model of the offloading MDP: r_t = -alpha * loss(y_t, yhat_t) - beta * cost(a_t).

Two presets: ``paper-code`` (the weights the paper's published code ran: loss weight 10, costs
0/0/1/5; the default) and ``paper-text`` (the weights the paper's text states: alpha 1, beta 7,
costs 0/0/0.4/8; with them one cloud query outweighs any misclassification it could fix). Losses are functions of the
output prediction, its confidence and the label; an empty cache outputs "no prediction", which is
always wrong under the zero-one loss and a uniform guess under cross-entropy.
"""

from __future__ import annotations

import difflib
import math
from dataclasses import asdict, dataclass

import torch

__all__ = ["RewardModel", "REWARD_PRESETS", "LOSSES", "reward_preset", "NO_PREDICTION"]

#: Prediction value of an empty cache.
NO_PREDICTION = -1

_CONF_FLOOR = 1e-6


def zero_one_loss(pred: torch.Tensor, conf: torch.Tensor, label: torch.Tensor, num_classes: int) -> torch.Tensor:
    """1 where the prediction is wrong (or missing), else 0."""
    return (pred != label).to(torch.float32)


def cross_entropy_loss(pred: torch.Tensor, conf: torch.Tensor, label: torch.Tensor, num_classes: int) -> torch.Tensor:
    """-log p(label) with p spread as conf on ``pred`` and (1 - conf) evenly on the other classes.

    A missing prediction is a uniform guess (loss log K). Confidences are floored at 1e-6 so the
    loss stays finite.
    """
    others = max(num_classes - 1, 1)
    p_label = torch.where(pred == label, conf, (1.0 - conf) / others)
    p_label = torch.where(pred == NO_PREDICTION, torch.full_like(conf, 1.0 / num_classes), p_label)
    return -torch.log(p_label.clamp_min(_CONF_FLOOR))


#: Loss functions by name. Every loss maps (pred, conf, label, num_classes) to a float tensor.
LOSSES = {"zero-one": zero_one_loss, "cross-entropy": cross_entropy_loss}


@dataclass(frozen=True)
class RewardModel:
    """Weights and action costs of the reward.

    Attributes:
        alpha: weight of the prediction loss.
        beta: weight of the action cost.
        costs: cost of actions 0 (reuse robot), 1 (reuse cloud), 2 (query robot), 3 (query cloud).
        loss: name of the loss in :data:`LOSSES`.
        preset: name of the preset these values came from ("custom" when overridden).
    """

    alpha: float
    beta: float
    costs: tuple[float, float, float, float]
    loss: str = "zero-one"
    preset: str = "custom"

    def __post_init__(self) -> None:
        if len(self.costs) != 4:
            raise ValueError(f"costs needs one value per action (4), got {len(self.costs)}")
        if any(not math.isfinite(c) or c < 0 for c in self.costs):
            raise ValueError(f"costs must be finite and non-negative, got {self.costs}")
        for name in ("alpha", "beta"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        if self.loss not in LOSSES:
            raise ValueError(f"unknown loss {self.loss!r}; choose one of {sorted(LOSSES)}")
        object.__setattr__(self, "costs", tuple(float(c) for c in self.costs))

    def loss_fn(self):
        """The loss function named by :attr:`loss`."""
        return LOSSES[self.loss]

    def action_penalty(self) -> torch.Tensor:
        """``beta * cost(a)`` for a = 0..3 as a float32 tensor."""
        return self.beta * torch.tensor(self.costs, dtype=torch.float32)

    def to_dict(self) -> dict:
        """Plain-dict form (stored in run.json and traces files)."""
        return asdict(self)


REWARD_PRESETS: dict[str, RewardModel] = {
    "paper-code": RewardModel(alpha=10.0, beta=1.0, costs=(0.0, 0.0, 1.0, 5.0), preset="paper-code"),
    "paper-text": RewardModel(alpha=1.0, beta=7.0, costs=(0.0, 0.0, 0.4, 8.0), preset="paper-text"),
}


def reward_preset(name: str | RewardModel, **overrides) -> RewardModel:
    """The reward model of a preset, with optional field overrides.

    Args:
        name: a preset name (``paper-code`` or ``paper-text``) or a :class:`RewardModel`.
        **overrides: ``alpha``, ``beta``, ``costs`` or ``loss`` to replace.

    Raises:
        ValueError: for an unknown preset, naming the close matches.
    """
    if isinstance(name, RewardModel):
        base = name
    else:
        if name not in REWARD_PRESETS:
            close = difflib.get_close_matches(name, REWARD_PRESETS, n=3, cutoff=0.3)
            hint = f"; did you mean {', '.join(close)}?" if close else ""
            raise ValueError(f"unknown reward preset {name!r}{hint} (known: {', '.join(REWARD_PRESETS)})")
        base = REWARD_PRESETS[name]
    overrides = {k: v for k, v in overrides.items() if v is not None}
    if not overrides:
        return base
    values = {**asdict(base), **overrides}
    if set(overrides) - {"loss"}:
        values["preset"] = "custom"
    return RewardModel(**values)
