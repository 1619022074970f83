"""One way to write a scenario: a frozen config dataclass, a data source, one shared maker.

Every scenario is the same offloading MDP (:class:`~offbench.envs.offload.OffloadEnv`) over a
different trace bank, so what a scenario writes is only what is its own:

* its **config**: a frozen dataclass derived from :class:`ScenarioConfig`, the single source of
  its defaults. Each field is an option: :func:`option` declares one with its kind, range and
  one-line doc (carried in the field's metadata), :func:`shared` reuses one of the options every
  scenario shares (:data:`SHARED_OPTIONS`: the reward preset, loss, alpha, beta, costs, budget
  fractions, network, traces path, number of traces and horizon), with their one set of
  constraints, and :func:`inherited` gives an option of another scenario's config a new default.
  The option table ``offbench list`` shows and ``--env-opt`` is checked against is derived from the
  fields (:meth:`ScenarioConfig.options`).
* its **data source**: ``source(config, split) -> TraceBank``, the traces of one split.

:func:`scenario_entry` turns the two into a registry entry whose maker validates the options
(:func:`offbench.options.validate_options`, the one validation path), builds the reward, the bank
(from the data source, or from a ``traces`` file through the one trace loader
:func:`~offbench.envs.traces.load_split_traces`), the link, and the env::

    @dataclass(frozen=True)
    class BlinkConfig(ScenarioConfig):
        horizon: int = shared("horizon", 40)
        flip: float = option("float", 0.1, low=0.0, high=1.0, doc="probability the label flips")

    def blink_bank(cfg: BlinkConfig, split: str) -> TraceBank: ...

    BLINK_V0 = scenario_entry("Blink-v0", "a toy stream", BlinkConfig, blink_bank)

``num_envs``, ``seed``, ``split`` and ``privileged`` are never options: offbench sets them (the
last for the hindsight oracle's env only).
"""

from __future__ import annotations

import dataclasses
import inspect
from collections.abc import Callable, Mapping
from types import MappingProxyType
from typing import Any, ClassVar, TypeVar

import torch

from offbench.contract import RESERVED_ENV_OPTIONS, SPLITS, EnvEntry
from offbench.envs.links import make_link, network_option
from offbench.envs.links.interface import Link
from offbench.envs.offload import DEFAULT_BUDGET_FRACS, OffloadEnv
from offbench.envs.rewards import LOSSES, REWARD_PRESETS, RewardModel, reward_preset
from offbench.envs.traces import TraceBank, check_trace_file, load_split_traces
from offbench.options import Option, validate_options

__all__ = [
    "SHARED_OPTIONS",
    "ScenarioConfig",
    "BankSource",
    "option",
    "shared",
    "inherited",
    "make_scenario_env",
    "scenario_entry",
]

#: Key of a config field's :class:`~offbench.options.Option` in the field's metadata.
OPTION_KEY = "offbench.option"

#: The options every scenario shares, declared once: their kinds, ranges and choices are the same
#: on every scenario (a scenario may give another default, and another doc line). ``num_traces``
#: and ``horizon`` are for the scenarios whose banks have them as parameters.
SHARED_OPTIONS: Mapping[str, Option] = MappingProxyType({
    "reward": Option(
        "str", default="paper-code", choices=tuple(REWARD_PRESETS),
        doc="reward preset: the published code's weights (paper-code) or the paper's text (paper-text)",
    ),
    "loss": Option(
        "str", default=None, choices=tuple(LOSSES), nullable=True,
        doc="loss of a prediction (default: the preset's, zero-one)",
    ),
    "alpha": Option("float", default=None, low=0.0, nullable=True, doc="weight of the loss (default: the preset's)"),
    "beta": Option("float", default=None, low=0.0, nullable=True, doc="weight of the action cost (default: the preset's)"),
    "costs": Option(
        "list[float]", default=None, length=4, low=0.0, nullable=True,
        doc="costs of actions 0-3: reuse robot, reuse cloud, query robot, query cloud (default: preset's)",
    ),
    "budget_fracs": Option(
        "list[float]", default=DEFAULT_BUDGET_FRACS, low=0.0, low_open=True, high=1.0, unique=True,
        doc="budget fractions of the horizon that training resets sample from",
    ),
    "network": network_option("instant"),
    "traces": Option(
        "path", default=None, nullable=True, validator=check_trace_file,
        doc="a traces file to replay instead; {split} in the path selects one file per split",
    ),
    "num_traces": Option(
        "int", default=None, low=1, nullable=True,
        doc="keep the split's first traces only (default: all of them)",
    ),
    # 1 works on every scenario (a one-step episode is still a valid MDP).
    "horizon": Option("int", default=80, low=1, doc="steps per episode T"),
})

_UNSET: Any = object()


