"""The settings ``offbench tune`` searches: a :class:`SearchSpace` of :class:`Dimension` ranges.

A learner declares its space on its config class (``search_space: ClassVar[SearchSpace] =
SearchSpace(lr=log_uniform(1e-4, 3e-3), epochs=one_of(4, 8))``, beside its settings); a policy
without a config class (a heuristic with a threshold) declares it with
:func:`declare_search_space`. Every name of a space must be one of the policy's options and every
bound or choice a value the option accepts; ``offbench tune`` checks both before any work.
Running a study is :mod:`offbench.tuning`'s job.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from offbench.algorithms.config import config_class

__all__ = [
    "Dimension",
    "SearchSpace",
    "log_uniform",
    "uniform",
    "integers",
    "one_of",
    "declare_search_space",
    "search_space_of",
]


@dataclass(frozen=True)
class Dimension:
    """One setting's range in a search space: numbers between ``low`` and ``high`` (on a log
    scale when ``log``; whole numbers when ``integer``), or one of ``choices``.

    Sampled floats are rounded to ``digits`` significant digits, so that the value a study
    validates is the value it writes into a config file.
    """

    low: float | None = None
    high: float | None = None
    log: bool = False
    integer: bool = False
    choices: tuple[Any, ...] = ()
    digits: int = 3

    def __post_init__(self) -> None:
        if self.choices:
            values = tuple(tuple(c) if isinstance(c, list) else c for c in self.choices)
            if len(set(map(repr, values))) != len(values):
                raise ValueError(f"choices {list(values)} list a value twice")
            object.__setattr__(self, "choices", values)
            return
        if self.low is None or self.high is None:
            raise ValueError("a range needs low and high (or give choices)")
        for name in ("low", "high"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or value != value:
                raise ValueError(f"{name} must be a number, got {value!r}")
            if self.integer and not float(value).is_integer():
                raise ValueError(f"an integer range needs whole bounds, got {name} = {value!r}")
        if not self.low < self.high:
            raise ValueError(f"low ({self.low:g}) must be below high ({self.high:g})")
        if self.log and self.low <= 0:
            raise ValueError(f"a log range needs low > 0, got {self.low:g}")

    @classmethod
    def from_value(cls, value: Any) -> Dimension:
        """A dimension from a TOML value: a list of choices, or a table with ``low``, ``high``
        and optionally ``log`` and ``int`` (``{low = 1e-4, high = 3e-3, log = true}``)."""
        if isinstance(value, list):
            if not value:
                raise ValueError("an empty list of choices")
            return cls(choices=tuple(value))
        if isinstance(value, dict):
            extra = sorted(set(value) - {"low", "high", "log", "int"})
            if extra or not {"low", "high"} <= set(value):
                raise ValueError(f"a range is a table of low, high, log and int, got {sorted(value)}")
            return cls(low=value["low"], high=value["high"], log=bool(value.get("log", False)),
                       integer=bool(value.get("int", False)))
        raise ValueError(f"give a list of choices or a table {{low = ..., high = ...}}, got {value!r}")

    def values_to_check(self) -> tuple[Any, ...]:
        """The values a setting's option must accept for this dimension (its bounds or choices)."""
        if self.choices:
            return self.choices
        if self.integer:
            return (int(self.low), int(self.high))
        return (float(self.low), float(self.high))

    def encode(self, value: Any) -> Any:
        """The parameter an Optuna trial would sample for ``value`` (to enqueue it), or None when
        the value lies outside this dimension."""
        value = tuple(value) if isinstance(value, list) else value
        if self.choices:
            if value not in self.choices:
                return None
            scalar = all(isinstance(c, (bool, int, float, str)) for c in self.choices)
            return value if scalar else repr(list(value)) if isinstance(value, tuple) else repr(value)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not self.low <= value <= self.high:
            return None
        if self.integer:
            return int(value) if float(value).is_integer() else None
        return float(value)

    def suggest(self, trial: Any, name: str) -> Any:
        """A value sampled by an Optuna trial (``trial.suggest_*``)."""
        if self.choices:
            if all(isinstance(c, (bool, int, float, str)) for c in self.choices):
                return trial.suggest_categorical(name, list(self.choices))
            labels = [repr(list(c)) if isinstance(c, tuple) else repr(c) for c in self.choices]
            return self.choices[labels.index(trial.suggest_categorical(name, labels))]
        if self.integer:
            return trial.suggest_int(name, int(self.low), int(self.high), log=self.log)
        value = trial.suggest_float(name, float(self.low), float(self.high), log=self.log)
        return min(max(float(f"{value:.{self.digits}g}"), float(self.low)), float(self.high))

    def to_dict(self) -> dict[str, Any]:
        """Plain-dict form (what a study's fingerprint records)."""
        if self.choices:
            return {"choices": [list(c) if isinstance(c, tuple) else c for c in self.choices]}
        return {"low": self.low, "high": self.high, "log": self.log, "int": self.integer, "digits": self.digits}

    def describe(self) -> str:
        """``log [0.0001, 0.003]``, ``int [1, 12]`` or ``{16, 32, 64}``."""
        if self.choices:
            return "{" + ", ".join(str(list(c)) if isinstance(c, tuple) else str(c) for c in self.choices) + "}"
        scale = ("log int " if self.log else "int ") if self.integer else ("log " if self.log else "")
        return f"{scale}[{self.low:g}, {self.high:g}]"


