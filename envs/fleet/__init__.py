"""A fleet of robots on one uplink, every one of them deciding (multi-agent)."""

from offbench.envs.fleet.env import FLEET_GROUP, FleetEnv
from offbench.envs.fleet.lidar import LIDAR_FLEET_ID, make_lidar_fleet
from offbench.envs.fleet.link import MAX_FLEET_ROBOTS, FleetLink, robot_keys, share_step

__all__ = [
    "FLEET_GROUP", "FleetEnv", "FleetLink", "LIDAR_FLEET_ID", "MAX_FLEET_ROBOTS", "make_lidar_fleet", "robot_keys",
    "share_step",
]
