"""The ``Video-v0`` scenario: replay a trace bank built from recorded video by real detectors.

The default bank ships inside offbench (``data/video_v0.parquet``: numbers only, no pixels), so
``offbench.make_env("Video-v0")`` needs none of the ``video`` extra's packages. ``traces=FILE``
replays a user's bank instead, built from their own clips by the same builder
(:func:`offbench.envs.video.builder.build_video_bank`). A bank records which traces belong to which
split; a plain traces file without that record can still be replayed, one file per split through
a ``{split}`` placeholder in its path (both read by the one trace loader,
:func:`~offbench.envs.traces.load_split_traces`).

The entry is written the one way of :mod:`offbench.envs.scenario`: its options are the fields of
:class:`VideoConfig`, its data source is :func:`video_bank`.
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from offbench.envs.offload import OffloadEnv
from offbench.envs.scenario import ScenarioConfig, make_scenario_env, option, scenario_entry, shared
from offbench.envs.traces import TraceBank, load_split_traces, read_traces
from offbench.options import Option

__all__ = [
    "VideoConfig",
    "video_bank",
    "make_video",
    "load_bank",
    "default_bank_path",
    "VIDEO_OPTIONS",
    "VIDEO_V0",
    "ENV_ID",
]

ENV_ID = "Video-v0"
_BANK_FILE = "video_v0.parquet"


def default_bank_path() -> Path:
    """Path of the bank shipped with offbench."""
    return Path(str(resources.files("offbench.envs.video") / "data" / _BANK_FILE))


def load_bank(path: str | Path | None = None) -> TraceBank:
    """Read a trace bank (the shipped one by default), every split of it; banks are cached per file.

    Raises:
        TraceFileError: if the file is missing or not a valid traces file.
    """
    return read_traces(path if path is not None else default_bank_path())


@dataclass(frozen=True)
class VideoConfig(ScenarioConfig):
    """The options of ``Video-v0`` (``--env-opt KEY=VALUE``), with their defaults.

    Besides the options every scenario shares (:class:`~offbench.envs.scenario.ScenarioConfig`):
    the link's clock. A cloud query uploads that step's frame as a JPEG: the bank's per-step
    ``payload_bytes``.
    """

    traces: str | None = shared(
        "traces", doc="a trace bank to replay instead of the shipped one ({split} selects one file per split)"
    )
    step_seconds: float = option("float", 0.1, low=0.0, low_open=True, doc="seconds per time step (the link's clock)")


def video_bank(config: VideoConfig, split: str) -> TraceBank:
    """The recorded-video scenario's data source: the shipped bank's traces of ``split``."""
    return load_split_traces(default_bank_path(), split)


#: The options of ``Video-v0``, derived from :class:`VideoConfig`.
VIDEO_OPTIONS: dict[str, Option] = VideoConfig.options()


def make_video(
    *,
    num_envs: int = 1,
    seed: int = 0,
    split: str = "test",
    privileged: bool = False,
    env_id: str = ENV_ID,
    **options: Any,
) -> OffloadEnv:
    """Build a recorded-video env (paper protocol: one decision per step) outside the registry.

    ``offbench.make_env("Video-v0", ...)`` is the usual door; this one also records another
    ``env_id`` (for a user's own bank: ``make_video(traces="my_bank.parquet", env_id="MyVideo-v0")``).

    Args:
        num_envs: batch size.
        seed: seed of the env's reset generator.
        split: ``train``, ``val`` or ``test`` traces (disjoint frame ranges of the clips).
        privileged: emit the episode identity under ``"privileged"`` (for the oracle only).
        env_id: registry id to record.
        **options: the options of :class:`VideoConfig`, checked against their declarations.

    Returns:
        An :class:`OffloadEnv`; ``env.bank.provenance`` says where every trace came from.
    """
    return make_scenario_env(
        VideoConfig.from_options(options, env_id), video_bank, env_id=env_id, num_envs=num_envs, seed=seed,
        split=split, privileged=privileged,
    )


VIDEO_V0 = scenario_entry(
    ENV_ID,
    "recorded video (4 clips): Haar faces on the robot, dlib CNN in the cloud, label = faces in view (0/1/2+)",
    VideoConfig,
    video_bank,
)
