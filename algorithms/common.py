"""What every learning algorithm shares besides its networks and its loop: envs, collector, log, weights.

Each algorithm file (``a2c_lstm.py``, ``ppo.py``, ``dqn.py``) reads top to bottom like TorchRL's
sota-implementations; its config class builds on :mod:`offbench.algorithms.config`, its training
runs in a loop of :mod:`offbench.algorithms.loop`, and both use these helpers.
"""

from __future__ import annotations

import csv
import hashlib
import io
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs import Compose, InitTracker, TransformedEnv
from torchrl.modules.utils import get_primers_from_module

from offbench.atomic import atomic_write
from offbench.errors import one_line
from offbench.schema import TRAIN_FILE, WEIGHTS_FILE

__all__ = [
    "WEIGHTS_FILE",
    "TRAIN_FILE",
    "WeightsFileError",
    "train_env",
    "train_collector",
    "recurrent_env",
    "env_minibatches",
    "TrainLog",
    "save_weights",
    "load_weights",
    "weights_loader",
]

#: Version of the layout of ``policy.pt``; a file with another version is refused.
WEIGHTS_FORMAT = 1


class WeightsFileError(ValueError):
    """A ``policy.pt`` that cannot be loaded into a policy (the message names the file and why)."""


def train_env(ctx: Any, num_envs: int):
    """The training env: the cell's scenario on the train split with ``num_envs`` episodes per
    batch, seeded from the cell's seed."""
    from offbench.evaluation import derive_seed

    return ctx.make_env(split="train", num_envs=num_envs, seed=derive_seed(ctx.seed, "train"))


def train_collector(env: Any, policy: nn.Module, frames_per_batch: int, total_frames: int, **kwargs: Any) -> Collector:
    """The training collector: one process, everything on the CPU, policy transforms explicit.

    The policy is trusted (it is a tensordict module built from the env's specs), which spares the
    collector a check of its outputs at every step. Every learner is done with a batch before it
    asks for the next one, so the collector hands out its own buffer instead of a copy (a copy of a
    recurrent batch, hidden states included, costs more than the env steps that filled it).
    """
    return Collector(
        env,
        policy,
        frames_per_batch=frames_per_batch,
        total_frames=total_frames,
        auto_register_policy_transforms=False,
        trust_policy=True,
        return_same_td=True,
        policy_device="cpu",
        env_device="cpu",
        storing_device="cpu",
        **kwargs,
    )


def recurrent_env(env: Any, module: nn.Module) -> TransformedEnv:
    """Wrap an env with ``InitTracker`` and the primers of every LSTM in ``module``."""
    primers = get_primers_from_module(module)
    transforms = [InitTracker()]
    if primers is not None:
        transforms.append(primers)
    return TransformedEnv(env, Compose(*transforms))


def env_minibatches(num_envs: int, minibatches: int, generator: torch.Generator) -> Iterator[torch.Tensor]:
    """Env indices of each minibatch: a seeded shuffle of the envs, cut into ``minibatches`` parts.

    Minibatches are whole env rows of an ``[envs, time]`` batch, so recurrent updates see every
    episode in order.

    Raises:
        ValueError: if there are more minibatches than envs.
    """
    if minibatches > num_envs:
        raise ValueError(f"minibatches ({minibatches}) cannot exceed num_envs ({num_envs})")
    order = torch.randperm(num_envs, generator=generator)
    yield from order.tensor_split(minibatches)


