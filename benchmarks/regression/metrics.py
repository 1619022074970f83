"""The figures the regression benchmarks report, and the tolerance rule they are judged by.

Each regression benchmark stores one :class:`Measurement` in its pytest-benchmark entry, under
``extra_info["regression"]``, so that pytest-benchmark's own JSON (``--benchmark-json``) carries
everything the compare step needs. The compare step matches measurements to the committed
baseline by :attr:`Measurement.name` and judges each with :class:`Tolerance`.

This module is plain Python (no torch), so the compare step starts in a fraction of a second.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

__all__ = ["DIRECTIONS", "EXTRA_INFO_KEY", "Measurement", "Tolerance", "MetricError"]

#: Which way is better for a metric.
DIRECTIONS = ("higher", "lower")
#: Key of a pytest-benchmark entry's ``extra_info`` that holds its measurement.
EXTRA_INFO_KEY = "regression"


class MetricError(ValueError):
    """A measurement or a baseline entry that cannot be used (the message says which and why)."""


@dataclass(frozen=True)
class Tolerance:
    """How far a metric may move in the bad direction before it counts as a regression.

    Exactly one of the two is set:

    * ``relative`` r (for speed ratios): the metric regresses when it is worse than the baseline
      by more than a factor ``1 + r``: below ``baseline / (1 + r)`` when higher is better, above
      ``baseline * (1 + r)`` when lower is better. A factor rather than a percentage, so that
      "r = 0.5" means "1.5 times slower" whichever way the metric points.
    * ``absolute`` a (for scores, which can be near zero or negative, where a relative tolerance
      means nothing): it regresses when it is worse than the baseline by more than ``a``.

    Attributes:
        relative: the factor's excess over 1 (> 0), or None.
        absolute: the allowed difference (> 0), or None.
    """

    relative: float | None = None
    absolute: float | None = None

    def __post_init__(self) -> None:
        if (self.relative is None) == (self.absolute is None):
            raise MetricError("a tolerance sets exactly one of 'relative' and 'absolute'")
        value = self.relative if self.relative is not None else self.absolute
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
            raise MetricError(f"a tolerance must be a finite number > 0, got {value!r}")

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], where: str) -> Tolerance:
        """Read ``{"relative": r}`` or ``{"absolute": a}``.

        Raises:
            MetricError: naming ``where`` for anything else.
        """
        if not isinstance(data, Mapping) or set(data) - {"relative", "absolute"}:
            raise MetricError(f"{where}: tolerance must be {{'relative': r}} or {{'absolute': a}}, got {data!r}")
        try:
            return cls(relative=data.get("relative"), absolute=data.get("absolute"))
        except MetricError as exc:
            raise MetricError(f"{where}: {exc}") from None

    def to_dict(self) -> dict[str, float]:
        """The JSON form."""
        return {"relative": self.relative} if self.relative is not None else {"absolute": self.absolute}

    def limit(self, baseline: float, direction: str) -> float:
        """The worst value that still passes."""
        higher = direction == "higher"
        if self.relative is not None:
            factor = 1.0 + self.relative
            # For a negative baseline "worse by a factor" flips: keep the limit on the bad side.
            if baseline >= 0:
                return baseline / factor if higher else baseline * factor
            return baseline * factor if higher else baseline / factor
        return baseline - self.absolute if higher else baseline + self.absolute

    def better_limit(self, baseline: float, direction: str) -> float:
        """The value beyond which the metric is better than the baseline by more than the tolerance."""
        return self.limit(baseline, "lower" if direction == "higher" else "higher")

    def describe(self) -> str:
        """Short text for tables: ``x1.50`` (a factor) or ``±0.050``."""
        if self.relative is not None:
            return f"x{1.0 + self.relative:.2f}"
        return f"±{self.absolute:.3f}"


@dataclass(frozen=True)
class Measurement:
    """One figure of one regression benchmark.

    Attributes:
        name: unique name, e.g. ``env_speed[Faces-v0]``; the baseline is keyed on it.
        group: what it belongs to (``env``, ``oracle``, ``cli``, ``quality``): a compare checks
            that every baseline metric of a group it received was measured.
        value: the figure.
        direction: ``"higher"`` or ``"lower"`` is better.
        unit: what the value counts, in words.
        tolerance: the tolerance a new baseline entry starts with (the committed baseline's own
            tolerance wins once there is one).
        reference: version of the reference loop a ratio is taken against (None for figures that
            are not ratios); a baseline measured against another version cannot be compared.
        detail: absolute figures, samples, load average: shown, never judged.
    """

    name: str
    group: str
    value: float
    direction: str
    unit: str
    tolerance: Tolerance
    reference: str | None = None
    detail: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.name or not isinstance(self.name, str):
            raise MetricError("a measurement needs a name")
        if self.direction not in DIRECTIONS:
            raise MetricError(f"{self.name}: direction must be 'higher' or 'lower', got {self.direction!r}")
        value = self.value
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise MetricError(f"{self.name}: the value must be a finite number, got {value!r}")

    def to_dict(self) -> dict[str, Any]:
        """The JSON form stored in ``extra_info``."""
        data = asdict(self)
        data["tolerance"] = self.tolerance.to_dict()
        return data

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Measurement:
        """Read the JSON form.

        Raises:
            MetricError: for a missing or malformed field.
        """
        if not isinstance(data, Mapping):
            raise MetricError(f"a measurement must be an object, got {type(data).__name__}")
        missing = [k for k in ("name", "group", "value", "direction", "unit", "tolerance") if k not in data]
        name = data.get("name", "?")
        if missing:
            raise MetricError(f"measurement {name}: missing {', '.join(missing)}")
        return cls(
            name=str(data["name"]),
            group=str(data["group"]),
            value=data["value"],
            direction=data["direction"],
            unit=str(data["unit"]),
            tolerance=Tolerance.from_dict(data["tolerance"], f"measurement {name}"),
            reference=data.get("reference"),
            detail=dict(data.get("detail") or {}),
        )
