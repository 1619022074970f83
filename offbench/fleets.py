"""Fleet scenarios and fleet policies: their registries, and which registry a cell's ids live in.

A *fleet scenario* (``Lidar-Fleet-v0``) puts several robots on one uplink, every one of them
deciding; its env is a :class:`~offbench.envs.fleet.env.FleetEnv` with TorchRL's multi-agent
layout (an ``"agents"`` group of shape ``[num_envs, robots]``). A *fleet policy* reads and writes
that group. They register exactly as single-robot scenarios and policies do, with the same entry
classes (:class:`~offbench.contract.EnvEntry`, :class:`~offbench.contract.AlgoEntry`), in their own
entry-point groups, ``offbench.fleet_envs`` and ``offbench.fleet_algorithms``:

    [project.entry-points."offbench.fleet_algorithms"]
    my-fleet-policy = "my_package.fleet:MY_FLEET_POLICY"

so a fleet policy's id lives beside, not among, the single-robot ids: ``all-robot`` is the robots
alone on a fleet scenario and the robot alone on a single-robot one. A grid may mix both kinds of
scenario; each cell's ids are looked up in the registries of its scenario's kind
(:func:`algos_for`), and ``algos = "all"`` means every policy of that kind.

The references of a fleet's score are ``all-robot`` (0) and ``bound`` (1, an upper bound on the
fleet's hindsight optimum: no exact joint optimum is tractable beyond tiny fleets).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from offbench.contract import RESERVED_ENV_OPTIONS, SPLITS, AlgoEntry, EnvEntry
from offbench.options import OptionError, validate_options
from offbench.registry import Registry, UnknownIdError, algo_registry, env_registry

__all__ = [
    "fleet_env_registry",
    "fleet_algo_registry",
    "FLEET_ENV_GROUP",
    "FLEET_ALGO_GROUP",
    "FLEET_REFERENCE_IDS",
    "is_fleet",
    "algos_for",
    "envs_for",
    "kind_of",
    "make_fleet_env",
    "check_fleet_env_options",
    "get_env_entry",
    "get_algo_entry",
]

FLEET_ENV_GROUP = "offbench.fleet_envs"
FLEET_ALGO_GROUP = "offbench.fleet_algorithms"
#: The two fleet policies every fleet score is computed against: the robots alone (0) and the
#: bound on the fleet's hindsight optimum (1).
FLEET_REFERENCE_IDS = ("all-robot", "bound")

fleet_env_registry: Registry[EnvEntry] = Registry(FLEET_ENV_GROUP, "fleet env", EnvEntry)
fleet_algo_registry: Registry[AlgoEntry] = Registry(FLEET_ALGO_GROUP, "fleet policy", AlgoEntry)


def is_fleet(env_id: str) -> bool:
    """Whether ``env_id`` is a registered fleet scenario (a single-robot or unknown id is not)."""
    return env_id in fleet_env_registry.ids()


def kind_of(env_id: str) -> str:
    """``"fleet"`` or ``"single-robot"``: the kind of scenario ``env_id`` is."""
    return "fleet" if is_fleet(env_id) else "single-robot"


def envs_for(env_id: str) -> Registry:
    """The registry ``env_id`` lives in (the single-robot one for an unknown id, whose lookup then
    fails with suggestions from both kinds)."""
    return fleet_env_registry if is_fleet(env_id) else env_registry


def algos_for(env_id: str) -> Registry:
    """The registry of the policies that can run on ``env_id``."""
    return fleet_algo_registry if is_fleet(env_id) else algo_registry


def get_env_entry(env_id: str) -> EnvEntry:
    """The entry of a scenario of either kind.

    Raises:
        UnknownIdError: for an id of neither kind, with close matches of both.
    """
    if is_fleet(env_id):
        return fleet_env_registry.get(env_id)
    try:
        return env_registry.get(env_id)
    except UnknownIdError:
        import difflib

        known = env_registry.ids() + fleet_env_registry.ids()
        close = difflib.get_close_matches(env_id, known, n=3)
        hint = f"; did you mean {', '.join(close)}?" if close else f"; known envs: {', '.join(known)}"
        raise UnknownIdError(f"unknown env {env_id!r}{hint}") from None


def get_algo_entry(env_id: str, algo: str) -> AlgoEntry:
    """The entry of policy ``algo`` for scenario ``env_id``'s kind.

    Raises:
        UnknownIdError: for an id not registered for that kind; a single-robot id asked for on a
            fleet (or the other way round) says so and lists the policies of the right kind.
    """
    registry = algos_for(env_id)
    if algo in registry.ids() or algo in registry.broken():
        return registry.get(algo)
    other = algo_registry if registry is fleet_algo_registry else fleet_algo_registry
    if algo in other.ids():
        mine = "fleet" if registry is fleet_algo_registry else "single-robot"
        theirs = "single-robot" if mine == "fleet" else "fleet"
        raise UnknownIdError(
            f"{algo!r} is a {theirs} policy and {env_id} is a {mine} scenario; its policies are "
            f"{', '.join(registry.ids()) or 'none'}"
        )
    return registry.get(algo)


def check_fleet_env_options(env_id: str, options: Mapping[str, Any]) -> dict[str, Any]:
    """A fleet scenario's options, checked against its declaration and normalised.

    Raises:
        UnknownIdError: for an unknown fleet env id.
        OptionError: for an unknown, reserved or mistyped option (one line).
    """
    entry = fleet_env_registry.get(env_id)
    schema = entry.option_schema()
    if schema is None:
        reserved = sorted(set(options) & set(RESERVED_ENV_OPTIONS))
        if reserved:
            raise OptionError(f"{env_id}: {reserved[0]!r} cannot be set as an option: "
                              f"{RESERVED_ENV_OPTIONS[reserved[0]]}")
        return dict(options)
    return validate_options(schema, options, env_id, reserved=RESERVED_ENV_OPTIONS)


def make_fleet_env(env_id: str, *, num_envs: int = 1, seed: int = 0, split: str = "test", **options: Any) -> Any:
    """Build a registered fleet scenario's env (a :class:`~offbench.envs.fleet.env.FleetEnv`).

    Raises:
        UnknownIdError: for an unknown fleet env id.
        OptionError: for an option the scenario does not take.
        ValueError: for a bad split or batch size.
    """
    entry = fleet_env_registry.get(env_id)
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; choose one of {', '.join(SPLITS)}")
    if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
        raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
    checked = check_fleet_env_options(env_id, options)
    return entry.make(num_envs=num_envs, seed=seed, split=split, **checked)
