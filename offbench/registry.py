"""Registries of envs and algorithms, filled from entry points.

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

import ast
import difflib
import functools
import hashlib
import importlib.util
import inspect
import os
import re
import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from importlib.metadata import EntryPoint, entry_points
from typing import Any, Generic, TypeVar

from offbench.options import Option, infer_options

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
]

ENV_GROUP = "offbench.envs"
ALGO_GROUP = "offbench.algorithms"
#: The distribution whose entries are the built-ins.
BUILTIN_DISTRIBUTION = "offbench"
#: The two policies every normalised score is computed against; they can never be replaced.
REFERENCE_IDS = ("all-robot", "oracle")
_ENV_ID = re.compile(r"^[A-Za-z][A-Za-z0-9_.-]*-v\d+$")
_ALGO_ID = re.compile(r"^[a-z][a-z0-9_.-]*$")
#: The splits every scenario has: training traces, validation traces (for tuning) and test
#: traces (the evaluation protocol), from disjoint data.
SPLITS = ("train", "val", "test")

#: Arguments of ``EnvEntry.make`` that offbench sets itself, with the reason (never options).
RESERVED_ENV_OPTIONS = {
    "num_envs": "offbench sets the batch size (the protocol decides it)",
    "seed": "the cell's seed sets it (--seeds)",
    "split": "offbench picks the split (test for evaluation, val for tuning, train for training)",
    "privileged": "only the oracle's env has the privileged key, and offbench decides that",
}


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__


class UnknownIdError(KeyError):
    """An id that is not registered; the message lists the close matches."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0])


class BrokenEntryError(LookupError):
    """A requested id whose entry point could not be loaded or was refused (one-line reason)."""


class RegistrationError(ValueError):
    """An entry that cannot be registered (invalid, or its id is taken)."""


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
        """SHA-256 of the source of the defining module and of every module of its own top-level
        package that it imports, directly or through others (None if the module has no file), so
        that an edited plugin, or an edited helper module of an entry, is noticed even when the
        version did not change (see :func:`source_digest`)."""
        return source_digest(self.module)

    def to_dict(self) -> dict[str, Any]:
        """Plain-dict form (run.json, resume fingerprints)."""
        return {"distribution": self.distribution, "version": self.version, "module": self.module}


def _spec_without_importing(name: str) -> Any:
    """``importlib.util.find_spec(name)`` where that runs no code (a top-level name, or one whose
    parent package is already imported), else None."""
    parent = name.rpartition(".")[0]
    if parent and parent not in sys.modules:
        return None
    try:
        return importlib.util.find_spec(name)
    except (ImportError, ValueError):
        return None


def _package_folders(package: str) -> list[str]:
    """The folders a package's submodules live in, found without importing anything."""
    loaded = sys.modules.get(package)
    if loaded is not None:
        return [str(folder) for folder in getattr(loaded, "__path__", None) or ()]
    parent, _, name = package.rpartition(".")
    if not parent or parent in sys.modules:
        spec = _spec_without_importing(package)
        return list(getattr(spec, "submodule_search_locations", None) or ())
    return [folder for base in _package_folders(parent) for folder in [os.path.join(base, name)]
            if os.path.isfile(os.path.join(folder, "__init__.py"))]


def _source_file(module: str) -> str | None:
    """The ``.py`` file of ``module``, found without running any code (so that reading
    ``from pkg.helper import VALUE`` never imports ``pkg.helper``): a loaded module's own file,
    else its import spec where finding that imports nothing, else a file in its package's
    folders."""
    loaded = sys.modules.get(module)
    parent, _, name = module.rpartition(".")
    if loaded is not None:
        origin = getattr(getattr(loaded, "__spec__", None), "origin", None) or getattr(loaded, "__file__", None)
    elif not parent or parent in sys.modules:
        origin = getattr(_spec_without_importing(module), "origin", None)
    elif name.isidentifier():
        candidates = (os.path.join(folder, *parts) for folder in _package_folders(parent)
                      for parts in ((name + ".py",), (name, "__init__.py")))
        origin = next((path for path in candidates if os.path.isfile(path)), None)
    else:
        origin = None
    if not isinstance(origin, str) or not origin.endswith(".py"):
        return None
    return origin


