"""``Lidar-Fleet-v0``: robots on ``Lidar-Shared-v0``'s traces and uplink, every one deciding.

:func:`make_lidar_fleet` builds it: the LIDAR bank of a split, the reward, budget fractions and
clock of ``Lidar-Shared-v0`` (its options are checked as that scenario checks them), and the
``cellular`` preset's capacity and losses, shared by the fleet's own uploads instead of exogenous
traffic. :data:`LIDAR_FLEET_V0` is its registry entry (entry-point group ``offbench.fleet_envs``).
"""

from __future__ import annotations

from typing import Any

from offbench.contract import EnvEntry
from offbench.envs.fleet.env import FleetEnv
from offbench.envs.fleet.link import FleetLink
from offbench.envs.lidar.scenario import LIDAR_SHARED_V0, make_lidar
from offbench.options import Option

__all__ = ["make_lidar_fleet", "LIDAR_FLEET_ID", "LIDAR_FLEET_V0", "DEFAULT_ROBOTS"]

#: The id the fleet scenario is registered under.
LIDAR_FLEET_ID = "Lidar-Fleet-v0"
#: Robots per fleet by default (the paper's shared-uplink measurement had two sources; the
#: cellular preset is sized for four).
DEFAULT_ROBOTS = 4


def make_lidar_fleet(
    robots: int = DEFAULT_ROBOTS,
    *,
    num_envs: int = 1,
    seed: int = 0,
    split: str = "test",
    **options: Any,
) -> FleetEnv:
    """Fleets of ``robots`` LIDAR robots on one cellular uplink.

    Args:
        robots: robots per fleet, 2 to 16.
        num_envs: fleets in the batch.
        seed: seed of the env's reset generator.
        split: ``train``, ``val`` or ``test`` traces.
        **options: ``Lidar-Shared-v0``'s options (``network``, ``reward``, ``budget_fracs``, the
            drives ...), checked as that scenario checks them.

    Raises:
        ValueError: for fewer than 2 or more than 16 robots, or an option the scenario refuses.
    """
    if isinstance(robots, bool) or not isinstance(robots, int) or not 2 <= robots <= 16:
        raise ValueError(f"a LIDAR fleet has 2 to 16 robots, got {robots!r}")
    single = make_lidar(num_envs=1, seed=seed, split=split, env_id="Lidar-Shared-v0", **options)
    spec = single.link.spec if single.link.spec is not None else "cellular"
    env = FleetEnv(
        single.bank, robots=robots, link=FleetLink.from_spec(spec, single.link.step_seconds), num_envs=num_envs,
        reward=single.reward_model, budget_fracs=single.budget_fracs, env_id=LIDAR_FLEET_ID, seed=seed,
    )
    # The single-robot scenario the fleet is made of (what fleet policies fitted on one robot read).
    env.single_robot_id = "Lidar-Shared-v0"
    env.single_robot_options = dict(options)
    return env


def _make(*, num_envs: int = 1, seed: int = 0, split: str = "test", robots: int = DEFAULT_ROBOTS,
          **options: Any) -> FleetEnv:
    return make_lidar_fleet(robots, num_envs=num_envs, seed=seed, split=split, **options)


#: The registry entry: ``robots`` and every option of ``Lidar-Shared-v0``.
LIDAR_FLEET_V0 = EnvEntry(
    id=LIDAR_FLEET_ID,
    description="N LIDAR robots (default 4) on one cellular uplink, every one deciding (multi-agent)",
    make=_make,
    options={
        "robots": Option("int", default=DEFAULT_ROBOTS, low=2, high=16, doc="robots in the fleet, 2 to 16"),
        **LIDAR_SHARED_V0.option_schema(),
    },
)
