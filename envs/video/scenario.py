"""The ``Video-v0`` scenario: replay a trace bank built from recorded video by real detectors.

The default bank ships inside offbench (``data/video_v0.parquet``: numbers only, no pixels), so
``offbench.make_env("Video-v0")`` needs none of the ``video`` extra's packages. ``traces=FILE``
replays a user's bank instead, built from their own clips by the same builder
(:func:`offbench.envs.video.builder.build_video_bank`). A bank records which traces belong to which
split; a plain traces file without that record can still be replayed, one file per split through
a ``{split}`` placeholder in its path.
"""

from __future__ import annotations

from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import Any


from offbench.options import Option, validate_options
from offbench.registry import EnvEntry
from offbench.envs.links import make_link, network_option
from offbench.envs.offload import DEFAULT_BUDGET_FRACS, OffloadEnv
from offbench.envs.rewards import LOSSES, REWARD_PRESETS, reward_preset
from offbench.envs.traces import SPLIT_PLACEHOLDER, TraceBank, check_trace_path, load_split_traces
from offbench.envs.video.bank import select_traces, split_rows

__all__ = ["make_video", "load_bank", "default_bank_path", "VIDEO_OPTIONS", "VIDEO_V0", "ENV_ID"]

ENV_ID = "Video-v0"
_BANK_FILE = "video_v0.parquet"


def default_bank_path() -> Path:
    """Path of the bank shipped with offbench."""
    return Path(str(resources.files("offbench.envs.video") / "data" / _BANK_FILE))


@lru_cache(maxsize=8)
def _read(path: str, mtime_ns: int, size: int) -> TraceBank:
    # Keyed on the file's mtime and size so an edited file is read again.
    return TraceBank.from_parquet(path)


def load_bank(path: str | Path | None = None) -> TraceBank:
    """Read a trace bank (the shipped one by default); banks are cached per file.

    Raises:
        TraceFileError: if the file is missing or not a valid traces file.
    """
    path = Path(path) if path is not None else default_bank_path()
    try:
        stat = path.stat()
    except OSError:
        return TraceBank.from_parquet(path)  # raises TraceFileError naming the file
    return _read(str(path.resolve()), stat.st_mtime_ns, stat.st_size)


def _split_bank(traces: str | None, split: str) -> TraceBank:
    if traces is not None and SPLIT_PLACEHOLDER in check_trace_path(traces):
        return load_split_traces(traces, split)
    bank = load_bank(traces)
    if isinstance(bank.provenance.get("splits"), dict):
        return select_traces(bank, split_rows(bank, split))
    # A plain traces file: the test split replays it, the others too but with a warning.
    return load_split_traces(str(traces), split)


def make_video(
    *,
    num_envs: int = 1,
    seed: int = 0,
    split: str = "test",
    reward: str = "paper-code",
    loss: str | None = None,
    alpha: float | None = None,
    beta: float | None = None,
    costs: tuple[float, float, float, float] | None = None,
    budget_fracs: tuple[float, ...] = DEFAULT_BUDGET_FRACS,
    traces: str | None = None,
    privileged: bool = False,
    network: Any = "instant",
    step_seconds: float = 0.1,
    env_id: str = ENV_ID,
) -> OffloadEnv:
    """Build a recorded-video env (paper protocol: one decision per step).

    Args:
        num_envs: batch size.
        seed: seed of the env's reset generator.
        split: ``train``, ``val`` or ``test`` traces (disjoint frame ranges of the clips).
        reward: reward preset (``paper-code``, the default, or ``paper-text``).
        loss, alpha, beta, costs: override parts of the preset.
        budget_fracs: the budget fractions training resets sample from.
        traces: a bank to replay instead of the shipped one (``offbench traces build-video``
            output, or any traces file; ``{split}`` in the path selects one file per split).
        privileged: emit the episode identity under ``"privileged"`` (for the oracle only).
        network: the link to the cloud (``offbench.envs.links.make_link`` spec; default the
            paper's instant link). A cloud query uploads that step's frame as a JPEG: the bank's
            per-step ``payload_bytes``.
        step_seconds: seconds per time step (the link's clock).
        env_id: registry id to record.

    Returns:
        An :class:`OffloadEnv`; ``env.bank.provenance`` says where every trace came from.
    """
    rewards = reward_preset(reward, loss=loss, alpha=alpha, beta=beta, costs=costs)
    bank = _split_bank(traces, split)
    return OffloadEnv(
        bank,
        num_envs=num_envs,
        protocol="paper",
        reward=rewards,
        budget_fracs=tuple(budget_fracs),
        link=make_link(network, step_seconds=step_seconds),
        privileged=privileged,
        env_id=env_id,
        seed=seed,
    )


#: The options of ``Video-v0`` (``--env-opt KEY=VALUE``).
VIDEO_OPTIONS: dict[str, Option] = {
    "reward": Option("str", default="paper-code", choices=tuple(REWARD_PRESETS), doc="reward preset"),
    "loss": Option("str", default=None, choices=tuple(LOSSES), nullable=True, doc="loss (default: the preset's)"),
    "alpha": Option("float", default=None, low=0.0, nullable=True, doc="weight of the loss"),
    "beta": Option("float", default=None, low=0.0, nullable=True, doc="weight of the action cost"),
    "costs": Option("list[float]", default=None, low=0.0, length=4, nullable=True, doc="cost of actions 0-3"),
    "budget_fracs": Option(
        "list[float]", default=DEFAULT_BUDGET_FRACS, low=0.0, high=1.0, low_open=True, unique=True,
        doc="budget fractions training resets sample from",
    ),
    "traces": Option(
        "path", default=None, nullable=True, validator=check_trace_path,
        doc="a trace bank to replay instead of the shipped one ({split} selects one file per split)",
    ),
    "privileged": Option("bool", default=False, doc="emit the episode identity for the oracle"),
    "network": network_option("instant"),
    "step_seconds": Option(
        "float", default=0.1, low=0.0, low_open=True, doc="seconds per time step (the link's clock)"
    ),
}


def _make_video_v0(*, num_envs: int = 1, seed: int = 0, split: str = "test", **options: Any) -> OffloadEnv:
    checked = validate_options(VIDEO_OPTIONS, options, ENV_ID)
    return make_video(num_envs=num_envs, seed=seed, split=split, env_id=ENV_ID, **checked)


VIDEO_V0 = EnvEntry(
    id=ENV_ID,
    description="recorded video (4 clips): Haar faces on the robot, dlib CNN in the cloud, label = faces in view (0/1/2+)",
    make=_make_video_v0,
    options=VIDEO_OPTIONS,
)
