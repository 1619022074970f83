"""Congested links: capacity processes, loss overlays, sharing, Mahimahi traces."""

from __future__ import annotations

from .calibration import StreamFigures, stream_figures, stream_figures_from_plan, stream_sends
from .capacity import CapacityModel, ConstantCapacity, MarkovCapacity, TraceCapacity
from .link import CongestedLink
from .loss import GilbertElliott
from .mahimahi import read_mahimahi, write_example_traces, write_mahimahi
from .presets import PRESETS
from .sharing import CrossTraffic, max_min_level, max_min_shares
from .spec import LINK_NAMES, LinkSpecError, make_link, network_option, normalise_link_spec
