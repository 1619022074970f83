"""Typed options: every env, algorithm, grid and CLI option is checked against a declaration.

An :class:`Option` says what a value may be: its kind (``bool``, ``int``, ``float``, ``str``,
``path``, a list of those, or ``table``), its range, its choices and whether ``None`` is allowed.
:func:`validate_options` checks a whole set of user values against a schema before any work
starts and raises :class:`OptionError` with one line that names the option and the problem:

* booleans are ``true`` or ``false`` (the text ``"no"`` is not a boolean);
* integers are not booleans, ``10.7`` is not an integer, and an integer beyond 64 bits (signed,
  as TOML's) is refused naming the option, unless the option's own range goes further (every
  integer option ends up in a tensor, a seed or a count of 64 bits at most);
* floats are finite unless the option says otherwise (``nan`` and ``inf`` are refused);
* strings and paths are not empty;
* an unknown option is refused with the close matches and the list of known ones.

Scenarios declare their options in ``EnvEntry.options`` and algorithms in ``AlgoEntry.options``
(or let offbench infer them from ``AlgoEntry.defaults``, see :func:`infer_options`).
"""

from __future__ import annotations

import difflib
import math
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

__all__ = [
    "Option",
    "OptionError",
    "DeprecatedSpellingWarning",
    "KINDS",
    "validate_options",
    "infer_options",
    "check_value",
]

#: The kinds of value an option can hold. ``list[...]`` kinds hold a list (or tuple) of that kind.
KINDS = (
    "bool",
    "int",
    "float",
    "str",
    "path",
    "table",
    "any",
    "list[int]",
    "list[float]",
    "list[str]",
)


#: Which old-spelling notes this process has shown (the ``registry`` of ``warnings.warn_explicit``).
_SPELLING_NOTES: dict[Any, Any] = {}


class OptionError(ValueError):
    """An option value that does not fit its declaration (the message names both)."""


class DeprecatedSpellingWarning(FutureWarning):
    """An option value given in an old spelling that still works (the message names the new one).

    A ``FutureWarning``, not a ``DeprecationWarning``, so that the command line shows it: the
    spellings are part of the published interface that users type.
    """