def _field(declared: Option) -> Any:
    """A dataclass field whose default is the option's, with the option in its metadata."""
    default = declared.default
    metadata = {OPTION_KEY: declared}
    if isinstance(default, (dict, list, set)):
        # Mutable defaults need a factory: every config gets its own copy.
        return dataclasses.field(default_factory=lambda: type(default)(default), metadata=metadata)
    return dataclasses.field(default=default, metadata=metadata)


def option(kind: str, default: Any = None, *, doc: str, **rules: Any) -> Any:
    """A config field that is a scenario option of its own.

    Args:
        kind: the option's kind (see :data:`offbench.options.KINDS`).
        default: its default value (the one place it is written).
        doc: one line for ``offbench list`` and the docs.
        **rules: the other :class:`~offbench.options.Option` attributes (``low``, ``high``,
            ``choices``, ``nullable``, ``validator``, ...).

    Returns:
        A ``dataclasses.field`` to assign in the config's body.
    """
    return _field(Option(kind, default=default, doc=doc, **rules))


def shared(name: str, default: Any = _UNSET, *, doc: str | None = None) -> Any:
    """A config field for one of the :data:`SHARED_OPTIONS`, with its shared constraints.

    Args:
        name: the shared option (``"horizon"``, ``"network"``, ...).
        default: this scenario's default (default: the shared declaration's).
        doc: this scenario's doc line (default: the shared one).

    Returns:
        A ``dataclasses.field`` to assign in the config's body.

    Raises:
        KeyError: for a name that is not a shared option.
    """
    if name not in SHARED_OPTIONS:
        raise KeyError(f"{name!r} is not a shared scenario option (shared: {', '.join(SHARED_OPTIONS)})")
    return _redeclared(SHARED_OPTIONS[name], default, doc)


def _redeclared(declared: Option, default: Any, doc: str | None) -> Any:
    """A field for ``declared`` with another default and doc line where they are given."""
    changes = {}
    if default is not _UNSET:
        changes["default"] = default
    if doc is not None:
        changes["doc"] = doc
    return _field(dataclasses.replace(declared, **changes) if changes else declared)


def inherited(config: type[ScenarioConfig], name: str, default: Any = _UNSET, *, doc: str | None = None) -> Any:
    """A config field for an option of another scenario's config, with its constraints.

    For a scenario that derives from another (``class FacesHardConfig(FacesConfig)``) and gives
    one of its options another default, without writing its declaration again.

    Args:
        config: the config that declares the option.
        name: the option's name.
        default: the new default (default: the declared one).
        doc: a new doc line (default: the declared one).

    Returns:
        A ``dataclasses.field`` to assign in the derived config's body.

    Raises:
        KeyError: if ``config`` has no such option.
    """
    table = config.options()
    if name not in table:
        raise KeyError(f"{config.__name__} has no option {name!r} (its options: {', '.join(table)})")
    return _redeclared(table[name], default, doc)


C = TypeVar("C", bound="ScenarioConfig")


@dataclasses.dataclass(frozen=True)
class ScenarioConfig:
    """The options every scenario has; a scenario's config derives from it and adds its own.

    Every field is an option (declared with :func:`option` or :func:`shared`). The class
    attributes below are what the env needs besides the fields; a scenario that makes one of
    them an option declares a field of that name instead (Faces' ``step_seconds``, for one).

    Attributes:
        step_seconds: seconds per time step (the link's clock).
        payload_bytes: bytes one cloud query uploads, for banks without per-step payloads
            (None: the bank's own, or none).
        initial_cloud_label: the staged protocol's quirk of the published code (the cloud cache
            starts with the first label).
        num_traces: keep the split's first traces only (None: all of them).
    """

    reward: str = shared("reward")
    loss: str | None = shared("loss")
    alpha: float | None = shared("alpha")
    beta: float | None = shared("beta")
    costs: tuple[float, float, float, float] | None = shared("costs")
    budget_fracs: tuple[float, ...] = shared("budget_fracs")
    network: Any = shared("network")
    traces: str | None = shared("traces")

    step_seconds: ClassVar[float] = 0.1
    payload_bytes: ClassVar[float | None] = None
    initial_cloud_label: ClassVar[bool] = False
    num_traces: ClassVar[int | None] = None

    @classmethod
    def options(cls) -> dict[str, Option]:
        """The option table, one :class:`~offbench.options.Option` per field, in field order."""
        table = {}
        for f in dataclasses.fields(cls):
            declared = f.metadata.get(OPTION_KEY)
            if declared is None:
                raise TypeError(
                    f"{cls.__name__}.{f.name} is not declared as an option: assign option(...) or shared(...)"
                )
            table[f.name] = declared
        return table

    @classmethod
    def from_options(cls: type[C], options: Mapping[str, Any], where: str) -> C:
        """The config of the user's options, each checked against its declaration first.

        Args:
            options: the options given (the rest keep their defaults).
            where: who they belong to, for the message (the env id).

        Raises:
            OptionError: for an unknown, reserved or invalid option (one line naming it).
        """
        checked = validate_options(cls.options(), options, where, reserved=RESERVED_ENV_OPTIONS)
        return cls(**checked)

    def reward_model(self) -> RewardModel:
        """The reward: the preset with this config's overrides."""
        return reward_preset(self.reward, loss=self.loss, alpha=self.alpha, beta=self.beta, costs=self.costs)

    def link(self) -> Link:
        """The link to the cloud (``network``) on this scenario's clock."""
        return make_link(self.network, step_seconds=self.step_seconds)