@dataclass
class TrainLog:
    """Learning-curve rows for ``train.csv``, a progress bar, the time cap and the run summary.

    ``mean_return`` of a row is the mean return of the ``return_window`` most recently finished
    training episodes, so a batch in which no episode ended still has a value; rows start at the
    first batch in which an episode finished.

    Args:
        run_dir: where ``train.csv`` goes.
        total_frames: the training budget (for the progress bar).
        time_limit: seconds of training at most (a safety cap; None for none).
        return_window: how many recent episodes ``mean_return`` averages.
        progress: show a progress bar on stderr.
    """

    run_dir: Path
    total_frames: int
    time_limit: float | None = None
    return_window: int = 100
    progress: bool = True
    rows: list[dict[str, float]] = field(default_factory=list)
    time_limit_hit: bool = False
    _recent: torch.Tensor = field(default_factory=lambda: torch.zeros(0))
    _frames: int = 0
    _start: float = field(default_factory=time.perf_counter)
    _cpu_start: float = field(default_factory=time.process_time)
    _bar: Any = None

    def __post_init__(self) -> None:
        if self.progress:
            from tqdm.auto import tqdm

            # tqdm writes to stderr, beside (not inside) the CLI's own live display of cells.
            self._bar = tqdm(total=self.total_frames, unit="frame", unit_scale=True, desc="training", leave=False)

    @property
    def elapsed(self) -> float:
        """Seconds since training started."""
        return time.perf_counter() - self._start

    def episodes(self, batch: TensorDictBase) -> int:
        """Count a collected batch's frames and remember the returns of the episodes it finished
        (read from ``RewardSum``'s ``episode_reward``); returns the frames collected so far."""
        self._frames += batch.numel()
        done = batch.get(("next", "done")).squeeze(-1)
        finished = batch.get(("next", "episode_reward")).squeeze(-1)[done]
        if finished.numel():
            self._recent = torch.cat([self._recent, finished.to(torch.float32)])[-self.return_window :]
        return self._frames

    def log(self, **values: float | torch.Tensor) -> None:
        """Record one batch's losses (or other figures: numbers or one-element tensors) beside
        frames, wall time and mean return."""
        if self._bar is not None:
            self._bar.update(self._frames - self._bar.n)
        if not self._recent.numel():
            return
        mean_return = float(self._recent.mean())
        row = {"frames": self._frames, "wall_time": round(self.elapsed, 3), "mean_return": mean_return}
        row.update({k: float(v.item() if isinstance(v, torch.Tensor) else v) for k, v in values.items()})
        self.rows.append(row)
        if self._bar is not None:
            self._bar.set_postfix_str(f"return {mean_return:.1f}")

    def out_of_time(self) -> bool:
        """Whether the time limit has been reached (then training stops and the summary says so)."""
        if self.time_limit is not None and self.elapsed >= float(self.time_limit):
            self.time_limit_hit = True
        return self.time_limit_hit

    def close(self) -> dict[str, Any]:
        """Write ``train.csv`` (atomically) and return the training summary for run.json."""
        seconds = self.elapsed
        cpu_seconds = time.process_time() - self._cpu_start
        if self._bar is not None:
            self._bar.close()
        names = list(dict.fromkeys(k for row in self.rows for k in row)) or ["frames", "wall_time", "mean_return"]

        def write(tmp: Path) -> None:
            with tmp.open("w", newline="") as handle:
                writer = csv.DictWriter(handle, fieldnames=names)
                writer.writeheader()
                writer.writerows(self.rows)

        atomic_write(Path(self.run_dir) / TRAIN_FILE, write)
        return {
            "frames": self._frames,
            "seconds": round(seconds, 2),
            "cpu_seconds": round(cpu_seconds, 2),
            "frames_per_s": round(self._frames / max(seconds, 1e-9), 1),
            "frames_per_cpu_s": round(self._frames / max(cpu_seconds, 1e-9), 1),
            "time_limit": self.time_limit,
            "time_limit_hit": self.time_limit_hit,
            "final_mean_return": float(self._recent.mean()) if self._recent.numel() else None,
        }


def _state_digest(state_dict: dict[str, torch.Tensor]) -> str:
    """SHA-256 of every tensor's name, dtype, shape and bytes, in key order."""
    digest = hashlib.sha256()
    for name in sorted(state_dict):
        tensor = state_dict[name].detach().cpu().contiguous()
        digest.update(f"{name}|{tensor.dtype}|{tuple(tensor.shape)}|".encode())
        digest.update(tensor.view(torch.uint8).numpy().tobytes() if tensor.numel() else b"")
    return digest.hexdigest()


