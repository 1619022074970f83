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
"""

from __future__ import annotations

import inspect
import warnings
from pathlib import Path
from typing import Any

import torch

from offbench.options import Option, validate_options
from offbench.registry import EnvEntry
from offbench.envs.links import make_link, network_option
from offbench.envs.offload import DEFAULT_BUDGET_FRACS, OffloadEnv
from offbench.envs.rewards import LOSSES, REWARD_PRESETS, reward_preset
from offbench.envs.traces import TraceBank
from offbench.envs.lidar.banks import LidarDataConfig, build_lidar_banks
from offbench.envs.lidar.scans import DATA_SPLITS

__all__ = ["make_lidar", "LIDAR_V0", "LIDAR_SHARED_V0", "lidar_options", "DEFAULT_NETWORKS"]

#: The link each id uses unless ``network`` says otherwise.
DEFAULT_NETWORKS = {"Lidar-v0": "wifi", "Lidar-Shared-v0": "cellular"}
_DEFAULTS = LidarDataConfig()


def _check_drives(value: Any) -> dict[str, int]:
    unknown = sorted(set(value) - set(DATA_SPLITS))
    if unknown:
        raise ValueError(f"drives has unknown split(s) {unknown}; use {', '.join(DATA_SPLITS)}")
    out = {}
    for name, count in value.items():
        if isinstance(count, bool) or not isinstance(count, int) or count < 0:
            raise ValueError(f"drives.{name} must be a non-negative integer, got {count!r}")
        out[name] = count
    return {**dict(_DEFAULTS.drives), **out}


def _check_traces(value: str) -> str:
    if "{split}" not in value and not Path(value).expanduser().is_file():
        raise ValueError(f"traces file not found: {value}")
    return value


def lidar_options(network: str) -> dict[str, Option]:
    """The options of a LIDAR env whose default link is ``network``."""
    return {
        "network": network_option(network),
        "reward": Option("str", default="paper-code", choices=tuple(REWARD_PRESETS), doc="reward preset"),
        "loss": Option("str", choices=tuple(LOSSES), nullable=True, doc="loss (default: the preset's)"),
        "alpha": Option("float", low=0.0, nullable=True, doc="loss weight (default: the preset's)"),
        "beta": Option("float", low=0.0, nullable=True, doc="cost weight (default: the preset's)"),
        "costs": Option("list[float]", length=4, low=0.0, nullable=True, doc="cost of actions 0-3"),
        "budget_fracs": Option(
            "list[float]", default=DEFAULT_BUDGET_FRACS, low=0.0, low_open=True, high=1.0,
            doc="budget fractions training resets sample from",
        ),
        "num_traces": Option("int", low=1, nullable=True, doc="use the split's first traces only"),
        "horizon": Option("int", default=_DEFAULTS.horizon, low=2, doc="steps per trace T"),
        "data_seed": Option("int", default=_DEFAULTS.seed, low=0, doc="seed of the drives, scans and models"),
        "drives": Option("table", default=dict(_DEFAULTS.drives), validator=_check_drives,
                         doc="simulated drives per split (fit, train, val, test)"),
        "drive_steps": Option("int", default=_DEFAULTS.drive_steps, low=2, doc="scans per simulated drive"),
        "train_stride": Option("int", default=_DEFAULTS.train_stride, low=1, doc="steps between training traces"),
        "eval_stride": Option("int", default=_DEFAULTS.eval_stride, low=1, doc="steps between val/test traces"),
        "scans": Option("path", nullable=True,
                        doc="your own scans: a scan table (.parquet/.csv) or a directory of .npy point clouds"),
        "traces": Option("path", nullable=True, validator=_check_traces,
                         doc="replay a traces file ('{split}' in the path: one per split)"),
    }


def _load_traces(traces: str, split: str) -> TraceBank:
    if "{split}" in traces:
        return TraceBank.from_parquet(traces.format(split=split))
    if split != "test":
        warnings.warn(
            f"traces={traces!r} has no '{{split}}' placeholder, so the {split} split replays the same "
            "traces as the test split; give one file per split to keep tuning and training off them",
            stacklevel=3,
        )
    return TraceBank.from_parquet(traces)


def make_lidar(
    *,
    num_envs: int = 1,
    seed: int = 0,
    split: str = "test",
    network: Any = "wifi",
    reward: str = "paper-code",
    loss: str | None = None,
    alpha: float | None = None,
    beta: float | None = None,
    costs: tuple[float, float, float, float] | None = None,
    budget_fracs: tuple[float, ...] = DEFAULT_BUDGET_FRACS,
    num_traces: int | None = None,
    horizon: int = _DEFAULTS.horizon,
    data_seed: int = _DEFAULTS.seed,
    drives: dict[str, int] | None = None,
    drive_steps: int = _DEFAULTS.drive_steps,
    train_stride: int = _DEFAULTS.train_stride,
    eval_stride: int = _DEFAULTS.eval_stride,
    scans: str | None = None,
    traces: str | None = None,
    privileged: bool = False,
    env_id: str = "Lidar-v0",
) -> OffloadEnv:
    """Build a LIDAR env.

    Args:
        num_envs: batch size.
        seed: seed of the env's reset generator (traces, budgets and link keys of training resets).
        split: ``train``, ``val`` or ``test`` traces (from disjoint drives).
        network: the link (a name such as ``wifi``, ``cellular``, ``instant``, or a table; see
            :func:`offbench.envs.links.make_link`).
        reward, loss, alpha, beta, costs: reward preset and overrides.
        budget_fracs: the budget fractions training resets sample from.
        num_traces: keep the split's first traces only.
        horizon: steps per trace T.
        data_seed: seed of the drives, the scans' noise and the models.
        drives: simulated drives per split (``fit``, ``train``, ``val``, ``test``).
        drive_steps: scans per simulated drive.
        train_stride, eval_stride: steps between the starts of consecutive traces of a drive.
        scans: a user's scans instead of the simulation (see :mod:`.scans`).
        traces: a traces file to replay instead (``{split}`` in the path picks one per split).
        privileged: expose the episode to the oracle (the pipeline sets it for the oracle only).
        env_id: the registry id to record.

    Returns:
        An :class:`~offbench.envs.offload.OffloadEnv`.

    Raises:
        OptionError: for an option out of its declared range (one line naming it).
        ValueError: for an unknown split or a ``num_traces`` larger than the split's bank.
    """
    given = {
        "network": network, "reward": reward, "loss": loss, "alpha": alpha, "beta": beta, "costs": costs,
        "budget_fracs": budget_fracs, "num_traces": num_traces, "horizon": horizon, "data_seed": data_seed,
        "drives": drives if drives is not None else dict(_DEFAULTS.drives), "drive_steps": drive_steps,
        "train_stride": train_stride, "eval_stride": eval_stride, "scans": scans, "traces": traces,
    }
    values = validate_options(lidar_options(DEFAULT_NETWORKS.get(env_id, "wifi")), given, env_id)
    if split not in ("train", "val", "test"):
        raise ValueError(f"unknown split {split!r}; choose one of train, val, test")
    rewards = reward_preset(values["reward"], loss=values["loss"], alpha=values["alpha"],
                            beta=values["beta"], costs=values["costs"])
    if values["traces"] is not None:
        bank = _load_traces(values["traces"], split)
    else:
        cfg = LidarDataConfig(
            seed=values["data_seed"],
            drive_steps=values["drive_steps"],
            drives=values["drives"],
            horizon=values["horizon"],
            train_stride=values["train_stride"],
            eval_stride=values["eval_stride"],
        )
        bank = build_lidar_banks(cfg, scans=values["scans"]).banks[split]
    if values["num_traces"] is not None:
        if values["num_traces"] > bank.num_traces:
            raise ValueError(f"num_traces={values['num_traces']} but the {split} split has {bank.num_traces} traces")
        bank = bank.subset(torch.arange(values["num_traces"]))
    link = make_link(values["network"], step_seconds=1.0 / _DEFAULTS.scanner.rate_hz)
    return OffloadEnv(
        bank,
        num_envs=num_envs,
        protocol="paper",
        reward=rewards,
        budget_fracs=tuple(values["budget_fracs"]),
        link=link,
        privileged=privileged,
        env_id=env_id,
        seed=seed,
    )


def _maker(env_id: str):
    def make(**kwargs: Any) -> OffloadEnv:
        kwargs.setdefault("network", DEFAULT_NETWORKS[env_id])
        return make_lidar(env_id=env_id, **kwargs)

    # The registered makers take make_lidar's keywords, so make_env can check them by name.
    signature = inspect.signature(make_lidar)
    params = [
        p.replace(default=DEFAULT_NETWORKS[env_id]) if name == "network" else p
        for name, p in signature.parameters.items()
        if name != "env_id"
    ]
    make.__signature__ = signature.replace(parameters=params)
    make.__name__ = f"make_{env_id.lower().replace('-', '_')}"
    return make


LIDAR_V0 = EnvEntry(
    id="Lidar-v0",
    description="LIDAR keyframes (VLP-16-like, 430 KB scans at 10 Hz): nearest obstacle in the path, one robot over WiFi",
    make=_maker("Lidar-v0"),
    options=lidar_options(DEFAULT_NETWORKS["Lidar-v0"]),
)
LIDAR_SHARED_V0 = EnvEntry(
    id="Lidar-Shared-v0",
    description="LIDAR keyframes over a cellular-like uplink shared by 4 robots, with burst losses",
    make=_maker("Lidar-Shared-v0"),
    options=lidar_options(DEFAULT_NETWORKS["Lidar-Shared-v0"]),
)
