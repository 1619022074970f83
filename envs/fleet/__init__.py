"""A fleet of robots on one uplink, every one of them deciding (multi-agent)."""

from offbench.envs.fleet.env import FLEET_GROUP, FleetEnv
from offbench.envs.fleet.link import MAX_FLEET_ROBOTS, FleetLink, robot_keys, share_step

__all__ = ["FLEET_GROUP", "FleetEnv", "FleetLink", "MAX_FLEET_ROBOTS", "robot_keys", "share_step"]
