"""Registries of envs and algorithms, filled from entry points: the loader.

The entries themselves (:class:`~offbench.contract.EnvEntry`, :class:`~offbench.contract.AlgoEntry`)
are the plugin contract of :mod:`offbench.contract`; the digests of their code that resume
compares are :mod:`offbench.provenance`'s.

Built-ins and plugins register the same way: a distribution declares an entry point in the group
``offbench.envs`` (an :class:`EnvEntry`) or ``offbench.algorithms`` (an :class:`AlgoEntry`), named
by the registry id. For quick experiments, :func:`register_env` / :func:`register_algorithm` add an
entry in-process.

Trust rules, so that a plugin can never change a number without a word:

* An id is registered once. A plugin id that clashes with one of offbench's own is refused (the
  built-in stays, and ``offbench list`` and ``offbench run`` say so, naming both sources); an id
  that two plugins both register is refused for both (offbench does not guess which is meant).
  The references of the normalised score, ``all-robot`` and ``oracle``, are built-ins and so can
  never be replaced. In-process registration of an id that exists is an error.
* A broken entry point (its module does not import, the object is not an entry, its id does not
  match the entry point's name) does not block anything that does not need it: it is listed as
  broken with a one-line reason, and only a request for that id fails.
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass
from importlib.metadata import EntryPoint, entry_points
from typing import Any, Generic, TypeVar

# The contract's names are importable from here too (plugins written before offbench.contract
# existed import them from offbench.registry).
from offbench.contract import (
    REFERENCE_IDS,
    RESERVED_ENV_OPTIONS,
    SPLITS,
    AlgoEntry,
    BuildContext,
    EnvEntry,
    RegistrationError,
)
from offbench.errors import one_line
from offbench.provenance import code_digest, source_digest

__all__ = [
    "EnvEntry",
    "AlgoEntry",
    "BuildContext",
    "EntrySource",
    "UnknownIdError",
    "BrokenEntryError",
    "RegistrationError",
    "env_registry",
    "algo_registry",
    "register_env",
    "register_algorithm",
    "REFERENCE_IDS",
    "SPLITS",
    "RESERVED_ENV_OPTIONS",
    "source_digest",
]

ENV_GROUP = "offbench.envs"
ALGO_GROUP = "offbench.algorithms"
#: The distribution whose entries are the built-ins.
BUILTIN_DISTRIBUTION = "offbench"


class UnknownIdError(KeyError):
    """An id that is not registered; the message lists the close matches."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0])


class BrokenEntryError(LookupError):
    """A requested id whose entry point could not be loaded or was refused (one-line reason)."""


@dataclass(frozen=True)
class EntrySource:
    """Where a registered entry comes from.

    Attributes:
        distribution: the installed distribution that declares it (``"offbench"`` for the
            built-ins), or ``"in-process"`` for :func:`register_env` / :func:`register_algorithm`.
        version: that distribution's version (``""`` in-process).
        module: the module that defines the entry object.
    """

    distribution: str
    version: str
    module: str

    def __str__(self) -> str:
        return f"{self.distribution} {self.version}".strip()

    @property
    def builtin(self) -> bool:
        """Whether this is one of offbench's own entries."""
        return self.distribution == BUILTIN_DISTRIBUTION

    def code_digest(self) -> str | None:
        """The digest of the code behind the entry (None if its module has no file): its defining
        module, every module of its own top-level package that it imports, directly or through
        others, and the harness modules every result goes through, so that an edited plugin, an
        edited helper module of an entry or an edited evaluation is noticed even when the version
        did not change (see :func:`offbench.provenance.code_digest`)."""
        return code_digest(self.module)

    def to_dict(self) -> dict[str, Any]:
        """Plain-dict form (run.json, resume fingerprints)."""
        return {"distribution": self.distribution, "version": self.version, "module": self.module}


E = TypeVar("E", EnvEntry, AlgoEntry)


def _entry_source(ep: EntryPoint) -> EntrySource:
    dist = getattr(ep, "dist", None)
    name = getattr(dist, "name", None) or (dist.metadata["Name"] if dist is not None else None)
    version = getattr(dist, "version", "") if dist is not None else ""
    return EntrySource(str(name or "unknown"), str(version or ""), ep.module)


