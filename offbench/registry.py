"""Registries of envs and algorithms, filled from entry points.

Built-ins and plugins register the same way: a distribution declares an entry point in the group
``offbench.envs`` (an :class:`EnvEntry`) or ``offbench.algorithms`` (an :class:`AlgoEntry`), named
by the registry id. For quick experiments, :func:`register_env` / :func:`register_algorithm` add an
entry in-process.
"""

from __future__ import annotations

import difflib
import re
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from typing import Any, Callable, Generic, TypeVar

__all__ = [
    "EnvEntry",
    "AlgoEntry",
    "BuildContext",
    "UnknownIdError",
    "env_registry",
    "algo_registry",
    "register_env",
    "register_algorithm",
]

ENV_GROUP = "offbench.envs"
ALGO_GROUP = "offbench.algorithms"
_ENV_ID = re.compile(r"^[A-Za-z][A-Za-z0-9_.-]*-v\d+$")
_ALGO_ID = re.compile(r"^[a-z][a-z0-9_.-]*$")


class UnknownIdError(KeyError):
    """An id that is not registered; the message lists the close matches."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0])


@dataclass(frozen=True)
class EnvEntry:
    """A registered scenario.

    Attributes:
        id: versioned id, ``Name-vN`` (changing behaviour bumps N).
        description: one line for ``offbench list``.
        make: ``make(*, num_envs, seed, split, **overrides) -> EnvBase``.
    """

    id: str
    description: str
    make: Callable[..., Any]

    def __post_init__(self) -> None:
        if not _ENV_ID.match(self.id):
            raise ValueError(f"env id {self.id!r} must look like Name-vN (e.g. Faces-v0)")


@dataclass
class BuildContext:
    """What an algorithm's ``build`` gets to make its policy.

    Attributes:
        env_id: the cell's env id.
        env: the evaluation env (read its specs and ``observation_names``; do not step it).
        seed: the cell's seed.
        config: the algorithm's resolved config (defaults merged with the user's overrides).
        make_env: ``make_env(split=..., num_envs=..., seed=...)`` builds the same env on another
            split ("train" or "val"); tuning must use "val", never "test".
        protocol: the evaluation protocol (an ``EvalProtocol``); tuning sweeps play its budget
            fractions on validation traces.
        progress: whether training may show a progress bar.
    """

    env_id: str
    env: Any
    seed: int
    config: dict[str, Any]
    make_env: Callable[..., Any]
    protocol: Any = None
    progress: bool = False


@dataclass(frozen=True)
class AlgoEntry:
    """A registered policy or learning algorithm.

    Attributes:
        id: lower-case id (``all-robot``, ``a2c-lstm``).
        description: one line for ``offbench list``.
        build: ``build(ctx: BuildContext) -> policy`` (a tensordict module writing ``"action"``).
        train: for learning algorithms, ``train(ctx, policy, run_dir) -> dict`` trains the policy
            in place before evaluation (writing train.csv and weights into ``run_dir``) and returns
            a summary for run.json; None for fixed policies.
        stochastic: whether its actions are random (then it is reseeded per trial).
        privileged: whether it reads the ``"privileged"`` key (only the hindsight oracle may).
        defaults: default config values (overridable from the CLI and grid files).
        env_defaults: per-env overrides of ``defaults`` (``{env_id: {key: value}}``).
        presets: named sets of values selected by the config key ``preset``.
        wrap_env: ``wrap_env(env, policy) -> env`` adds what the policy needs around the env it
            acts in (e.g. recurrent-state primers); None for policies that need nothing.
    """

    id: str
    description: str
    build: Callable[[BuildContext], Any]
    train: Callable[[BuildContext, Any, Any], dict[str, Any]] | None = None
    stochastic: bool = False
    privileged: bool = False
    defaults: dict[str, Any] = field(default_factory=dict)
    env_defaults: dict[str, dict[str, Any]] = field(default_factory=dict)
    presets: dict[str, dict[str, Any]] = field(default_factory=dict)
    wrap_env: Callable[[Any, Any], Any] | None = None

    def __post_init__(self) -> None:
        if not _ALGO_ID.match(self.id):
            raise ValueError(f"algorithm id {self.id!r} must be lower-case, e.g. all-robot")

    @property
    def learns(self) -> bool:
        """Whether the pipeline trains this policy before evaluating it."""
        return self.train is not None


E = TypeVar("E", EnvEntry, AlgoEntry)


class Registry(Generic[E]):
    """Entries of one entry-point group, loaded on first use."""

    def __init__(self, group: str, kind: str, entry_type: type) -> None:
        self.group = group
        self.kind = kind
        self.entry_type = entry_type
        self._entries: dict[str, E] | None = None
        self._local: dict[str, E] = {}

    def _load(self) -> dict[str, E]:
        if self._entries is None:
            entries: dict[str, E] = {}
            for ep in sorted(entry_points(group=self.group), key=lambda e: e.name):
                if ep.name in entries:
                    # The same distribution can be visible twice (e.g. editable + build dir).
                    continue
                obj = ep.load()
                if not isinstance(obj, self.entry_type):
                    raise TypeError(
                        f"entry point {ep.name!r} in group {self.group!r} ({ep.value}) must be an "
                        f"{self.entry_type.__name__}, got {type(obj).__name__}"
                    )
                if obj.id != ep.name:
                    raise ValueError(
                        f"entry point {ep.name!r} ({ep.value}) registers an entry with id {obj.id!r}"
                    )
                entries[ep.name] = obj
            self._entries = entries
        return {**self._entries, **self._local}

    def reload(self) -> None:
        """Forget loaded entry points (after installing a plugin in a running process)."""
        self._entries = None

    def register(self, entry: E, *, replace: bool = False) -> E:
        """Add an entry in this process."""
        if not isinstance(entry, self.entry_type):
            raise TypeError(f"expected an {self.entry_type.__name__}, got {type(entry).__name__}")
        if entry.id in self._load() and not replace:
            raise ValueError(f"{self.kind} {entry.id!r} is already registered")
        self._local[entry.id] = entry
        return entry

    def unregister(self, entry_id: str) -> None:
        """Remove an entry added with :meth:`register`."""
        self._local.pop(entry_id, None)

    def ids(self) -> list[str]:
        """Registered ids, sorted."""
        return sorted(self._load())

    def get(self, entry_id: str) -> E:
        """The entry of an id.

        Raises:
            UnknownIdError: naming the close matches.
        """
        entries = self._load()
        if entry_id in entries:
            return entries[entry_id]
        lowered = {k.lower(): k for k in entries}
        close = difflib.get_close_matches(entry_id.lower(), list(lowered), n=3, cutoff=0.5)
        close = [lowered[c] for c in close]
        hint = f"; did you mean {', '.join(close)}?" if close else ""
        raise UnknownIdError(
            f"unknown {self.kind} {entry_id!r}{hint} (registered: {', '.join(sorted(entries))})"
        )

    def entries(self) -> list[E]:
        """All entries, sorted by id."""
        entries = self._load()
        return [entries[k] for k in sorted(entries)]


env_registry: Registry[EnvEntry] = Registry(ENV_GROUP, "env", EnvEntry)
algo_registry: Registry[AlgoEntry] = Registry(ALGO_GROUP, "algorithm", AlgoEntry)


def register_env(entry: EnvEntry, *, replace: bool = False) -> EnvEntry:
    """Register an env in this process (plugins use the ``offbench.envs`` entry points)."""
    return env_registry.register(entry, replace=replace)


def register_algorithm(entry: AlgoEntry, *, replace: bool = False) -> AlgoEntry:
    """Register an algorithm in this process (plugins use ``offbench.algorithms``)."""
    return algo_registry.register(entry, replace=replace)
