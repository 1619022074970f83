"""Typed learner configs: a frozen dataclass per learner, its values in ``configs/<id>.toml``.

A learner's config class declares every key the learner reads. Each field says its type (which
gives the option's kind: ``int``, ``float``, ``bool``, ``str``, ``tuple[int, ...]``, and
``| None`` when nothing is allowed), its range and a one-line doc (:func:`setting`). From the class
come the option table that checks every ``--algo-opt`` and that ``offbench list`` prints
(:meth:`LearnerConfig.options`) and the ``AlgoEntry`` fields (:meth:`LearnerConfig.entry_fields`).
The values live in ``algorithms/configs/<id>.toml``, which holds nothing else:

* ``[defaults]``: a value for every field;
* ``[env."<env id>"]``: values that replace the defaults on one env;
* ``[preset.<name>]``: named sets of values, selected by the field ``preset`` where a learner has one;
* ``[quick]``: ``frames``, the learner's quick budget (``--quick`` and the default benchmark).

A config class may also declare the settings ``offbench tune`` searches
(:attr:`LearnerConfig.search_space`, a :class:`~offbench.algorithms.spaces.SearchSpace`).

The file is checked against the class when the learner registers: a key the class lacks, a field
without a default, or a value of the wrong kind or out of range is refused with one line naming
the learner, the table and the key. Training reads the resolved config through the class
(``A2CLSTMConfig.of(ctx.config)``) as typed attributes; the resolved dict itself is what run.json,
the fingerprint and the weights file record. Why each learner has the values it has, and the
sweeps behind them, is in ``docs/algorithms.md``.
"""

from __future__ import annotations

import dataclasses
import difflib
import tomllib
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cache
from importlib import resources
from typing import Any, ClassVar, TypeVar

from offbench.options import Option, OptionError, validate_options

__all__ = [
    "setting",
    "LearnerConfig",
    "PolicyGradientConfig",
    "LearnerValues",
    "config_class",
]

#: The tables a learner's config file may hold.
_TABLES = ("defaults", "env", "preset", "quick")

C = TypeVar("C", bound="LearnerConfig")

#: Learner id -> its config class (every subclass that names a ``learner``).
_CLASSES: dict[str, type[LearnerConfig]] = {}


def setting(doc: str, **constraints: Any) -> Any:
    """A config field declared as an option: a one-line doc and its range.

    The option's kind comes from the field's type; ``constraints`` are those of
    :class:`~offbench.options.Option` (``low``, ``high``, ``low_open``, ``high_open``,
    ``choices``, ``length``, ``unique``, ...). The value has no default here: it is in the
    learner's config file.
    """
    for name in ("kind", "default", "doc", "nullable"):
        if name in constraints:
            raise TypeError(f"setting() takes {name} from the field's type, the config file or its doc, not a keyword")
    return field(metadata={"doc": doc, "constraints": constraints})


def _kind(hint: Any) -> tuple[str, bool]:
    """The option kind of a field's type, and whether it allows None."""
    nullable = False
    args = typing.get_args(hint)
    if typing.get_origin(hint) in (typing.Union, types.UnionType) and type(None) in args:
        rest = [a for a in args if a is not type(None)]
        if len(rest) != 1:
            raise TypeError(f"unsupported config field type {hint!r}")
        hint, nullable = rest[0], True
    scalars = {bool: "bool", int: "int", float: "float", str: "str"}
    if hint in scalars:
        return scalars[hint], nullable
    if typing.get_origin(hint) is tuple:
        element, *more = typing.get_args(hint)
        if more == [Ellipsis] and element in (int, float, str):
            return f"list[{scalars[element]}]", nullable
    raise TypeError(f"unsupported config field type {hint!r}")


@dataclass(frozen=True)
class LearnerValues:
    """What a learner's config file holds, checked against its config class.

    Attributes:
        defaults: a value for every field, in the file's order.
        env_defaults: per-env values that replace the defaults (``{env_id: {key: value}}``).
        presets: named sets of values (``{name: {key: value}}``).
        quick_frames: the quick training budget, or None when the file has no ``[quick]``.
    """

    defaults: dict[str, Any]
    env_defaults: dict[str, dict[str, Any]]
    presets: dict[str, dict[str, Any]]
    quick_frames: int | None


