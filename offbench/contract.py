"""The contract between offbench and its plugins: what a scenario or a policy registers.

A plugin (and every built-in: they register the same way) imports from here only:
:class:`EnvEntry` for a scenario, :class:`AlgoEntry` for a policy or learner, the
:class:`BuildContext` its ``build`` and ``train`` receive, :class:`~offbench.options.Option` to
declare its options, and :data:`SPLITS`. An entry checks itself when it is made, so a malformed one
is refused (:class:`RegistrationError`) before it is ever registered. Loading entries from entry
points is :mod:`offbench.registry`'s job, and fingerprinting their code :mod:`offbench.provenance`'s.
"""

from __future__ import annotations

import inspect
import math
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from offbench.options import Option, infer_options

__all__ = [
    "EnvEntry",
    "AlgoEntry",
    "BuildContext",
    "Option",
    "RegistrationError",
    "SPLITS",
    "RESERVED_ENV_OPTIONS",
    "REFERENCE_IDS",
]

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


class RegistrationError(ValueError):
    """An entry that cannot be registered (invalid, or its id is taken)."""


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
        frames_per_second: a learner's expected training speed with one torch thread, for the
            first estimate of a run's time left and for the order cells start in (longest first);
            a run refines it from the speed it measures. None: 10,000. It changes no result.
        seed_invariant: whether its episodes table is the same on every cell seed but for the
            seed column: a deterministic policy (not stochastic, not learning) whose build uses no
            random draw seeded by the cell (a fit or sweep with a fixed seed of its own is fine).
            A grid then evaluates it once per env and options, on its lowest seed, and gives each
            other seed a copy of that table (run.json says ``shared_from``). False (the default)
            runs every seed; a built-in entry's claim is checked by a test on every scenario.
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
    frames_per_second: float | None = None
    seed_invariant: bool = False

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
        if not isinstance(self.seed_invariant, bool):
            raise RegistrationError(f"algorithm {self.id!r}: seed_invariant must be True or False")
        if self.seed_invariant and (self.stochastic or self.train is not None):
            raise RegistrationError(
                f"algorithm {self.id!r}: seed_invariant=True is for deterministic fixed policies, but it "
                + ("is stochastic" if self.stochastic else "learns (its weights depend on the seed)")
            )
        if self.splits is not None:
            bad = [s for s in self.splits if s not in ("train", "val")]
            if bad:
                raise RegistrationError(
                    f"algorithm {self.id!r}: splits may name 'train' and 'val' only, got {bad}"
                )
            object.__setattr__(self, "splits", tuple(self.splits))
        if self.frames_per_second is not None and not (
            isinstance(self.frames_per_second, (int, float)) and not isinstance(self.frames_per_second, bool)
            and math.isfinite(self.frames_per_second) and self.frames_per_second > 0
        ):
            raise RegistrationError(f"algorithm {self.id!r}: frames_per_second must be a positive number, "
                                    f"not {self.frames_per_second!r}")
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
