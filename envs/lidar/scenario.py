"""The registered LIDAR envs: ``Lidar-v0`` (one robot over WiFi) and ``Lidar-Shared-v0``.

Both replay the same banks (:mod:`.banks`) under the paper's protocol (one decision per step,
actions 0-3, T = 80 steps at 10 Hz); a cloud query is a request that uploads the step's scan
message (its ``payload_bytes``: returns x 16 bytes) over the ``network`` link, whose answer comes
back after the upload, the cloud's compute time and the downlink latency, or never.

* ``Lidar-v0``: one robot on the ``wifi`` link (Markov-modulated around 24 Mbit/s, wire overhead
  1.23), calibrated so that streaming every scan receives about 16.4 Mbit/s and 3.9 Hz, as the
  paper measured for a VLP-16 over WiFi.
* ``Lidar-Shared-v0``: the ``cellular`` link: four robots share a Markov uplink of 4-12 Mbit/s
  (the other three streaming half of the time) with Gilbert-Elliott burst losses of about 4%.

Reward: the paper-code preset (loss weight 10, costs 0/0/1/5) by default. The cloud is worth
asking whenever the link takes a request, so the link, not the money, is what binds: the
oracle's return differs between the links and stays the same over the protocol's larger budget
fractions (measured in docs/lidar.md, tested in tests/test_lidar_env.py).

Both entries are written the one way of :mod:`offbench.envs.scenario`: their options are the fields
of :class:`LidarConfig` (and :class:`LidarSharedConfig`, which only changes the link), whose data
defaults are those of :class:`~offbench.envs.lidar.banks.LidarDataConfig`; their data source is
:func:`lidar_bank`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

from offbench.envs.lidar.banks import LidarDataConfig, build_lidar_banks
from offbench.envs.lidar.scans import DATA_SPLITS
from offbench.envs.offload import OffloadEnv
from offbench.envs.scenario import ScenarioConfig, make_scenario_env, option, scenario_entry, shared
from offbench.envs.traces import TraceBank
from offbench.options import Option

__all__ = [
    "LidarConfig",
    "LidarSharedConfig",
    "lidar_bank",
    "make_lidar",
    "lidar_options",
    "LIDAR_V0",
    "LIDAR_SHARED_V0",
    "DEFAULT_NETWORKS",
]

_DATA = LidarDataConfig()


def _check_drives(value: Any) -> dict[str, int]:
    unknown = sorted(set(value) - set(DATA_SPLITS))
    if unknown:
        raise ValueError(f"drives has unknown split(s) {unknown}; use {', '.join(DATA_SPLITS)}")
    out = {}
    for name, count in value.items():
        if isinstance(count, bool) or not isinstance(count, int) or count < 0:
            raise ValueError(f"drives.{name} must be a non-negative integer, got {count!r}")
        out[name] = count
    return {**dict(_DATA.drives), **out}


@dataclass(frozen=True)
class LidarConfig(ScenarioConfig):
    """The options of ``Lidar-v0`` (``--env-opt KEY=VALUE``), with their defaults.

    Besides the options every scenario shares (:class:`~offbench.envs.scenario.ScenarioConfig`):
    the simulated drives (data seed, drives per split, their length, the strides between traces)
    or a user's scans. The link's clock is the scanner's rate (10 Hz).
    """

    network: Any = shared("network", "wifi")
    num_traces: int | None = shared("num_traces")
    horizon: int = shared("horizon", _DATA.horizon)
    data_seed: int = option("int", _DATA.seed, low=0, doc="seed of the drives, scans and models")
    drives: dict[str, int] = option(
        "table", dict(_DATA.drives), validator=_check_drives, doc="simulated drives per split (fit, train, val, test)"
    )
    drive_steps: int = option("int", _DATA.drive_steps, low=2, doc="scans per simulated drive")
    train_stride: int = option("int", _DATA.train_stride, low=1, doc="steps between training traces")
    eval_stride: int = option("int", _DATA.eval_stride, low=1, doc="steps between val/test traces")
    scans: str | None = option(
        "path", None, nullable=True,
        doc="your own scans: a scan table (.parquet/.csv) or a directory of .npy point clouds",
    )

    step_seconds: ClassVar[float] = 1.0 / _DATA.scanner.rate_hz


@dataclass(frozen=True)
class LidarSharedConfig(LidarConfig):
    """The options of ``Lidar-Shared-v0``: those of ``Lidar-v0`` on the ``cellular`` link."""

    network: Any = shared("network", "cellular")


#: The link each id uses unless ``network`` says otherwise.
DEFAULT_NETWORKS = {"Lidar-v0": LidarConfig.network, "Lidar-Shared-v0": LidarSharedConfig.network}
_CONFIGS: dict[str, type[LidarConfig]] = {"Lidar-v0": LidarConfig, "Lidar-Shared-v0": LidarSharedConfig}


def lidar_bank(config: LidarConfig, split: str) -> TraceBank:
    """The LIDAR scenarios' data source: the bank of ``split`` (simulated, or from ``scans``).

    Banks are cached on disk (:mod:`.cache`) and in-process.
    """
    data = LidarDataConfig(
        seed=config.data_seed,
        drive_steps=config.drive_steps,
        drives=config.drives,
        horizon=config.horizon,
        train_stride=config.train_stride,
        eval_stride=config.eval_stride,
    )
    return build_lidar_banks(data, scans=config.scans).banks[split]


def lidar_options(network: str) -> dict[str, Option]:
    """The options of a LIDAR env whose default link is ``network`` (``wifi`` or ``cellular``)."""
    for config in _CONFIGS.values():
        if config.network == network:
            return config.options()
    raise ValueError(f"no LIDAR scenario has the default link {network!r}; choose one of {', '.join(DEFAULT_NETWORKS.values())}")


def make_lidar(
    *,
    num_envs: int = 1,
    seed: int = 0,
    split: str = "test",
    privileged: bool = False,
    env_id: str = "Lidar-v0",
    **options: Any,
) -> OffloadEnv:
    """Build a LIDAR env outside the registry (``offbench.make_env("Lidar-v0", ...)`` is the usual door).

    Args:
        num_envs: batch size.
        seed: seed of the env's reset generator (traces, budgets and link keys of training resets).
        split: ``train``, ``val`` or ``test`` traces (from disjoint drives).
        privileged: expose the episode to the oracle (the pipeline sets it for the oracle only).
        env_id: the registry id to record; ``Lidar-Shared-v0`` takes the options of
            :class:`LidarSharedConfig` (the cellular link by default), any other those of
            :class:`LidarConfig`.
        **options: the scenario's options, checked against their declarations.

    Raises:
        OptionError: for an option out of its declared range (one line naming it).
        ValueError: for an unknown split or a ``num_traces`` larger than the split's bank.
    """
    config = _CONFIGS.get(env_id, LidarConfig)
    return make_scenario_env(
        config.from_options(options, env_id), lidar_bank, env_id=env_id, num_envs=num_envs,
        seed=seed, split=split, privileged=privileged,
    )


LIDAR_V0 = scenario_entry(
    "Lidar-v0",
    "LIDAR keyframes (VLP-16-like, 430 KB scans at 10 Hz): nearest obstacle in the path, one robot over WiFi",
    LidarConfig,
    lidar_bank,
)
LIDAR_SHARED_V0 = scenario_entry(
    "Lidar-Shared-v0",
    "LIDAR keyframes over a cellular-like uplink shared by 4 robots, with burst losses",
    LidarSharedConfig,
    lidar_bank,
)