#: An import statement: ``import a.b`` or ``from .x import (y, z)``, possibly indented (inside a
#: function) and spread over parenthesised lines.
_IMPORT_STATEMENT = re.compile(rb"^[ \t]*(?:from[ \t]+[\w.]+[ \t]+import[ \t]+(?:\([^)]*\)|[^\n]*)|import[ \t]+[^\n]*)", re.M)
#: Import forms the statement pattern does not capture whole: a backslash continuation, or an
#: import after ``:`` or ``;`` on one line (``if x: import y``). Files with one are parsed whole.
_UNUSUAL_IMPORT = re.compile(rb"^[ \t]*(?:from|import)[ \t][^\n]*\\\r?$|[:;][ \t]*(?:from[ \t]+[\w.]+[ \t]+)?import[ \t]", re.M)


def _import_nodes(source: bytes) -> list[ast.stmt]:
    """The import statements of a file, read without running it.

    Each statement the pattern finds is parsed on its own (parsing whole files made
    fingerprinting a grid's entries take half a second); a file with an import form the pattern
    does not capture whole, or a statement that does not parse alone, is parsed whole instead
    (a line of a docstring that reads like an import also sends its file there).
    """
    nodes: list[ast.stmt] = []
    whole = _UNUSUAL_IMPORT.search(source) is not None
    if not whole:
        for match in _IMPORT_STATEMENT.finditer(source):
            try:
                nodes.extend(ast.parse(match.group(0).strip()).body)
            except (SyntaxError, ValueError):
                whole = True
                break
    if whole:
        try:
            tree = ast.parse(source)
        except (SyntaxError, ValueError):  # a file Python cannot compile: its bytes still count
            return nodes
        nodes = [node for node in ast.walk(tree) if isinstance(node, (ast.Import, ast.ImportFrom))]
    return nodes


def _imported_modules(module: str, path: str, source: bytes) -> set[str]:
    """Absolute names of the modules ``module``'s source imports (anywhere in the file)."""
    package = module if path.endswith("__init__.py") else module.rpartition(".")[0]
    names: set[str] = set()
    for node in _import_nodes(source):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            try:
                base = importlib.util.resolve_name("." * node.level + (node.module or ""), package) \
                    if node.level else (node.module or "")
            except (ImportError, ValueError):
                continue
            names.add(base)
            # "from pkg import name" may name a submodule (resolved by path, never imported).
            names.update(f"{base}.{alias.name}" for alias in node.names if alias.name != "*")
    return {name for name in names if name}


_IMPORTS: dict[tuple[str, str, bytes], frozenset[str]] = {}


def _read_source(module: str, path: str) -> tuple[bytes, frozenset[str]] | None:
    """A source file's bytes (read every time: an edit is never missed, whatever the file
    system's timestamps) and the modules it imports (parsed once per content)."""
    try:
        with open(path, "rb") as handle:
            source = handle.read()
    except OSError:
        return None
    key = (module, path, hashlib.blake2b(source, digest_size=16).digest())
    imports = _IMPORTS.get(key)
    if imports is None:
        imports = _IMPORTS[key] = frozenset(_imported_modules(module, path, source))
    return source, imports


def source_digest(module: str) -> str | None:
    """SHA-256 over the source files of ``module`` and of the modules of its top-level package
    that it imports, transitively (each file's module name and bytes, in name order).

    Imports are read statically (``import``/``from ... import`` anywhere in a file, function
    bodies included), so the digest covers a learner's shared helpers and networks as well as
    its own file. Modules outside the top-level package (torch, TorchRL, ...) are covered by the
    library versions of the fingerprint instead. None if ``module`` has no source file.
    """
    top = module.split(".")[0]
    root = _source_file(module)
    if root is None:
        return None
    seen: dict[str, bytes] = {}
    pending = [module]
    while pending:
        name = pending.pop()
        if name in seen:
            continue
        path = _source_file(name)
        read = _read_source(name, path) if path is not None else None
        if read is None:
            continue
        source, imports = read
        seen[name] = source
        for imported in imports:
            if (imported == top or imported.startswith(top + ".")) and imported not in seen:
                pending.append(imported)
    digest = hashlib.sha256()
    for name in sorted(seen):
        digest.update(f"{name}|{len(seen[name])}|".encode())
        digest.update(seen[name])
    return digest.hexdigest()


