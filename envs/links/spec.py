"""Selecting a link by name: the spec format of every scenario's ``network`` option.

A spec is a name or a table with ``name`` plus parameters, exactly what a user writes on the
command line or in a grid file::

    --env-opt network=instant
    --env-opt 'network={name="markov", levels=[2, 5, 10], stay=0.95}'
    --env-opt 'network={name="constant", mbps=20, loss={name="gilbert-elliott", p=0.01, r=0.4}}'
    --env-opt 'network={name="shared", robots=4, uplink={name="markov", levels=[2, 4, 8]}}'
    --env-opt 'network={name="trace", path="uplink.mahi"}'
    --env-opt network=wifi                       # a preset (see .presets); parameters override it

:func:`normalise_link_spec` checks a spec (every parameter against its
:class:`~offbench.options.Option`, unknown names refused with the close matches) and returns it
with every default filled in; :func:`make_link` builds the :class:`~offbench.envs.links.interface.Link`.
Errors are :class:`LinkSpecError`, one line naming the parameter and the problem.
"""

from __future__ import annotations

import difflib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from offbench.envs.links.capacity import (
    JUMPS,
    MAX_MBPS,
    MAX_SCALE,
    MAX_SIGMA,
    CapacityModel,
    ConstantCapacity,
    MarkovCapacity,
    TraceCapacity,
)
from offbench.envs.links.interface import InstantLink, Link
from offbench.envs.links.link import MAX_LATENCY_SECONDS, MAX_OVERHEAD, MAX_TIMEOUT_STEPS, CongestedLink
from offbench.envs.links.loss import GilbertElliott
from offbench.envs.links.mahimahi import TraceFormatError, read_mahimahi
from offbench.envs.links.presets import PRESETS
from offbench.envs.links.sharing import MAX_BURST_STEPS, MAX_ROBOTS, CrossTraffic
from offbench.options import Option, OptionError, validate_options

__all__ = [
    "LinkSpecError",
    "LINK_NAMES",
    "CAPACITY_NAMES",
    "LOSS_NAMES",
    "REQUEST_OPTIONS",
    "CAPACITY_OPTIONS",
    "SHARED_OPTIONS",
    "LOSS_OPTIONS",
    "normalise_link_spec",
    "make_link",
    "network_option",
]


class LinkSpecError(ValueError):
    """A network spec that does not describe a link (one line naming the parameter and the problem)."""


#: Capacity models a spec can name (alone, or as the ``uplink`` of a shared link).
CAPACITY_NAMES = ("constant", "markov", "trace")
#: Loss overlays a spec's ``loss`` can name.
LOSS_NAMES = ("gilbert-elliott",)
#: Every name :func:`make_link` accepts: the links, then the presets.
LINK_NAMES = ("instant", *CAPACITY_NAMES, "shared", *PRESETS)

# Every number has an upper limit that keeps what is derived from it representable (an arrival
# step in int64, bytes per step in float64, memory); the limits and their reasons are those of
# the models (link.py, capacity.py, sharing.py) and docs/network.md.

#: Parameters of every congested link (all but ``instant``): how a request travels.
REQUEST_OPTIONS: dict[str, Option] = {
    "overhead": Option(
        "float", default=1.23, low=1.0, high=MAX_OVERHEAD, doc="wire bytes per payload byte (headers, serialisation)"
    ),
    "compute_seconds": Option(
        "float", default=0.02, low=0.0, high=MAX_LATENCY_SECONDS, doc="the cloud model's fixed compute time, s"
    ),
    "downlink_seconds": Option(
        "float", default=0.01, low=0.0, high=MAX_LATENCY_SECONDS, doc="latency of the answer on its way back, s"
    ),
    "timeout_steps": Option(
        "int", default=3, low=1, high=MAX_TIMEOUT_STEPS, doc="steps after the send at which a lost request frees the link"
    ),
    "loss": Option("any", default=None, nullable=True, doc='loss overlay: "none", "gilbert-elliott" or a table'),
}

#: Parameters of each capacity model.
CAPACITY_OPTIONS: dict[str, dict[str, Option]] = {
    "constant": {"mbps": Option("float", default=20.0, low=0.0, low_open=True, high=MAX_MBPS, doc="capacity, Mbit/s")},
    "markov": {
        "levels": Option(
            "list[float]", default=(2.0, 5.0, 10.0, 20.0, 40.0), low=0.0, low_open=True, high=MAX_MBPS,
            doc="bandwidth levels, Mbit/s",
        ),
        "stay": Option("float", default=0.95, low=0.0, high=1.0, doc="probability of keeping the level for a step"),
        "sigma": Option("float", default=0.15, low=0.0, high=MAX_SIGMA, doc="lognormal noise (std of log capacity)"),
        "jump": Option("str", default="uniform", choices=JUMPS, doc="where a level change goes"),
    },
    "trace": {
        "path": Option("path", default=None, doc="a Mahimahi trace file (required)"),
        "scale": Option("float", default=1.0, low=0.0, low_open=True, high=MAX_SCALE, doc="multiplies every rate"),
    },
}

