"""The training loop every built-in learner shares; each algorithm brings its own update.

One batch of a loop is: collect -> count the finished episodes -> scale the rewards -> the
algorithm's update -> ``collector.update_policy_weights_()`` -> log a row of ``train.csv`` -> stop
at the time limit. Around it the loop makes the collector, shuts it down whatever happens, writes
``train.csv`` and saves the weights. Two kinds:

* :class:`OnPolicyLoop` (a2c-lstm, ppo, ppo-lstm): ``update(batch)`` learns from the batch just
  collected, an ``[envs, time]`` tensordict without the keys only collection needed.
* :class:`OffPolicyLoop` (dqn): the batch's transitions go into a replay buffer first, and
  ``update(buffer, frames)`` learns from the buffer.

An update returns the figures to log for its batch (losses, gradient norm, exploration rate) as
tensors or numbers; they are read when the row is logged, after the weights are synced.

Code that runs a learner may also ask to be called after every batch (:func:`after_each_batch`):
``offbench tune`` reads intermediate validation returns there, for its pruner. Without such a
callback a loop runs exactly as before.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from contextvars import ContextVar
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import RandomSampler

from offbench.algorithms.common import TrainLog, save_weights, train_collector
from offbench.algorithms.config import LearnerConfig
from offbench.contract import BuildContext

__all__ = ["Figures", "BatchCallback", "OnPolicyLoop", "OffPolicyLoop", "after_each_batch", "scale_rewards"]

#: What an update returns: name -> value (a tensor or a number), one column each in ``train.csv``.
Figures = Mapping[str, "torch.Tensor | float"]
#: ``callback(frames, total_frames)``: called after a batch, with the frames collected so far and
#: the training budget.
BatchCallback = Callable[[int, int], None]

_AFTER_BATCH: ContextVar[tuple[BatchCallback, ...]] = ContextVar("offbench_after_batch", default=())


@contextmanager
def after_each_batch(callback: BatchCallback) -> Iterator[None]:
    """Call ``callback(frames, total_frames)`` after every batch of every loop run inside the block.

    It runs once the batch's update is done, the weights are synced and the row is logged. It may
    read the policy (play it on validation episodes, say) but must leave its weights and torch's
    global random state as it found them (``torch.random.fork_rng``), so that training computes
    what it computes without it. An exception it raises stops training: the collector is shut
    down, ``train.csv`` written, no weights saved, and the exception goes on to the caller.
    """
    token = _AFTER_BATCH.set((*_AFTER_BATCH.get(), callback))
    try:
        yield
    finally:
        _AFTER_BATCH.reset(token)


def scale_rewards(batch: TensorDictBase, scale: float) -> None:
    """Multiply the batch's ``("next", "reward")`` by ``scale``, in the batch: learners learn on
    scaled rewards (returns of hundreds make a critic slow to fit); the logged returns are the
    env's own, summed by ``RewardSum`` while collecting."""
    batch.set(("next", "reward"), batch.get(("next", "reward")) * scale)


class _TrainingLoop:
    """Collector, log, time limit, weight sync, shutdown and saving, for either kind of loop.

    Args:
        ctx: the cell's build context (its resolved config is what the weights file records).
        policy: the policy being trained, in place (its weights are saved at the end).
        run_dir: where ``train.csv`` and ``policy.pt`` go.
        config: the learner's typed config (budget, batch shape, time limit, reward scale).
        env: the training env, with ``RewardSum`` (and what the policy needs) appended.
        actor: the module the collector runs (the policy, or the policy with exploration).
        **collector_options: more keyword arguments of the collector (``init_random_frames``).
    """

    def __init__(
        self,
        ctx: BuildContext,
        policy: nn.Module,
        run_dir: str | Path,
        config: LearnerConfig,
        env: Any,
        actor: nn.Module,
        **collector_options: Any,
    ) -> None:
        self.ctx = ctx
        self.policy = policy
        self.run_dir = Path(run_dir)
        self.config = config
        self.collector = train_collector(env, actor, config.batch_frames, config.total_frames, **collector_options)

    def _train(self, learn: Callable[[TensorDictBase, int], Figures]) -> dict[str, Any]:
        """The loop itself: ``learn(batch, frames)`` is the kind's step between collect and sync."""
        config = self.config
        log = TrainLog(self.run_dir, config.total_frames, time_limit=config.time_limit,
                       return_window=config.num_envs, progress=self.ctx.progress)
        callbacks = _AFTER_BATCH.get()
        try:
            for batch in self.collector:
                frames = log.episodes(batch)
                figures = learn(batch, frames)
                self.collector.update_policy_weights_()
                log.log(**figures)
                for callback in callbacks:
                    callback(frames, config.total_frames)
                if log.out_of_time():
                    break
        finally:
            self.collector.shutdown()
            summary = log.close()
        save_weights(self.policy, self.run_dir, config.learner, self.ctx.config)
        return summary