@dataclass(frozen=True)
class EnvEntry:
    """A registered scenario.

    Attributes:
        id: versioned id, ``Name-vN`` (changing behaviour bumps N).
        description: one line for ``offbench list``.
        make: ``make(*, num_envs, seed, split, **options) -> EnvBase`` (usually an
            :class:`~offbench.envs.offload.OffloadEnv`).
        options: the options ``make`` takes besides ``num_envs``, ``seed`` and ``split``, declared
            as :class:`~offbench.options.Option` (types, ranges, choices). Declaring them is
            expected: offbench then checks every ``--env-opt`` before any work starts. Without a
            declaration they are read off ``make``'s signature (types from the defaults), and a
            ``make(**options)`` that takes anything is checked by building the env once.
    """

    id: str
    description: str
    make: Callable[..., Any]
    options: Mapping[str, Option] | None = None

    def option_schema(self) -> dict[str, Option] | None:
        """The declared options, else those read off ``make``'s signature; None when ``make``
        takes ``**options`` without a declaration (then only building the env can check them)."""
        if self.options is not None:
            return dict(self.options)
        params = inspect.signature(self.make).parameters
        if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
            return None
        schema: dict[str, Option] = {}
        for name, param in params.items():
            if name in RESERVED_ENV_OPTIONS or param.kind not in (
                inspect.Parameter.KEYWORD_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD
            ):
                continue
            default = None if param.default is inspect.Parameter.empty else param.default
            option = infer_options({name: default})[name]
            # A signature says the kind, not the range: keep the kind only.
            schema[name] = Option(option.kind, default=default, nullable=default is None,
                                  min_length=0 if option.element_kind else 1)
        return schema

    def __post_init__(self) -> None:
        if not isinstance(self.id, str) or not _ENV_ID.match(self.id):
            raise RegistrationError(f"env id {self.id!r} must look like Name-vN (e.g. Faces-v0)")
        if not callable(self.make):
            raise RegistrationError(f"env {self.id!r}: make must be callable")
        _check_option_schema(self.id, self.options, env=True)


@dataclass
class BuildContext:
    """What an algorithm's ``build`` and ``train`` get to make and train a policy.

    Attributes:
        env_id: the cell's env id.
        env: the evaluation env, on the test split (read its specs, ``observation_names`` and
            ``horizon``; never step it, never tune on it).
        seed: the cell's seed (the pipeline has also seeded torch's global generator with it).
        config: the algorithm's resolved config: ``AlgoEntry.defaults``, then the env's
            ``env_defaults``, then the preset, then the user's options (``--algo-opt``, a grid
            file's ``[algo_options.<id>]`` and, for learners, the training budget).
        make_env: ``make_env(split=..., num_envs=..., seed=..., **options)`` builds the cell's
            scenario (with the cell's options) on another split: ``"val"`` for tuning, ``"train"``
            for training. Asking for a split the entry did not declare in ``AlgoEntry.splits``
            fails, and ``"test"`` is never available here.
        protocol: the evaluation protocol (an ``EvalProtocol``); a tuning sweep plays its budget
            fractions on validation traces.
        progress: whether training may show a progress bar.
        entry: the algorithm's own registry entry.
    """

    env_id: str
    env: Any
    seed: int
    config: dict[str, Any]
    make_env: Callable[..., Any]
    protocol: Any = None
    progress: bool = False
    entry: Any = None