#: Parameters of the ``shared`` link (besides :data:`REQUEST_OPTIONS`).
SHARED_OPTIONS: dict[str, Option] = {
    "robots": Option("int", default=4, low=1, high=MAX_ROBOTS, doc="robots on the uplink, this one included"),
    "active": Option("float", default=0.5, low=0.0, high=1.0, doc="share of steps another robot streams"),
    "burst_steps": Option(
        "float", default=10.0, low=1.0, high=MAX_BURST_STEPS, doc="mean length of another robot's streaming spell, steps"
    ),
    "demand_mbps": Option(
        "float", default=None, nullable=True, low=0.0, low_open=True, high=MAX_MBPS,
        doc="what a streaming robot asks for (none: greedy)",
    ),
    "uplink": Option(
        "any", default={"name": "constant", "mbps": 10.0}, doc="capacity of the whole uplink: a capacity spec"
    ),
}

#: Parameters of each loss overlay.
LOSS_OPTIONS: dict[str, dict[str, Option]] = {
    "gilbert-elliott": {
        "p": Option("float", default=0.01, low=0.0, high=1.0, doc="P(good -> bad) per step"),
        "r": Option("float", default=0.4, low=0.0, high=1.0, low_open=True, doc="P(bad -> good) per step"),
        "loss_good": Option("float", default=0.0, low=0.0, high=1.0, doc="loss probability of a message sent in good"),
        "loss_bad": Option("float", default=1.0, low=0.0, high=1.0, doc="loss probability of a message sent in bad"),
    },
}


def _name_and_params(spec: Any, what: str, names: tuple[str, ...]) -> tuple[str, dict[str, Any]]:
    if isinstance(spec, str):
        name, params = spec, {}
    elif isinstance(spec, Mapping):
        if "name" not in spec:
            raise LinkSpecError(f"{what} table needs a 'name' (one of {', '.join(names)})")
        name, params = spec["name"], {k: v for k, v in spec.items() if k != "name"}
        if not isinstance(name, str):
            raise LinkSpecError(f"{what} name must be a string, got {name!r}")
    else:
        raise LinkSpecError(f"{what} must be a name or a table with 'name', got {spec!r}")
    if name not in names:
        close = difflib.get_close_matches(name, names, n=3, cutoff=0.5)
        hint = f"; did you mean {', '.join(close)}?" if close else ""
        raise LinkSpecError(f"unknown {what} {name!r}{hint} (choose one of {', '.join(names)})")
    return name, params


def _checked(schema: Mapping[str, Option], params: Mapping[str, Any], where: str) -> dict[str, Any]:
    try:
        given = validate_options(schema, params, where)
    except OptionError as exc:
        raise LinkSpecError(str(exc)) from None
    out = {name: option.default for name, option in schema.items()}
    out.update(given)
    # Lists come back as tuples; keep the spec plain (JSON and TOML both read lists).
    return {name: list(value) if isinstance(value, tuple) else value for name, value in out.items()}


def _check_trace_file(values: dict[str, Any], where: str) -> None:
    if values["path"] is None:
        raise LinkSpecError(f"{where} needs 'path' (a Mahimahi trace file)")
    try:
        read_mahimahi(values["path"])  # refuse a bad file now, not when the first episode starts
    except TraceFormatError as exc:
        raise LinkSpecError(str(exc)) from None
    values["path"] = str(Path(values["path"]))


def _normalise_capacity(spec: Any) -> dict[str, Any]:
    name, params = _name_and_params(spec, "shared uplink capacity model", CAPACITY_NAMES)
    values = _checked(CAPACITY_OPTIONS[name], params, f"shared uplink {name!r}")
    if name == "trace":
        _check_trace_file(values, "shared uplink 'trace'")
    return {"name": name, **values}


def _normalise_loss(spec: Any) -> dict[str, Any] | None:
    if spec is None or spec == "none":
        return None
    name, params = _name_and_params(spec, "loss model", LOSS_NAMES)
    values = _checked(LOSS_OPTIONS[name], params, f"loss {name!r}")
    return {"name": name, **values}