def log_uniform(low: float, high: float) -> Dimension:
    """Numbers in ``[low, high]``, sampled on a log scale (learning rates, loss weights)."""
    return Dimension(low=low, high=high, log=True)


def uniform(low: float, high: float) -> Dimension:
    """Numbers in ``[low, high]``, sampled on a linear scale (thresholds, fractions)."""
    return Dimension(low=low, high=high)


def integers(low: int, high: int, *, log: bool = False) -> Dimension:
    """Whole numbers in ``[low, high]``."""
    return Dimension(low=low, high=high, log=log, integer=True)


def one_of(*values: Any) -> Dimension:
    """One of the given values (batch shapes, layer widths as lists)."""
    if not values:
        raise ValueError("one_of() needs at least one value")
    return Dimension(choices=values)


class SearchSpace:
    """The settings a study searches: setting name -> :class:`Dimension`.

    ``SearchSpace(lr=log_uniform(1e-4, 3e-3), epochs=one_of(4, 8))``. Combinations the config
    class refuses (``minibatches`` above ``num_envs``, say) are never trained: a study checks
    every sampled config through the class first.
    """

    def __init__(self, **dimensions: Dimension) -> None:
        for name, dim in dimensions.items():
            if not isinstance(dim, Dimension):
                raise TypeError(f"search space {name!r}: a Dimension (log_uniform, uniform, integers, one_of), "
                                f"got {type(dim).__name__}")
        self._dims = dict(dimensions)

    @property
    def dimensions(self) -> dict[str, Dimension]:
        """The dimensions, by setting name."""
        return dict(self._dims)

    def replace(self, **dimensions: Dimension) -> SearchSpace:
        """This space with some dimensions added or replaced."""
        return SearchSpace(**{**self._dims, **dimensions})

    def without(self, *names: str) -> SearchSpace:
        """This space without some settings (those the user fixed)."""
        return SearchSpace(**{k: v for k, v in self._dims.items() if k not in names})

    def to_dict(self) -> dict[str, Any]:
        """Plain-dict form, by name (what a study's fingerprint records)."""
        return {name: dim.to_dict() for name, dim in sorted(self._dims.items())}

    def __len__(self) -> int:
        return len(self._dims)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, SearchSpace) and self.to_dict() == other.to_dict()

    def __repr__(self) -> str:
        return "SearchSpace(" + ", ".join(f"{k}={v.describe()}" for k, v in self._dims.items()) + ")"


#: Search spaces of policies without a config class, by id (``declare_search_space``). The
#: built-in heuristics' are their validation sweeps' ranges (baselines/heuristics.py,
#: baselines/link_policies.py).
_SPACES: dict[str, SearchSpace] = {
    "threshold": SearchSpace(threshold=uniform(0.0, 1.0)),
    "budget-aware": SearchSpace(distance=uniform(0.05, 0.5)),
    "periodic": SearchSpace(period=integers(1, 12)),
    "on-change": SearchSpace(threshold=uniform(0.0, 0.5)),
}


def declare_search_space(policy: str, space: SearchSpace) -> None:
    """Declare the search space of a policy that has no :class:`LearnerConfig` class (a
    heuristic with a setting to tune); a learner declares it on its config class instead."""
    if not isinstance(space, SearchSpace):
        raise TypeError(f"declare_search_space({policy!r}, ...) takes a SearchSpace")
    _SPACES[policy] = space


def search_space_of(policy: str) -> SearchSpace | None:
    """The declared search space of a policy id (its config class's, else a declared one), or None."""
    try:
        space = config_class(policy).search_space
    except KeyError:
        space = None
    return space if space is not None else _SPACES.get(policy)