@dataclass(frozen=True)
class Option:
    """The declaration of one option.

    Attributes:
        kind: one of :data:`KINDS`.
        default: the value used when the option is not given (informational: the owner applies it).
        doc: one line for ``offbench list`` and the docs.
        low: smallest allowed value (numbers, and every element of a number list).
        high: largest allowed value.
        low_open: ``low`` itself is not allowed (e.g. a fraction in (0, 1]).
        high_open: ``high`` itself is not allowed.
        choices: the allowed values (strings, or elements of a string list).
        nullable: ``None`` is allowed (TOML has no null, so only code and defaults give it).
        finite: floats must be finite (the default); set False for an option that means
            "no limit" with ``inf``.
        length: exact length of a list value.
        min_length: smallest length of a list value (default 1: empty lists are refused).
        unique: list elements must be distinct.
        validator: ``validator(value) -> value`` runs after the kind and range checks, for rules
            they cannot say (a link model's parameters, a path's placeholders); it returns the
            normalised value or raises ``ValueError`` with a message naming the problem.
        aliases: old spellings of string choices that still work, ``{old: new}`` (given as a
            mapping, stored as sorted pairs): an old spelling is replaced by the new one with a
            one-line :class:`DeprecatedSpellingWarning`.
    """

    kind: str
    default: Any = None
    doc: str = ""
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    choices: tuple[Any, ...] | None = None
    nullable: bool = False
    finite: bool = True
    length: int | None = None
    min_length: int = 1
    unique: bool = False
    validator: Callable[[Any], Any] | None = field(default=None, compare=False)
    aliases: tuple[tuple[str, str], ...] = ()

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"unknown option kind {self.kind!r}; choose one of {', '.join(KINDS)}")
        if self.choices is not None:
            object.__setattr__(self, "choices", tuple(self.choices))
        pairs = self.aliases.items() if isinstance(self.aliases, Mapping) else self.aliases
        aliases = tuple(sorted((str(old), str(new)) for old, new in pairs))
        for old, new in aliases:
            if self.choices is None or new not in self.choices or old in self.choices:
                raise ValueError(f"alias {old!r} -> {new!r} must map a spelling outside the choices to one of them")
        object.__setattr__(self, "aliases", aliases)

    @property
    def element_kind(self) -> str | None:
        """The kind of each element of a list option (None for scalar options)."""
        return self.kind[5:-1] if self.kind.startswith("list[") else None

    def describe_range(self) -> str:
        """The allowed values in words, e.g. ``a number in (0, 1]``."""
        kind = self.element_kind or self.kind
        noun = {
            "bool": "true or false",
            "int": "an integer",
            "float": "a finite number" if self.finite else "a number",
            "str": "a non-empty string",
            "path": "a non-empty path",
            "table": "a table",
            "any": "any value",
        }[kind]
        if self.choices is not None:
            noun = "one of " + ", ".join(repr(c) if isinstance(c, str) else str(c) for c in self.choices)
        elif self.low is not None or self.high is not None:
            if self.low is not None and self.high is not None:
                left = "(" if self.low_open else "["
                right = ")" if self.high_open else "]"
                noun += f" in {left}{_fmt(self.low)}, {_fmt(self.high)}{right}"
            elif self.low is not None:
                noun += f" {'>' if self.low_open else '>='} {_fmt(self.low)}"
            else:
                noun += f" {'<' if self.high_open else '<='} {_fmt(self.high)}"
        if self.element_kind is not None:
            size = f"{self.length} " if self.length is not None else ""
            noun = f"a list of {size}values, each {noun}"
            if self.unique:
                noun += ", without duplicates"
        return noun

    def check(self, name: str, value: Any) -> Any:
        """The value, normalised (ints given for floats become floats, lists become tuples).

        Raises:
            OptionError: if the value does not fit the declaration.
        """
        if value is None:
            if self.nullable:
                return None
            raise OptionError(f"option {name!r} must be {self.describe_range()}, got nothing")
        value = self._check_kind(name, value)
        if self.validator is not None:
            try:
                value = self.validator(value)
            except OptionError:
                raise
            except (TypeError, ValueError) as exc:
                raise OptionError(f"option {name!r}: {exc}") from None
        return value

    def _check_kind(self, name: str, value: Any) -> Any:
        element = self.element_kind
        if element is None:
            return self._check_scalar(name, value, self.kind)
        if isinstance(value, (str, bytes, Mapping)) or not isinstance(value, Sequence):
            raise OptionError(f"option {name!r} must be {self.describe_range()}, got {value!r}")
        if self.length is not None and len(value) != self.length:
            raise OptionError(f"option {name!r} needs exactly {self.length} values, got {len(value)}")
        if len(value) < self.min_length:
            raise OptionError(f"option {name!r} must not be empty")
        items = tuple(self._check_scalar(name, v, element) for v in value)
        if self.unique:
            seen: set[Any] = set()
            for item in items:
                if item in seen:
                    raise OptionError(f"option {name!r} lists {item!r} twice")
                seen.add(item)
        return items

    def _check_scalar(self, name: str, value: Any, kind: str) -> Any:
        def bad(what: str | None = None) -> OptionError:
            return OptionError(f"option {name!r} must be {what or self.describe_range()}, got {value!r}")

        if kind == "any":
            return value
        if kind == "bool":
            if not isinstance(value, bool):
                raise bad()
            return value
        if kind == "table":
            if not isinstance(value, Mapping):
                raise bad()
            return dict(value)
        if kind in ("str", "path"):
            if not isinstance(value, str):
                raise bad()
            if not value.strip():
                raise OptionError(f"option {name!r} must not be empty")
            renamed = dict(self.aliases).get(value)
            if renamed is not None:
                # Attributed to no source line, so that the note prints as one line; shown once
                # per process and spelling, however often the options are checked.
                warnings.warn_explicit(
                    f"option {name!r}: {value!r} is the old spelling of {renamed!r} (same behaviour); "
                    f"write {name}={renamed}",
                    DeprecatedSpellingWarning,
                    filename="offbench",
                    lineno=0,
                    module="offbench.options",
                    registry=_SPELLING_NOTES,
                )
                value = renamed
            if self.choices is not None and value not in self.choices:
                close = difflib.get_close_matches(value, [str(c) for c in self.choices], n=3, cutoff=0.4)
                hint = f"; did you mean {', '.join(close)}?" if close else ""
                raise OptionError(
                    f"option {name!r} must be one of {', '.join(map(str, self.choices))}, got {value!r}{hint}"
                )
            return value
        if isinstance(value, bool):
            raise bad()
        if kind == "int":
            if isinstance(value, float):
                if not value.is_integer():
                    raise bad()
                value = int(value)
            if not isinstance(value, int):
                if hasattr(value, "__index__"):  # numpy integers
                    value = int(value)
                else:
                    raise bad()
        else:  # float
            if not isinstance(value, (int, float)):
                if hasattr(value, "__float__") and not isinstance(value, str):
                    value = float(value)
                else:
                    raise bad()
            value = float(value)
            if math.isnan(value) or (self.finite and math.isinf(value)):
                raise bad()
        if kind == "int" and _beyond_64_bits(value, self.low, self.high):
            raise bad(f"{self.describe_range()} that fits in 64 bits (-2**63 to 2**63 - 1)")
        if self.choices is not None and value not in self.choices:
            raise bad()
        if self.low is not None and (value < self.low or (self.low_open and value == self.low)):
            raise bad()
        if self.high is not None and (value > self.high or (self.high_open and value == self.high)):
            raise bad()
        return value