class Registry(Generic[E]):
    """Entries of one entry-point group, loaded on first use."""

    def __init__(self, group: str, kind: str, entry_type: type) -> None:
        self.group = group
        self.kind = kind
        self.entry_type = entry_type
        self._entries: dict[str, E] | None = None
        self._sources: dict[str, EntrySource] = {}
        self._broken: dict[str, str] = {}
        self._refused: list[str] = []
        self._local: dict[str, E] = {}
        self._local_sources: dict[str, EntrySource] = {}

    # ------------------------------------------------------------------ loading
    def _load(self) -> dict[str, E]:
        if self._entries is None:
            self._scan()
        assert self._entries is not None
        return {**self._entries, **self._local}

    def _scan(self) -> None:
        by_name: dict[str, list[tuple[EntryPoint, EntrySource]]] = {}
        for ep in entry_points(group=self.group):
            source = _entry_source(ep)
            candidates = by_name.setdefault(ep.name, [])
            # The same distribution can be visible twice (an editable install and a build dir).
            if all(s.distribution != source.distribution for _, s in candidates):
                candidates.append((ep, source))
        entries: dict[str, E] = {}
        sources: dict[str, EntrySource] = {}
        broken: dict[str, str] = {}
        refused: list[str] = []
        for name in sorted(by_name):
            candidates = sorted(by_name[name], key=lambda c: (not c[1].builtin, c[1].distribution))
            if len(candidates) > 1:
                first = candidates[0][1]
                if first.builtin:
                    for _, other in candidates[1:]:
                        refused.append(
                            f"{self.kind} id {name!r} from {other} clashes with {first}: the plugin's "
                            "entry is ignored"
                        )
                    candidates = candidates[:1]
                else:
                    owners = " and ".join(str(s) for _, s in candidates)
                    broken[name] = f"id {name!r} is registered by both {owners}; uninstall one of them"
                    continue
            ep, source = candidates[0]
            try:
                obj = ep.load()
            except Exception as exc:  # a plugin's import error must not block anything else
                broken[name] = f"cannot load {ep.value} ({source}): {one_line(exc)}"
                continue
            if not isinstance(obj, self.entry_type):
                broken[name] = (
                    f"{ep.value} ({source}) must be an {self.entry_type.__name__}, got {type(obj).__name__}"
                )
                continue
            if obj.id != name:
                broken[name] = f"entry point {name!r} ({ep.value}, {source}) holds an entry with id {obj.id!r}"
                continue
            if getattr(obj, "privileged", False) and not source.builtin:
                broken[name] = f"{ep.value} ({source}) asks for privileged=True: only offbench's own oracle may read the privileged key"
                continue
            entries[name] = obj
            sources[name] = source
        self._entries, self._sources, self._broken, self._refused = entries, sources, broken, refused

    def reload(self) -> None:
        """Forget loaded entry points (after installing a plugin in a running process)."""
        self._entries = None

    # ------------------------------------------------------------- registration
    def register(self, entry: E) -> E:
        """Add an entry in this process.

        Raises:
            RegistrationError: if it is not an entry of this registry or its id is taken.
        """
        if not isinstance(entry, self.entry_type):
            raise RegistrationError(f"expected an {self.entry_type.__name__}, got {type(entry).__name__}")
        entries = self._load()
        if entry.id in entries or entry.id in self._broken:
            owner = self.source(entry.id) if entry.id in entries else "a broken entry point"
            raise RegistrationError(
                f"{self.kind} id {entry.id!r} from this process clashes with {owner}: it is already registered"
            )
        if getattr(entry, "privileged", False):
            raise RegistrationError(
                f"{self.kind} {entry.id!r} asks for privileged=True: only offbench's own oracle may read the privileged key"
            )
        module = getattr(entry.build if isinstance(entry, AlgoEntry) else entry.make, "__module__", "") or ""
        self._local[entry.id] = entry
        self._local_sources[entry.id] = EntrySource("in-process", "", module)
        return entry

    def unregister(self, entry_id: str) -> None:
        """Remove an entry added with :meth:`register` (entry points cannot be removed)."""
        self._local.pop(entry_id, None)
        self._local_sources.pop(entry_id, None)

    # ------------------------------------------------------------------ queries
    def ids(self) -> list[str]:
        """Ids of the working entries, sorted (broken ones are left out: see :meth:`broken`)."""
        return sorted(self._load())

    def broken(self) -> dict[str, str]:
        """Ids whose entry point could not be used, with the one-line reason."""
        self._load()
        return dict(self._broken)

    def refused(self) -> list[str]:
        """One line per plugin entry that was ignored because a built-in has its id."""
        self._load()
        return list(self._refused)

    def source(self, entry_id: str) -> EntrySource:
        """Where a registered entry comes from."""
        self.get(entry_id)
        return self._local_sources.get(entry_id) or self._sources[entry_id]

    def get(self, entry_id: str) -> E:
        """The entry of an id.

        Raises:
            BrokenEntryError: for an id whose entry point is broken (the reason in one line).
            UnknownIdError: naming the close matches.
        """
        entries = self._load()
        if entry_id in entries:
            return entries[entry_id]
        if entry_id in self._broken:
            raise BrokenEntryError(f"{self.kind} {entry_id!r} is broken: {self._broken[entry_id]}")
        known = list(entries) + list(self._broken)
        lowered = {k.lower(): k for k in known}
        close = difflib.get_close_matches(str(entry_id).lower(), list(lowered), n=3, cutoff=0.5)
        close = [lowered[c] for c in close]
        hint = f"; did you mean {', '.join(close)}?" if close else ""
        raise UnknownIdError(
            f"unknown {self.kind} {entry_id!r}{hint} (registered: {', '.join(sorted(entries))})"
        )

    def entries(self) -> list[E]:
        """All working entries, sorted by id."""
        entries = self._load()
        return [entries[k] for k in sorted(entries)]


env_registry: Registry[EnvEntry] = Registry(ENV_GROUP, "env", EnvEntry)
algo_registry: Registry[AlgoEntry] = Registry(ALGO_GROUP, "algorithm", AlgoEntry)


def register_env(entry: EnvEntry) -> EnvEntry:
    """Register an env in this process (plugins use the ``offbench.envs`` entry points).

    Raises:
        RegistrationError: if the id is already registered.
    """
    return env_registry.register(entry)


def register_algorithm(entry: AlgoEntry) -> AlgoEntry:
    """Register an algorithm in this process (plugins use ``offbench.algorithms``).

    Raises:
        RegistrationError: if the id is already registered (``all-robot`` and ``oracle``, the
            references of the score, always are).
    """
    return algo_registry.register(entry)
