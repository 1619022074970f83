"""An example policy plugin for offbench: ask the cloud when the input changed since its answer.

Copy this package to start your own: rename it, change the policy, keep the entry point in
pyproject.toml. ``pip install -e .`` and ``offbench list`` shows it; ``offbench run --algo
cloud-on-change`` ranks it against every other policy on the same episodes.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from offbench import AlgoEntry
from offbench.options import Option

REUSE_ROBOT, REUSE_CLOUD, QUERY_ROBOT, QUERY_CLOUD = 0, 1, 2, 3


class CloudOnChange(TensorDictModuleBase):
    """Query the cloud when the input moved away from the one it answered, else reuse its answer.

    Works in both protocols: in the staged one (queries do not end a step) it ends the step with a
    reuse once it has asked. It reads the observation by name (docs/dynamics.md in offbench), so
    it fits any scenario whose observation has ``cloud_dist``.

    Args:
        env: the evaluation env (for ``observation_names`` and ``protocol``).
        distance: scaled squared embedding distance above which the input counts as changed.
    """

    in_keys = ["observation", "action_mask"]
    out_keys = ["action"]

    def __init__(self, env, distance: float) -> None:
        super().__init__()
        names = list(env.observation_names)
        if "cloud_dist" not in names:
            raise ValueError(f"cloud-on-change needs 'cloud_dist' in the observation of {env.env_id}")
        self.dist = names.index("cloud_dist")
        self.cloud_queried = names.index("cloud_queried") if "cloud_queried" in names else None
        self.distance = float(distance)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        obs, mask = td["observation"], td["action_mask"]
        changed = obs[..., self.dist] > self.distance
        ask = changed & mask[..., QUERY_CLOUD]
        fallback = torch.where(mask[..., REUSE_CLOUD] & ~changed, REUSE_CLOUD,
                               torch.where(mask[..., QUERY_ROBOT], QUERY_ROBOT, REUSE_ROBOT))
        action = torch.where(ask, QUERY_CLOUD, fallback)
        if self.cloud_queried is not None:
            # Staged protocol: after asking, end the step by outputting the cloud's answer.
            action = torch.where(obs[..., self.cloud_queried] > 0.5, REUSE_CLOUD, action)
        return td.set("action", action)


CLOUD_ON_CHANGE = AlgoEntry(
    id="cloud-on-change",
    description="ask the cloud when the input changed since its last answer (example plugin)",
    build=lambda ctx: CloudOnChange(ctx.env, ctx.config["distance"]),
    defaults={"distance": 0.25},
    options={"distance": Option("float", default=0.25, low=0.0, high=1.0, doc="change threshold")},
    splits=(),  # it reads no split but the test env it is given: nothing to tune
)