#: Signed 64-bit integers: TOML's integers, and what int64 tensors and most seeds hold.
INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1


def _beyond_64_bits(value: int, low: float | None, high: float | None) -> bool:
    """Whether an integer lies outside int64 on a side the declared range leaves open (a declared
    bound refuses it by itself)."""
    return (value > INT64_MAX and high is None) or (value < INT64_MIN and low is None)


def _fmt(x: float) -> str:
    return str(int(x)) if float(x).is_integer() and abs(x) < 1e15 else f"{x:g}"


def check_value(name: str, value: Any, option: Option) -> Any:
    """``option.check(name, value)``: one value against its declaration."""
    return option.check(name, value)


def validate_options(
    schema: Mapping[str, Option],
    values: Mapping[str, Any],
    where: str,
    *,
    reserved: Mapping[str, str] | None = None,
) -> dict[str, Any]:
    """Check user values against a schema; return them normalised.

    Args:
        schema: the declared options, by name.
        values: what the user gave (only these are returned; defaults are not filled in).
        where: who the options belong to, for the message (``"Faces-v0"``, ``"ppo"``).
        reserved: names the user may not set here, with the reason (e.g. ``seed``).

    Raises:
        OptionError: naming ``where``, the option and the problem (one line).
    """
    out: dict[str, Any] = {}
    for name, value in values.items():
        if reserved and name in reserved:
            raise OptionError(f"{where}: {name!r} cannot be set as an option: {reserved[name]}")
        if name not in schema:
            known = sorted(schema)
            close = difflib.get_close_matches(name, known, n=3, cutoff=0.6)
            hint = f"; did you mean {', '.join(close)}?" if close else ""
            listing = ", ".join(known) if known else "none"
            raise OptionError(f"{where} has no option {name!r}{hint} (its options: {listing})")
        try:
            out[name] = schema[name].check(name, value)
        except OptionError as exc:
            raise OptionError(f"{where}: {exc}") from None
    return out


def infer_options(defaults: Mapping[str, Any]) -> dict[str, Option]:
    """Options inferred from default values: the kind of each default, any finite number >= 0.

    ``True``/``False`` give ``bool``; integers ``int``; floats ``float``; strings ``str``; lists
    of numbers ``list[float]`` (``list[int]`` if every element is an integer) and of strings
    ``list[str]``; tables ``table``; ``None`` gives ``any``. Numbers must be >= 0 (most
    hyperparameters are sizes, rates or weights); declare an :class:`Option` for anything else.
    """
    out: dict[str, Option] = {}
    for name, value in defaults.items():
        if isinstance(value, bool):
            out[name] = Option("bool", default=value)
        elif isinstance(value, int):
            out[name] = Option("int", default=value, low=0)
        elif isinstance(value, float):
            out[name] = Option("float", default=value, low=0.0)
        elif isinstance(value, str):
            out[name] = Option("str", default=value)
        elif isinstance(value, Mapping):
            out[name] = Option("table", default=dict(value))
        elif isinstance(value, (list, tuple)):
            if value and all(isinstance(v, str) for v in value):
                out[name] = Option("list[str]", default=tuple(value))
            elif value and all(isinstance(v, int) and not isinstance(v, bool) for v in value):
                out[name] = Option("list[int]", default=tuple(value), low=0)
            else:
                out[name] = Option("list[float]", default=tuple(value), low=0.0)
        else:
            out[name] = Option("any", default=value, nullable=True)
    return out