def normalise_link_spec(spec: Any) -> dict[str, Any]:
    """Check a network spec and return it with every default filled in.

    Args:
        spec: a name from :data:`LINK_NAMES` or a table with ``name`` and parameters; nested tables
            for ``loss`` and (shared only) ``uplink``. A preset's name with parameters overrides
            the preset's values (a nested table given replaces the preset's whole table).

    Returns:
        A plain dict (``name`` plus every parameter; a preset adds ``model``, the link it is).
        Normalising the result again returns it unchanged.

    Raises:
        LinkSpecError: one line naming the parameter and the problem.
    """
    name, params = _name_and_params(spec, "network", LINK_NAMES)
    params = dict(params)
    if name in PRESETS:
        base = dict(PRESETS[name])
        model = base.pop("name")
        given = params.pop("model", model)
        if given != model:
            raise LinkSpecError(f"network preset {name!r} is a {model!r} link, got model={given!r}")
        body = normalise_link_spec({"name": model, **base, **params})
        return {"name": name, "model": model, **{k: v for k, v in body.items() if k != "name"}}
    if name == "instant":
        if params:
            raise LinkSpecError(f"network 'instant' has no parameters, got {', '.join(sorted(map(str, params)))}")
        return {"name": "instant"}
    # The loss table is checked on its own; the schema keeps it so that messages list it.
    loss = _normalise_loss(params.pop("loss", None))
    request = REQUEST_OPTIONS
    where = f"network {name!r}"
    if name == "shared":
        values = _checked({**request, **SHARED_OPTIONS}, params, where)
        values["uplink"] = _normalise_capacity(values["uplink"])
        try:
            CrossTraffic(values["robots"], values["active"], values["burst_steps"], values["demand_mbps"])
        except ValueError as exc:
            raise LinkSpecError(str(exc)) from None
    else:
        values = _checked({**request, **CAPACITY_OPTIONS[name]}, params, where)
        if name == "trace":
            _check_trace_file(values, where)
    values.pop("loss")
    return {"name": name, **values, "loss": loss}


def _build_capacity(spec: Mapping[str, Any]) -> CapacityModel:
    name = spec["name"]
    if name == "constant":
        return ConstantCapacity(spec["mbps"])
    if name == "markov":
        return MarkovCapacity(spec["levels"], spec["stay"], spec["sigma"], spec["jump"])
    return TraceCapacity(spec["path"], spec["scale"])


def make_link(spec: Any = "instant", step_seconds: float = 0.1) -> Link:
    """The link a spec names.

    Args:
        spec: a name or a table (see the module docstring and :func:`normalise_link_spec`), or a
            :class:`~offbench.envs.links.interface.Link`, returned as it is.
        step_seconds: seconds per time step of the scenario.

    Returns:
        :class:`~offbench.envs.links.interface.InstantLink` for ``"instant"``, else a
        :class:`~offbench.envs.links.link.CongestedLink`.

    Raises:
        LinkSpecError: if the spec is not valid (one line).
    """
    if isinstance(spec, Link):
        return spec
    if not (isinstance(step_seconds, (int, float)) and not isinstance(step_seconds, bool) and step_seconds > 0):
        raise LinkSpecError(f"step_seconds must be a number > 0, got {step_seconds!r}")
    values = normalise_link_spec(spec)
    if values["name"] == "instant":
        return InstantLink(step_seconds)
    model = values.get("model", values["name"])
    if model == "shared":
        capacity = _build_capacity(values["uplink"])
        sharing = CrossTraffic(values["robots"], values["active"], values["burst_steps"], values["demand_mbps"])
    else:
        capacity = _build_capacity({**values, "name": model})
        sharing = None
    loss_spec = values["loss"]
    loss = None if loss_spec is None else GilbertElliott(**{k: v for k, v in loss_spec.items() if k != "name"})
    return CongestedLink(
        capacity,
        loss=loss,
        sharing=sharing,
        overhead=values["overhead"],
        compute_seconds=values["compute_seconds"],
        downlink_seconds=values["downlink_seconds"],
        timeout_steps=values["timeout_steps"],
        step_seconds=step_seconds,
        name=values["name"],
        spec=values,
    )


def network_option(default: Any = "instant", doc: str = "") -> Option:
    """The :class:`~offbench.options.Option` of a scenario's ``network`` option.

    Its validator is :func:`normalise_link_spec`, so a bad spec stops a run before any work starts
    and the resolved config records the whole link.
    """
    return Option(
        "any",
        default=default,
        doc=doc or f"network model: a name ({', '.join(LINK_NAMES)}) or a table with name and parameters",
        validator=normalise_link_spec,
    )