@dataclass(frozen=True, kw_only=True)
class LearnerConfig:
    """What every learner reads: its budget, its batch shape, the discount and its reward scale.

    A subclass names its learner (``learner = "dqn"``) and adds its own fields with
    :func:`setting`; ``configs/<learner>.toml`` in :attr:`config_package` holds the values.
    """

    learner: ClassVar[str] = ""
    #: The package whose ``configs/`` folder holds the learner's config file.
    config_package: ClassVar[str] = "offbench.algorithms"
    #: The settings ``offbench tune`` searches and their ranges: an
    #: :class:`offbench.algorithms.spaces.SearchSpace`, or None when the learner declares none.
    #: (Typed Any: the field types are read with ``typing.get_type_hints``, and the spaces module
    #: imports this one.)
    search_space: ClassVar[Any] = None

    frames: int = setting("training frames", low=1)
    time_limit: float | None = setting("training seconds at most (a safety cap)", low=0.0, low_open=True)
    num_envs: int = setting("parallel episodes per batch", low=1)
    rollout: int = setting("steps per env per batch", low=1)
    gamma: float = setting("discount", low=0.0, high=1.0)
    reward_scale: float = setting("factor on rewards while learning", low=0.0, low_open=True)
    max_grad_norm: float = setting("gradient-norm clip", low=0.0, low_open=True)

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if "learner" in cls.__dict__ and cls.learner:
            _CLASSES[cls.learner] = cls

    # ------------------------------------------------------------------ batches
    @property
    def batch_frames(self) -> int:
        """Frames per collected batch: ``num_envs * rollout``."""
        return self.num_envs * self.rollout

    @property
    def total_frames(self) -> int:
        """The training budget: ``frames`` rounded down to whole batches (at least one)."""
        return max(self.batch_frames, self.frames // self.batch_frames * self.batch_frames)

    # ------------------------------------------------------------------ the option table
    @classmethod
    def values(cls) -> LearnerValues:
        """The learner's config file, checked against the class (read once)."""
        return _values(cls)

    @classmethod
    def parse_values(cls, text: str, where: str = "") -> LearnerValues:
        """A config file's text, checked against the class (what :meth:`values` reads).

        Args:
            text: the TOML text.
            where: the file's name for messages (default ``configs/<learner>.toml``).

        Raises:
            OptionError: one line naming the learner, the file's table and the key, for a table
                or key the class does not know, a field without a value in ``[defaults]``, or a
                value of the wrong kind or out of range.
        """
        return _parse_values(cls, text, where or f"configs/{cls.learner}.toml")

    @classmethod
    def options(cls) -> dict[str, Option]:
        """The learner's option table (``AlgoEntry.options``): every field's declaration with its
        default from the config file; the field ``preset`` chooses among the file's presets."""
        return dict(_options(cls))

    @classmethod
    def entry_fields(cls) -> dict[str, Any]:
        """The ``AlgoEntry`` keyword arguments that come from the config class and its file:
        ``defaults``, ``env_defaults``, ``presets``, ``options`` and ``quick_frames``."""
        values = cls.values()
        return {
            "defaults": dict(values.defaults),
            "env_defaults": {env: dict(v) for env, v in values.env_defaults.items()},
            "presets": {name: dict(v) for name, v in values.presets.items()},
            "options": cls.options(),
            "quick_frames": values.quick_frames,
        }

    # ------------------------------------------------------------------ typed view
    @classmethod
    def of(cls: type[C], config: Mapping[str, Any]) -> C:
        """The typed view of a resolved config dict (``BuildContext.config``).

        Every value is checked against its option. Lists become tuples; a whole number given for
        a float field stays as given (an int is a float to Python, and the number is the one the
        config records).

        Raises:
            OptionError: one line naming the learner and the key, for a key the class lacks, a
                field the config lacks, or a value of the wrong kind or out of range.
        """
        options = cls.options()
        unknown = [name for name in config if name not in options]
        if unknown:
            raise OptionError(_unknown_message(cls.learner, unknown[0], options))
        missing = [name for name in options if name not in config]
        if missing:
            raise OptionError(f"{cls.learner}: the config lacks {missing[0]!r} ({_missing_note(missing)})")
        values: dict[str, Any] = {}
        for name, raw in config.items():
            try:
                value = options[name].check(name, raw)
            except OptionError as exc:
                raise OptionError(f"{cls.learner}: {exc}") from None
            keep = options[name].kind == "float" and isinstance(raw, int) and not isinstance(raw, bool)
            values[name] = raw if keep else value
        return cls(**values)


@dataclass(frozen=True, kw_only=True)
class PolicyGradientConfig(LearnerConfig):
    """What the actor-critic learners (a2c-lstm, ppo, ppo-lstm) add: GAE, the loss weights and
    the minibatches each batch is cut into along the env dimension."""

    lmbda: float = setting("GAE lambda (1: n-step returns)", low=0.0, high=1.0)
    entropy_coeff: float = setting("weight of the entropy bonus in the loss", low=0.0)
    critic_coeff: float = setting("weight of the critic's loss", low=0.0)
    minibatches: int = setting("minibatches per pass, split along the env dimension", low=1)

    def __post_init__(self) -> None:
        if self.minibatches > self.num_envs:
            raise OptionError(
                f"{self.learner}: option 'minibatches' ({self.minibatches}) cannot exceed num_envs ({self.num_envs}): "
                "each minibatch is a set of whole env rows"
            )


def config_class(learner: str) -> type[LearnerConfig]:
    """The config class of a learner id (every :class:`LearnerConfig` subclass that names one).

    Raises:
        KeyError: for an id no config class names.
    """
    try:
        return _CLASSES[learner]
    except KeyError:
        known = ", ".join(sorted(_CLASSES)) or "none"
        raise KeyError(f"no learner config class for {learner!r} (known: {known})") from None


def _unknown_message(where: str, name: str, options: Mapping[str, Option]) -> str:
    close = difflib.get_close_matches(name, list(options), n=3, cutoff=0.6)
    hint = f"; did you mean {', '.join(close)}?" if close else ""
    return f"{where} has no option {name!r}{hint} (its options: {', '.join(sorted(options))})"


def _missing_note(missing: list[str]) -> str:
    more = len(missing) - 1
    if not more:
        return "every field needs a value"
    return f"every field needs a value; {more} more missing: {', '.join(missing[1:4])}{', ...' if more > 3 else ''}"


@cache
def _declarations(cls: type[LearnerConfig]) -> dict[str, Option]:
    hints = typing.get_type_hints(cls)
    out: dict[str, Option] = {}
    for f in dataclasses.fields(cls):
        if "doc" not in f.metadata:
            raise TypeError(f"{cls.__name__}.{f.name} is not declared with setting()")
        kind, nullable = _kind(hints[f.name])
        out[f.name] = Option(kind, doc=f.metadata["doc"], nullable=nullable, **f.metadata["constraints"])
    return out


@cache
def _values(cls: type[LearnerConfig]) -> LearnerValues:
    if not cls.learner:
        raise TypeError(f"{cls.__name__} names no learner (set learner = '<id>')")
    text = resources.files(cls.config_package).joinpath("configs", f"{cls.learner}.toml").read_text()
    return _parse_values(cls, text, f"configs/{cls.learner}.toml")


def _parse_values(cls: type[LearnerConfig], text: str, where: str) -> LearnerValues:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise OptionError(f"{cls.learner}: {where} is not valid TOML ({exc})") from None
    unknown = sorted(set(data) - set(_TABLES))
    if unknown:
        raise OptionError(f"{cls.learner}: {where} has a table [{unknown[0]}]; it may hold {', '.join(_TABLES)} only")
    declared = _declarations(cls)
    defaults = dict(data.get("defaults", {}))
    presets = {str(k): dict(v) for k, v in data.get("preset", {}).items()}
    env_defaults = {str(k): dict(v) for k, v in data.get("env", {}).items()}
    schema = dict(declared)
    if "preset" in schema:
        schema["preset"] = dataclasses.replace(schema["preset"], choices=tuple(sorted(presets)))
    _check_table(cls, f"{where} [defaults]", schema, defaults)
    missing = [name for name in declared if name not in defaults]
    if missing:
        raise OptionError(f"{cls.learner}: {where} [defaults] lacks {missing[0]!r} ({_missing_note(missing)})")
    for env_id, values in env_defaults.items():
        _check_table(cls, f'{where} [env."{env_id}"]', schema, values)
    for name, values in presets.items():
        _check_table(cls, f"{where} [preset.{name}]", schema, values)
    quick = dict(data.get("quick", {}))
    extra = sorted(set(quick) - {"frames"})
    if extra:
        raise OptionError(f"{cls.learner}: {where} [quick] takes frames only, got {', '.join(extra)}")
    frames = quick.get("frames")
    if "frames" in quick:
        validate_options({"frames": Option("int", low=1)}, quick, f"{cls.learner} ({where} [quick])")
    return LearnerValues(defaults, env_defaults, presets, frames)


def _check_table(cls: type[LearnerConfig], where: str, schema: Mapping[str, Option], values: Mapping[str, Any]) -> None:
    for name in values:
        if name not in schema:
            raise OptionError(_unknown_message(f"{cls.learner} ({where})", name, schema))
    validate_options(schema, values, f"{cls.learner} ({where})")


@cache
def _options(cls: type[LearnerConfig]) -> dict[str, Option]:
    values = _values(cls)
    out: dict[str, Option] = {}
    for name, option in _declarations(cls).items():
        default = values.defaults[name]
        changes: dict[str, Any] = {"default": tuple(default) if isinstance(default, list) else default}
        if name == "preset":
            changes["choices"] = tuple(sorted(values.presets))
        out[name] = dataclasses.replace(option, **changes)
    return out