def save_weights(module: nn.Module, run_dir: str | Path, algo: str, config: dict[str, Any]) -> Path:
    """Save a policy's weights as ``run_dir/policy.pt``, atomically, with a digest of the weights.

    Args:
        module: the trained policy.
        run_dir: the run directory.
        algo: the algorithm id (a file is only ever loaded into that algorithm's policy).
        config: the resolved config the policy was built and trained with.
    """
    state_dict = {k: v.detach().clone() for k, v in module.state_dict().items()}
    payload = {
        "format": WEIGHTS_FORMAT,
        "algo": algo,
        "config": dict(config),
        "digest": _state_digest(state_dict),
        "state_dict": state_dict,
    }
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    return atomic_write(Path(run_dir) / WEIGHTS_FILE, lambda tmp: tmp.write_bytes(buffer.getvalue()))


def load_weights(module: nn.Module, run_dir: str | Path, algo: str) -> dict[str, Any]:
    """Load ``run_dir/policy.pt`` into ``module``, refusing any file that is not exactly what
    :func:`save_weights` wrote for this algorithm and architecture.

    Returns:
        The file's metadata (``algo``, ``config``, ``digest``, ``format``).

    Raises:
        WeightsFileError: (a ``ValueError``) naming the file and the problem: missing, truncated
            or unreadable, modified after it was written, saved by another algorithm, or holding
            tensors that do not fit the policy.
    """
    path = Path(run_dir) / WEIGHTS_FILE
    if not path.is_file():
        raise WeightsFileError(f"{path}: no weights file")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many kinds for a torn or foreign file
        reason = one_line(exc, kind=False)[:160]
        raise WeightsFileError(f"{path} is truncated or not a weights file ({reason})") from None
    required = {"format", "algo", "digest", "state_dict"}
    if not isinstance(payload, dict) or not required <= set(payload):
        raise WeightsFileError(f"{path} is not an offbench weights file (it lacks {', '.join(sorted(required))})")
    if payload["format"] != WEIGHTS_FORMAT:
        raise WeightsFileError(f"{path} has weights format {payload['format']!r}; this offbench reads {WEIGHTS_FORMAT}")
    state_dict = payload["state_dict"]
    if not isinstance(state_dict, dict) or not all(isinstance(v, torch.Tensor) for v in state_dict.values()):
        raise WeightsFileError(f"{path} is not an offbench weights file (its state_dict holds non-tensors)")
    if _state_digest(state_dict) != payload["digest"]:
        raise WeightsFileError(f"{path} was modified after training: its weights do not match their SHA-256 digest")
    if payload["algo"] != algo:
        raise WeightsFileError(f"{path} holds weights of {payload['algo']!r}, not {algo!r}")
    expected = module.state_dict()
    missing = sorted(set(expected) - set(state_dict))
    unexpected = sorted(set(state_dict) - set(expected))
    if missing or unexpected:
        detail = "; ".join(
            part
            for part in (
                f"missing {', '.join(missing[:3])}" if missing else "",
                f"unexpected {', '.join(unexpected[:3])}" if unexpected else "",
            )
            if part
        )
        raise WeightsFileError(f"{path} does not fit this policy ({detail})")
    for name, tensor in state_dict.items():
        if tuple(tensor.shape) != tuple(expected[name].shape):
            raise WeightsFileError(
                f"{path} does not fit this policy: {name} has shape {list(tensor.shape)}, "
                f"the policy's {list(expected[name].shape)}"
            )
    module.load_state_dict(state_dict)
    return {k: v for k, v in payload.items() if k != "state_dict"}


def weights_loader(algo: str) -> Callable[[nn.Module, str | Path], dict[str, Any]]:
    """The ``AlgoEntry.load`` hook of a learner: ``load(policy, run_dir)`` -> the file's metadata."""

    def load(policy: nn.Module, run_dir: str | Path) -> dict[str, Any]:
        return load_weights(policy, run_dir, algo)

    load.__doc__ = f"Load a {algo} run's ``policy.pt`` into ``policy`` (see :func:`load_weights`)."
    return load
