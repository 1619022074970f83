"""``offbench list``: what is registered, and the options each env or algorithm declares."""

from __future__ import annotations

import difflib
from typing import Any

__all__ = ["describe_option", "list_options", "list_command"]


def describe_option(option: Any) -> str:
    """``float in (0, 1], default 0.5: what it is`` for one declared option."""
    rule = option.kind
    if option.choices:
        rule += " (" + " | ".join(str(c) for c in option.choices) + ")"
    elif option.low is not None or option.high is not None:
        low = "-inf" if option.low is None else f"{option.low:g}"
        high = "inf" if option.high is None else f"{option.high:g}"
        rule += f" in {'(' if option.low_open else '['}{low}, {high}{')' if option.high_open else ']'}"
    text = f"{rule}, default {option.default!r}"
    return f"{text}: {option.doc}" if option.doc else text


def list_options(ids: list[str]) -> int:
    """Print the declared options of each env or algorithm id (``offbench list ID ...``)."""
    from offbench.cli import BadInput
    from offbench.fleets import fleet_algo_registry, fleet_env_registry
    from offbench.registry import RESERVED_ENV_OPTIONS, algo_registry, env_registry

    registries = ((env_registry, "env"), (algo_registry, "algorithm"), (fleet_env_registry, "fleet env"),
                  (fleet_algo_registry, "fleet policy"))
    known = [i for r, _ in registries for i in r.ids()]
    for name in ids:
        if name not in known and not any(name in r.broken() for r, _ in registries):
            close = difflib.get_close_matches(name, known, n=3, cutoff=0.6)
            hint = f"; did you mean {', '.join(close)}?" if close else ""
            raise BadInput(f"no env or algorithm {name!r}{hint} (see offbench list)")
    for name in ids:
        for registry, kind in registries:
            if name not in registry.ids() and name not in registry.broken():
                continue
            _print_options(registry.get(name), kind, registry, RESERVED_ENV_OPTIONS)  # broken: its reason
    return 0


def _print_options(entry: Any, kind: str, registry: Any, reserved: Any) -> None:
    """One entry's line and its declared options."""
    print(f"{entry.id} ({kind}, from {registry.source(entry.id)}): {entry.description}")
    schema = entry.option_schema()
    if schema is None:
        print("  options: not declared (its make(**options) checks them when the env is built)")
    elif not schema:
        print("  options: none")
    else:
        is_env = kind.endswith("env")
        flag = "--env-opt KEY=VALUE" if is_env else f"--algo-opt {entry.id}.KEY=VALUE"
        print(f"  options ({flag}):")
        for key, option in sorted(schema.items()):
            if is_env and key in reserved:
                continue  # set by offbench itself (num_envs, seed, split, privileged)
            print(f"    {key:<22} {describe_option(option)}")


def list_command(ids: list[str] | None) -> int:
    """``offbench list``: every registered env and algorithm (and the broken or refused ones), or
    the options of the ids given."""
    from offbench.fleets import fleet_algo_registry, fleet_env_registry
    from offbench.registry import algo_registry, env_registry

    if ids:
        return list_options(ids)
    for title, registry, policies in (("envs", env_registry, False), ("algorithms", algo_registry, True),
                                      ("fleet envs (multi-agent)", fleet_env_registry, False),
                                      ("fleet policies (for fleet envs)", fleet_algo_registry, True)):
        print(f"{title}:")
        for entry in registry.entries():
            tags = []
            if policies:
                tags = [t for t, on in (("learns", entry.learns), ("stochastic", entry.stochastic),
                                        ("privileged", entry.privileged)) if on]
            source = registry.source(entry.id)
            if not source.builtin:
                tags.append(f"from {source}")
            suffix = f"  [{', '.join(tags)}]" if tags else ""
            print(f"  {entry.id:<20} {entry.description}{suffix}")
        for name, reason in sorted(registry.broken().items()):
            print(f"  {name:<20} BROKEN: {reason}")
        for line in registry.refused():
            print(f"  (refused) {line}")
    return 0
