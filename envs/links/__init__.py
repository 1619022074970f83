"""Links to the cloud: the link interface, capacity processes, loss overlays, sharing, Mahimahi traces.

Every model implements :class:`~offbench.envs.links.interface.Link`: ``plan(keys, payload_bytes)``
turns per-episode keys into a hindsight :class:`~offbench.envs.links.interface.LinkPlan` (when the
answer to a request sent at each step arrives, or that it is lost, and when the link is free
again), batched over episodes, in pure torch, seeded only by the keys. Select one by name::

    from offbench.envs.links import make_link, stream_figures
    link = make_link({"name": "markov", "levels": [2, 5, 10], "stay": 0.95}, step_seconds=0.1)
    plan = link.plan(keys, payload_bytes)             # keys [E] int64, payload_bytes [E, T]
    stream_figures(link, keys, payload_bytes).summary()   # what "send whenever free" receives

Modules: :mod:`.interface` (the :class:`Link` interface, its :class:`LinkPlan` and the paper's
:class:`InstantLink`), :mod:`.keyed` (counter-based keyed random numbers), :mod:`.chains`
(two-state chains without a loop over steps), :mod:`.capacity` (constant, Markov, trace),
:mod:`.loss` (Gilbert-Elliott), :mod:`.sharing` (max-min share against cross-traffic),
:mod:`.link` (the request timing), :mod:`.spec` (names and parameters), :mod:`.presets` (wifi,
cellular), :mod:`.mahimahi` (trace files), :mod:`.calibration` (stream figures). The budget (how
many requests an episode may send) is a separate limit: :mod:`offbench.envs.budget`.
"""

from __future__ import annotations

from offbench.envs.links.calibration import (
    StreamFigures,
    mathis_throughput_mbps,
    stream_figures,
    stream_figures_from_plan,
    stream_sends,
)
from offbench.envs.links.capacity import CapacityModel, ConstantCapacity, MarkovCapacity, TraceCapacity
from offbench.envs.links.interface import LOST, InstantLink, Link, LinkPlan, LinkPlanError
from offbench.envs.links.link import CongestedLink
from offbench.envs.links.loss import GilbertElliott
from offbench.envs.links.mahimahi import TraceFormatError, read_mahimahi, write_example_traces, write_mahimahi
from offbench.envs.links.presets import CELLULAR, PRESETS, WIFI
from offbench.envs.links.sharing import CrossTraffic, max_min_level, max_min_shares
from offbench.envs.links.spec import LINK_NAMES, LinkSpecError, make_link, network_option, normalise_link_spec

__all__ = [
    "Link",
    "LinkPlan",
    "LinkPlanError",
    "InstantLink",
    "LOST",
    "make_link",
    "normalise_link_spec",
    "network_option",
    "LinkSpecError",
    "LINK_NAMES",
    "PRESETS",
    "WIFI",
    "CELLULAR",
    "CongestedLink",
    "CapacityModel",
    "ConstantCapacity",
    "MarkovCapacity",
    "TraceCapacity",
    "GilbertElliott",
    "CrossTraffic",
    "max_min_level",
    "max_min_shares",
    "StreamFigures",
    "stream_figures",
    "stream_figures_from_plan",
    "stream_sends",
    "mathis_throughput_mbps",
    "read_mahimahi",
    "write_mahimahi",
    "write_example_traces",
    "TraceFormatError",
]
