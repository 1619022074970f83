"""The fleet of the coming ``Lidar-Fleet-v0``: robots on ``Lidar-Shared-v0``'s traces and uplink.

:func:`make_lidar_fleet` builds it outside the registry (the scenario entry comes with the
pipeline's fleet evaluation): the LIDAR bank of a split, the reward, budget fractions and clock of
``Lidar-Shared-v0`` (its options are checked as that scenario checks them), and the ``cellular``
preset's capacity and losses, shared by the fleet's own uploads instead of exogenous traffic.
"""

from __future__ import annotations

from typing import Any

from offbench.envs.fleet.env import FleetEnv
from offbench.envs.fleet.link import FleetLink
from offbench.envs.lidar.scenario import make_lidar

__all__ = ["make_lidar_fleet", "LIDAR_FLEET_ID", "DEFAULT_ROBOTS"]

#: The id the fleet scenario will be registered under.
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
    return FleetEnv(
        single.bank, robots=robots, link=FleetLink.from_spec(spec, single.link.step_seconds), num_envs=num_envs,
        reward=single.reward_model, budget_fracs=single.budget_fracs, env_id=LIDAR_FLEET_ID, seed=seed,
    )
