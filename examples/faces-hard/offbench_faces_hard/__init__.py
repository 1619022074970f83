"""An example scenario plugin for offbench: a harder face stream.

Faces change faster (segments of Poisson(3) + 1 steps) and half of them are strangers the robot
was never trained on, so the cloud matters more. A scenario is a config dataclass (its options,
each with its kind, range, doc and the one place its default is written) plus a data source
(``source(config, split) -> TraceBank``); ``scenario_entry`` makes the registry entry, whose maker
validates the options and builds the env the way every built-in does.

This one derives from offbench's Faces config (keeping every Faces option, with two new defaults)
and reuses its data source; a scenario of your own would derive from ``ScenarioConfig`` and build
its own ``TraceBank`` (see docs/plugins.md). Copy this package to start yours: rename it and keep
the entry point in pyproject.toml.
"""

from __future__ import annotations

from dataclasses import dataclass

from offbench.envs.faces import FacesConfig, faces_bank
from offbench.envs.scenario import inherited, scenario_entry


@dataclass(frozen=True)
class FacesHardConfig(FacesConfig):
    """The options of ``FacesHard-v0``: those of ``Faces-v0``, with shorter segments and more strangers."""

    segment_mean: float = inherited(FacesConfig, "segment_mean", 3.0)
    p_seen: float = inherited(FacesConfig, "p_seen", 0.5, doc="share of segments the robot knows")


FACES_HARD_V0 = scenario_entry(
    "FacesHard-v0",
    "a harder face stream: short segments, half strangers (example plugin)",
    FacesHardConfig,
    faces_bank,
)