class OnPolicyLoop(_TrainingLoop):
    """The loop of a learner that learns from each batch once it is collected.

    Each batch drops ``drop_keys`` (what only collection needed, e.g. the critic's LSTM output
    that the update recomputes over the whole sequence) and has its rewards scaled by
    ``config.reward_scale`` before ``update(batch)``.

    Args:
        drop_keys: keys removed from each batch before the update.
        (the rest as :class:`_TrainingLoop`)
    """

    def __init__(
        self,
        ctx: BuildContext,
        policy: nn.Module,
        run_dir: str | Path,
        config: LearnerConfig,
        env: Any,
        actor: nn.Module,
        *,
        drop_keys: Sequence[str] = (),
    ) -> None:
        super().__init__(ctx, policy, run_dir, config, env, actor)
        self.drop_keys = tuple(drop_keys)

    def run(self, update: Callable[[TensorDictBase], Figures]) -> dict[str, Any]:
        """Train until the budget (or the time limit) is spent; returns the summary for run.json.

        Args:
            update: ``update(batch) -> figures``: the algorithm's learning step on one batch.
        """

        def learn(batch: TensorDictBase, frames: int) -> Figures:
            batch = batch.exclude(*self.drop_keys)
            scale_rewards(batch, self.config.reward_scale)
            return update(batch)

        return self._train(learn)


class OffPolicyLoop(_TrainingLoop):
    """The loop of a learner that learns from a replay buffer.

    Each batch has its rewards scaled by ``config.reward_scale``; its transitions (``keys``, every
    frame flattened) go into the replay buffer, and then ``update(buffer, frames)`` runs, with the
    frames collected so far (for a warm-up of random frames, say).

    Args:
        buffer_size: capacity of the replay buffer (uniform sampling).
        keys: what a transition keeps of a batch.
        init_random_frames: frames collected with random actions before the actor takes over
            (the collector's option).
        (the rest as :class:`_TrainingLoop`)
    """

    def __init__(
        self,
        ctx: BuildContext,
        policy: nn.Module,
        run_dir: str | Path,
        config: LearnerConfig,
        env: Any,
        actor: nn.Module,
        *,
        buffer_size: int,
        keys: Sequence[Any],
        init_random_frames: int = 0,
    ) -> None:
        super().__init__(ctx, policy, run_dir, config, env, actor, init_random_frames=init_random_frames)
        self.buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(buffer_size), sampler=RandomSampler())
        self.keys = tuple(keys)

    def run(self, update: Callable[[TensorDictReplayBuffer, int], Figures]) -> dict[str, Any]:
        """Train until the budget (or the time limit) is spent; returns the summary for run.json.

        Args:
            update: ``update(buffer, frames) -> figures``: the algorithm's learning step after a
                batch went into the buffer.
        """

        def learn(batch: TensorDictBase, frames: int) -> Figures:
            scale_rewards(batch, self.config.reward_scale)
            self.buffer.extend(batch.select(*self.keys).reshape(-1))
            return update(self.buffer, frames)

        return self._train(learn)