#: A scenario's data source: the trace bank of one split (``"train"``, ``"val"`` or ``"test"``).
BankSource = Callable[[Any, str], TraceBank]


def make_scenario_env(
    config: ScenarioConfig,
    source: BankSource,
    *,
    env_id: str,
    num_envs: int = 1,
    seed: int = 0,
    split: str = "test",
    protocol: str = "paper",
    privileged: bool = False,
) -> OffloadEnv:
    """Build a scenario's env from its (validated) config and its data source.

    Args:
        config: the scenario's config.
        source: its data source, used unless ``config.traces`` names a file to replay.
        env_id: the registry id to record.
        num_envs: batch size.
        seed: seed of the env's reset generator.
        split: ``"train"``, ``"val"`` or ``"test"`` traces.
        protocol: ``"paper"`` or ``"staged"``.
        privileged: emit the episode under ``"privileged"`` (offbench sets it for the oracle).

    Returns:
        The :class:`~offbench.envs.offload.OffloadEnv`.

    Raises:
        ValueError: for an unknown split, or ``num_traces`` larger than the split's bank.
    """
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; choose one of {', '.join(SPLITS)}")
    rewards = config.reward_model()
    bank = source(config, split) if config.traces is None else load_split_traces(config.traces, split)
    wanted = config.num_traces
    if wanted is not None and wanted != bank.num_traces:
        if wanted > bank.num_traces:
            raise ValueError(f"num_traces={wanted} but the {split} split has {bank.num_traces} traces")
        bank = bank.select(torch.arange(wanted))
    payload = config.payload_bytes
    return OffloadEnv(
        bank,
        num_envs=num_envs,
        protocol=protocol,
        reward=rewards,
        budget_fracs=tuple(config.budget_fracs),
        link=config.link(),
        payload_bytes=None if payload is None else float(payload),
        privileged=privileged,
        initial_cloud_label=config.initial_cloud_label,
        env_id=env_id,
        seed=seed,
    )


def scenario_entry(
    id: str,
    description: str,
    config: type[ScenarioConfig],
    source: BankSource,
    *,
    protocol: str = "paper",
) -> EnvEntry:
    """The registry entry of a scenario: its options are ``config``'s fields.

    Args:
        id: the versioned id, ``Name-vN``.
        description: one line for ``offbench list``.
        config: the scenario's config dataclass (a :class:`ScenarioConfig`).
        source: its data source, ``source(config, split) -> TraceBank``.
        protocol: ``"paper"`` or ``"staged"``.

    Returns:
        An :class:`~offbench.contract.EnvEntry` whose ``make(*, num_envs, seed, split,
        privileged=False, **options)`` validates the options and builds the env; the maker keeps
        what it was made of as ``make.config``, ``make.source`` and ``make.protocol``.
    """
    if not (isinstance(config, type) and issubclass(config, ScenarioConfig)):
        raise TypeError(f"{id}: config must be a ScenarioConfig dataclass, got {config!r}")
    options = config.options()

    def make(*, num_envs: int = 1, seed: int = 0, split: str = "test", privileged: bool = False, **given: Any) -> OffloadEnv:
        cfg = config.from_options(given, id)
        return make_scenario_env(
            cfg, source, env_id=id, num_envs=num_envs, seed=seed, split=split, protocol=protocol,
            privileged=privileged,
        )

    # The maker's signature lists every option with its default (for help() and introspection).
    keyword = inspect.Parameter.KEYWORD_ONLY
    fixed = [
        inspect.Parameter("num_envs", keyword, default=1, annotation=int),
        inspect.Parameter("seed", keyword, default=0, annotation=int),
        inspect.Parameter("split", keyword, default="test", annotation=str),
        inspect.Parameter("privileged", keyword, default=False, annotation=bool),
    ]
    make.__signature__ = inspect.Signature(
        fixed + [inspect.Parameter(name, keyword, default=declared.default) for name, declared in options.items()]
    )
    make.__name__ = make.__qualname__ = "make_" + id.lower().replace("-", "_").replace(".", "_")
    make.__doc__ = f"Build {id} ({description}); options: {', '.join(options)}."
    make.config, make.source, make.protocol = config, source, protocol
    return EnvEntry(id=id, description=description, make=make, options=options)
