"""An example scenario plugin for offbench: a harder face stream.

Faces change faster (segments of Poisson(3) + 1 steps) and half of them are strangers the robot
was never trained on, so the cloud matters more. It reuses offbench's Faces generator with other
parameters; a scenario of your own would build its own ``TraceBank`` instead. Copy this package
to start yours: rename it, keep the entry point in pyproject.toml, declare every option.
"""

from __future__ import annotations

from offbench import EnvEntry
from offbench.envs.faces import make_faces
from offbench.options import Option


def make_faces_hard(*, num_envs: int = 1, seed: int = 0, split: str = "test", reward: str = "paper-code",
                    segment_mean: float = 3.0, p_seen: float = 0.5, privileged: bool = False):
    """The harder face stream under the paper's protocol (one decision per step)."""
    return make_faces(
        num_envs=num_envs, seed=seed, split=split, protocol="paper", reward=reward,
        segment_mean=segment_mean, p_seen=p_seen, privileged=privileged, env_id="FacesHard-v0",
    )


FACES_HARD_V0 = EnvEntry(
    id="FacesHard-v0",
    description="a harder face stream: short segments, half strangers (example plugin)",
    make=make_faces_hard,
    options={
        "reward": Option("str", default="paper-code", choices=("paper-code", "paper-text"), doc="reward preset"),
        "segment_mean": Option("float", default=3.0, low=0.0, doc="mean of the Poisson segment length"),
        "p_seen": Option("float", default=0.5, low=0.0, high=1.0, doc="share of segments the robot knows"),
    },
)
