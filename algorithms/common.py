"""Pieces every learning algorithm shares: configs, models from specs, logging, weights.

Each algorithm file (``a2c_lstm.py``, ``ppo.py``, ``dqn.py``) reads top to bottom like TorchRL's
sota-implementations and uses these helpers for the parts that are not the algorithm itself.
"""

from __future__ import annotations

import csv
import math
import time
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs import Compose, InitTracker, TransformedEnv
from torchrl.modules import LSTMModule, MaskedCategorical, ProbabilisticActor
from torchrl.modules.utils import get_primers_from_module

__all__ = [
    "load_algo_config",
    "train_env",
    "train_collector",
    "recurrent_env",
    "masked_actor",
    "lstm_trunk",
    "mlp",
    "TrainLog",
    "WEIGHTS_FILE",
    "TRAIN_FILE",
    "save_weights",
    "load_weights",
    "frames_budget",
]

WEIGHTS_FILE = "policy.pt"
TRAIN_FILE = "train.csv"


def load_algo_config(name: str) -> tuple[dict[str, Any], dict[str, dict[str, Any]], dict[str, dict[str, Any]]]:
    """The ``(defaults, per-env defaults, presets)`` of ``algorithms/configs/<name>.toml``.

    A config file has a ``[defaults]`` table, optional ``[env."<env id>"]`` tables that override
    the defaults for one env, and optional ``[preset.<name>]`` tables (e.g. ``paper``).
    """
    text = resources.files("offbench.algorithms").joinpath("configs", f"{name}.toml").read_text()
    data = tomllib.loads(text)
    return dict(data.get("defaults", {})), dict(data.get("env", {})), dict(data.get("preset", {}))


def frames_budget(config: dict[str, Any]) -> int:
    """Training frames the config asks for (``frames``), at least one collector batch."""
    batch = int(config["num_envs"]) * int(config["rollout"])
    return max(batch, int(config["frames"]) // batch * batch)


def train_env(ctx: Any, config: dict[str, Any]):
    """The training env: the cell's scenario on the train split, seeded from the cell's seed."""
    from offbench.evaluation import derive_seed

    return ctx.make_env(split="train", num_envs=int(config["num_envs"]), seed=derive_seed(ctx.seed, "train"))


def train_collector(env: Any, policy: nn.Module, frames_per_batch: int, total_frames: int, **kwargs: Any) -> Collector:
    """The training collector: one process, everything on the CPU, policy transforms explicit."""
    return Collector(
        env,
        policy,
        frames_per_batch=frames_per_batch,
        total_frames=total_frames,
        auto_register_policy_transforms=False,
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


def mlp(in_features: int, hidden: tuple[int, ...], out_features: int, activation: type[nn.Module] = nn.Tanh) -> nn.Sequential:
    """A plain MLP with orthogonal initialisation (the paper's initialiser)."""
    layers: list[nn.Module] = []
    width = in_features
    for size in hidden:
        linear = nn.Linear(width, size)
        nn.init.orthogonal_(linear.weight, gain=math.sqrt(2))
        nn.init.zeros_(linear.bias)
        layers += [linear, activation()]
        width = size
    head = nn.Linear(width, out_features)
    nn.init.orthogonal_(head.weight, gain=0.01)
    nn.init.zeros_(head.bias)
    layers.append(head)
    return nn.Sequential(*layers)


def lstm_trunk(env: Any, hidden_size: int, prefix: str, out_key: str) -> LSTMModule:
    """An LSTM over ``"observation"`` with its own hidden-state keys (``<prefix>_h``, ``<prefix>_c``)."""
    n_obs = env.observation_spec["observation"].shape[-1]
    return LSTMModule(
        input_size=n_obs,
        hidden_size=hidden_size,
        in_keys=["observation", f"{prefix}_h", f"{prefix}_c"],
        out_keys=[out_key, ("next", f"{prefix}_h"), ("next", f"{prefix}_c")],
    )


def masked_actor(module: TensorDictModuleBase) -> ProbabilisticActor:
    """A categorical policy over ``logits`` that gives masked actions zero probability."""
    return ProbabilisticActor(
        module,
        in_keys={"logits": "logits", "mask": "action_mask"},
        out_keys=["action"],
        distribution_class=MaskedCategorical,
        return_log_prob=True,
    )


def logits_module(in_key: str, in_features: int, hidden: tuple[int, ...]) -> TensorDictModule:
    """``in_key`` -> MLP -> ``logits`` (4 actions)."""
    return TensorDictModule(mlp(in_features, hidden, 4), in_keys=[in_key], out_keys=["logits"])


def save_weights(module: nn.Module, run_dir: Path, extra: dict[str, Any] | None = None) -> Path:
    """Save a policy's weights (and optional metadata) as ``run_dir/policy.pt``, atomically."""
    path = Path(run_dir) / WEIGHTS_FILE
    tmp = path.with_name(f".{path.name}.tmp")
    torch.save({"state_dict": module.state_dict(), **(extra or {})}, tmp)
    tmp.replace(path)
    return path


def load_weights(module: nn.Module, run_dir: Path) -> dict[str, Any]:
    """Load ``run_dir/policy.pt`` into ``module``; returns the saved metadata."""
    payload = torch.load(Path(run_dir) / WEIGHTS_FILE, map_location="cpu", weights_only=True)
    module.load_state_dict(payload.pop("state_dict"))
    return payload


@dataclass
class TrainLog:
    """Learning-curve rows written to ``train.csv`` and a progress line.

    Args:
        run_dir: where ``train.csv`` goes.
        total_frames: the training budget (for the progress bar).
        progress: show a progress bar on stderr.
    """

    run_dir: Path
    total_frames: int
    progress: bool = True
    rows: list[dict[str, float]] = field(default_factory=list)
    _start: float = field(default_factory=time.perf_counter)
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

    def log(self, frames: int, mean_return: float, **losses: float) -> None:
        """Record one batch: frames so far, mean return of the episodes it finished (NaN if none
        did), losses."""
        row = {"frames": frames, "wall_time": round(self.elapsed, 3), "mean_return": mean_return}
        row.update({k: float(v) for k, v in losses.items()})
        self.rows.append(row)
        if self._bar is not None:
            self._bar.update(frames - self._bar.n)
            if not math.isnan(mean_return):  # batches where no episode ended keep the last value
                self._bar.set_postfix_str(f"return {mean_return:.1f}")

    def close(self) -> dict[str, Any]:
        """Write ``train.csv`` and return a summary for run.json."""
        if self._bar is not None:
            self._bar.close()
        path = Path(self.run_dir) / TRAIN_FILE
        tmp = path.with_name(f".{path.name}.tmp")
        names = list(dict.fromkeys(k for row in self.rows for k in row))
        with tmp.open("w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=names)
            writer.writeheader()
            writer.writerows(self.rows)
        tmp.replace(path)
        frames = self.rows[-1]["frames"] if self.rows else 0
        last = [r["mean_return"] for r in self.rows[-5:] if not math.isnan(r["mean_return"])]
        return {
            "frames": frames,
            "seconds": round(self.elapsed, 2),
            "frames_per_s": round(frames / max(self.elapsed, 1e-9), 1),
            "final_mean_return": sum(last) / len(last) if last else float("nan"),
        }


def finished_mean_return(batch: TensorDictBase) -> float:
    """Mean return of the episodes that ended in a batch (NaN if none did); needs ``RewardSum``."""
    done = batch.get(("next", "done")).squeeze(-1)
    if not bool(done.any()):
        return float("nan")
    return float(batch.get(("next", "episode_reward")).squeeze(-1)[done].mean())