@dataclass(frozen=True)
class AlgoEntry:
    """A registered policy or learning algorithm.

    Attributes:
        id: lower-case id (``all-robot``, ``a2c-lstm``).
        description: one line for ``offbench list``.
        build: ``build(ctx: BuildContext) -> policy``: a tensordict module that reads
            ``"observation"`` and ``"action_mask"`` and writes ``"action"``, an int64 tensor of
            shape ``[num_envs]`` with values 0..3. A policy may record what tuning chose as a
            JSON-serialisable ``policy.tuning`` attribute; run.json stores it.
        train: for learning algorithms, ``train(ctx, policy, run_dir) -> dict`` trains the policy
            in place before evaluation (writing train.csv and weights into ``run_dir``) and returns
            a summary for run.json; None for fixed policies.
        stochastic: whether its actions are random. A stochastic entry needs ``reseed``.
        reseed: ``reseed(policy, seed)`` restarts the policy's own random stream; the pipeline
            calls it before every evaluation trial with a seed derived from the cell's seed.
        privileged: whether it reads the ``"privileged"`` key (only the hindsight oracle may).
        defaults: default config values (overridable from the CLI and grid files).
        env_defaults: per-env overrides of ``defaults`` (``{env_id: {key: value}}``).
        presets: named sets of values selected by the config key ``preset``.
        options: declarations of the config keys (types, ranges); keys not declared get an option
            inferred from their default (:func:`~offbench.options.infer_options`).
        wrap_env: ``wrap_env(env, policy) -> env`` adds what the policy needs around the env it
            acts in (e.g. recurrent-state primers); None for policies that need nothing.
        load: ``load(policy, run_dir) -> dict`` loads the weights ``train`` saved into
            ``run_dir`` (``offbench evaluate`` uses it); None when the policy has no weights.
        splits: the splits ``build`` and ``train`` read through ``ctx.make_env`` (besides the test
            env in ``ctx.env``): ``()`` for none, ``("val",)`` for a policy tuned on validation
            traces, ``("train",)`` for a learner. They are validated before any work starts and
            fingerprinted for resume. None (the default for plugins) means train and val.
        sweep_size: ``sweep_size(config) -> int``: how many candidates the policy's tuning sweep
            plays; a sweep over 1,000 candidates needs the user's confirmation (``--yes``).
        quick_frames: the learner's **quick** training budget in frames (``--quick`` and the
            default benchmark), chosen so that it trains in about a minute on one core and is
            seeded like the full budget; None: :data:`offbench.grid.QUICK_TRAIN` (250,000).
    """

    id: str
    description: str
    build: Callable[[BuildContext], Any]
    train: Callable[[BuildContext, Any, Any], dict[str, Any]] | None = None
    stochastic: bool = False
    reseed: Callable[[Any, int], None] | None = None
    privileged: bool = False
    defaults: dict[str, Any] = field(default_factory=dict)
    env_defaults: dict[str, dict[str, Any]] = field(default_factory=dict)
    presets: dict[str, dict[str, Any]] = field(default_factory=dict)
    options: Mapping[str, Option] | None = None
    wrap_env: Callable[[Any, Any], Any] | None = None
    load: Callable[[Any, Any], dict[str, Any]] | None = None
    splits: tuple[str, ...] | None = None
    sweep_size: Callable[[dict[str, Any]], int] | None = None
    quick_frames: int | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.id, str) or not _ALGO_ID.match(self.id):
            raise RegistrationError(f"algorithm id {self.id!r} must be lower-case, e.g. all-robot")
        if not callable(self.build):
            raise RegistrationError(f"algorithm {self.id!r}: build must be callable")
        if self.stochastic and self.reseed is None:
            raise RegistrationError(
                f"algorithm {self.id!r} is stochastic=True but has no reseed: give "
                "reseed=lambda policy, seed: ... so that every trial is seeded (results would "
                "otherwise depend on the process's global random state)"
            )
        if self.splits is not None:
            bad = [s for s in self.splits if s not in ("train", "val")]
            if bad:
                raise RegistrationError(
                    f"algorithm {self.id!r}: splits may name 'train' and 'val' only, got {bad}"
                )
            object.__setattr__(self, "splits", tuple(self.splits))
        if self.quick_frames is not None:
            if self.train is None:
                raise RegistrationError(f"algorithm {self.id!r}: quick_frames is for learners (it has no train)")
            if isinstance(self.quick_frames, bool) or not isinstance(self.quick_frames, int) or self.quick_frames < 1:
                raise RegistrationError(
                    f"algorithm {self.id!r}: quick_frames must be a positive int, got {self.quick_frames!r}"
                )
        _check_option_schema(self.id, self.options, env=False)
        unknown = sorted(set(self.options or {}) - set(self.defaults))
        if unknown:
            raise RegistrationError(
                f"algorithm {self.id!r} declares options without a default: {', '.join(unknown)}"
            )

    @property
    def learns(self) -> bool:
        """Whether the pipeline trains this policy before evaluating it."""
        return self.train is not None

    @property
    def used_splits(self) -> tuple[str, ...]:
        """The splits besides test that the policy reads (``splits``, or train and val)."""
        return ("train", "val") if self.splits is None else self.splits

    def option_schema(self) -> dict[str, Option]:
        """Every config key with its declaration (declared ones, the rest inferred)."""
        schema = infer_options(self.defaults)
        if "preset" in self.defaults and self.presets:
            schema["preset"] = Option("str", default=self.defaults["preset"], choices=tuple(sorted(self.presets)))
        if "frames" in self.defaults:
            schema["frames"] = Option("int", default=self.defaults["frames"], low=1, doc="training frames")
        if "time_limit" in self.defaults:
            schema["time_limit"] = Option(
                "float", default=self.defaults["time_limit"], low=0.0, low_open=True, nullable=True,
                doc="training seconds at most (a safety cap)",
            )
        schema.update(self.options or {})
        return schema


def _check_option_schema(owner: str, options: Mapping[str, Option] | None, *, env: bool) -> None:
    if options is None:
        return
    for name, option in options.items():
        if not isinstance(option, Option):
            raise RegistrationError(f"{owner}: option {name!r} must be an offbench.options.Option")
    reserved = {"num_envs", "seed", "split"} & set(options)
    if reserved and env:
        raise RegistrationError(f"{owner}: {', '.join(sorted(reserved))} are set by offbench, not options")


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
                broken[name] = f"cannot load {ep.value} ({source}): {_one_line(exc)}"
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
