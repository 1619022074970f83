"""Building envs and resolving algorithm configs from the registries, with every option checked.

These are the only doors from a user's options to a scenario's ``make`` and an algorithm's
config, so every ``--env-opt`` and ``--algo-opt`` (and every grid-file option) passes the same
typed checks of :mod:`offbench.options` before any work starts.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from offbench.contract import RESERVED_ENV_OPTIONS, SPLITS, AlgoEntry
from offbench.options import OptionError, validate_options
from offbench.registry import env_registry

__all__ = ["make_env", "check_env_options", "resolve_algo_config", "SPLITS"]


def check_env_options(env_id: str, options: Mapping[str, Any]) -> dict[str, Any]:
    """A scenario's options, checked against its declaration and normalised.

    Options of a scenario whose ``make(**options)`` takes anything and declares nothing are
    returned as given; building the env (:func:`make_env`) checks them.

    Raises:
        UnknownIdError: for an unknown env id.
        OptionError: for an unknown, reserved or mistyped option (one line).
    """
    entry = env_registry.get(env_id)
    schema = entry.option_schema()
    if schema is None:
        reserved = sorted(set(options) & set(RESERVED_ENV_OPTIONS))
        if reserved:
            name = reserved[0]
            raise OptionError(f"{env_id}: {name!r} cannot be set as an option: {RESERVED_ENV_OPTIONS[name]}")
        return dict(options)
    return validate_options(schema, options, env_id, reserved=RESERVED_ENV_OPTIONS)


def make_env(
    env_id: str,
    *,
    num_envs: int = 1,
    seed: int = 0,
    split: str = "test",
    privileged: bool = False,
    **options: Any,
):
    """Build a registered env.

    Args:
        env_id: a registered id such as ``"Faces-v0"`` (see :func:`offbench.list_envs`).
        num_envs: batch size of the env.
        seed: seed of the env's own generator (resets).
        split: which traces to replay: ``"train"``, ``"val"`` (for tuning) or ``"test"``.
        privileged: also emit the ``"privileged"`` key (for the hindsight oracle only).
        **options: scenario options (``reward="paper-text"``, ``traces="my.parquet"``, ...),
            checked against the scenario's declaration first.

    Returns:
        A TorchRL ``EnvBase`` with ``batch_size=[num_envs]``.

    Raises:
        UnknownIdError: for an id that is not registered (the message lists close matches).
        OptionError: for an option the scenario does not take or a value it does not accept.
        ValueError: for a bad split, batch size or seed (an integer in [0, 2**64)).
    """
    entry = env_registry.get(env_id)
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; choose one of {', '.join(SPLITS)}")
    if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
        raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
    # As the command line and Gymnasium: seed=-1 is not 2**64 - 1, and seed=1.5 is not seed 1.
    if isinstance(seed, bool) or not hasattr(seed, "__index__") or not 0 <= int(seed) < 2**64:
        raise ValueError(f"seed must be an integer in [0, 2**64), got {seed!r}")
    seed = int(seed)
    checked = check_env_options(env_id, options)
    if privileged:
        checked["privileged"] = True
    declared = entry.option_schema() is not None
    try:
        return entry.make(num_envs=num_envs, seed=seed, split=split, **checked)
    except TypeError as exc:
        if declared:
            raise
        # An undeclared make(**options) that rejects a keyword: say so in one line.
        raise OptionError(f"{env_id} does not accept the given options ({exc})") from None


def resolve_algo_config(entry: AlgoEntry, options: Mapping[str, Any], env_id: str | None = None) -> dict[str, Any]:
    """The algorithm's config: defaults, then the env's defaults, the preset, the user's options.

    Every user option is checked against the entry's declared (or inferred) options first.

    Raises:
        OptionError: for an option the algorithm does not have (naming the ones it has), a
            mistyped or out-of-range value, or an unknown preset.
    """
    schema = entry.option_schema()
    checked = validate_options(schema, options, entry.id)
    config = {**entry.defaults, **entry.env_defaults.get(env_id or "", {})}
    preset = checked.get("preset", config.get("preset"))
    if preset is not None and entry.presets:
        if preset not in entry.presets:
            names = ", ".join(sorted(entry.presets))
            raise OptionError(f"{entry.id} has no preset {preset!r} (presets: {names})")
        config.update(entry.presets[preset])
    config.update(checked)
    return config
