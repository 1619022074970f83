"""The one batched offloading env every scenario runs on.

:class:`OffloadEnv` is a TorchRL ``EnvBase`` with ``batch_size=[num_envs]``: pure torch, every step
a handful of vectorised ops over the batch. Scenarios differ only in what they feed it: a
:class:`~offbench.envs.traces.TraceBank`, a :class:`~offbench.envs.rewards.RewardModel`, a
:class:`~offbench.envs.network.NetworkModel` and a protocol. The exact dynamics are in
``docs/dynamics.md``.
"""

from __future__ import annotations

from typing import Any, Callable

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from .network import LOST, FixedBudget, NetworkModel
from .rewards import NO_PREDICTION, RewardModel, reward_preset
from .traces import TraceBank

__all__ = ["OffloadEnv", "PROTOCOLS", "budget_from_fraction", "DEFAULT_BUDGET_FRACS"]

PROTOCOLS = ("paper", "staged")

#: The paper's budget fractions N_budget / T.
DEFAULT_BUDGET_FRACS = (0.1, 0.2, 0.5, 0.7, 1.0)

_INFO_FLOAT = ("loss", "cost", "cloud_delay", "bytes_sent")
_INFO_BOOL = ("correct", "scored", "robot_query", "cloud_query")
_PRIVILEGED_TRACE = ("label", "robot_pred", "robot_conf", "cloud_pred", "cloud_conf")


def budget_from_fraction(frac: float | torch.Tensor, horizon: int) -> int | torch.Tensor:
    """Cloud queries allowed for a budget fraction: ``round(frac * T)``.

    Raises:
        ValueError: if a fraction lies outside (0, 1].
    """
    if isinstance(frac, torch.Tensor):
        if ((frac <= 0) | (frac > 1)).any():
            raise ValueError("budget fractions must lie in (0, 1]")
        return torch.round(frac.to(torch.float64) * horizon).to(torch.int64)
    if not 0.0 < float(frac) <= 1.0:
        raise ValueError(f"budget fraction {frac} is outside (0, 1]")
    return int(round(float(frac) * horizon))


class OffloadEnv(EnvBase):
    """Batched offloading MDP over a trace bank.

    Args:
        bank: the traces to replay.
        num_envs: batch size.
        protocol: ``"paper"`` (one decision per time step) or ``"staged"`` (queries do not end the
            time step; see docs/dynamics.md).
        reward: a :class:`RewardModel` or a preset name (default ``"paper-code"``).
        budget_fracs: budget fractions a reset samples from (uniformly).
        network: factory ``(num_envs) -> NetworkModel``; default :class:`FixedBudget`.
        privileged: also emit the whole episode's trace under ``"privileged"`` (for the oracle).
        initial_cloud_label: staged protocol only: the cloud cache starts with the true label of
            x_0 (the published code's quirk).
        env_id: registry id, recorded in metadata.
        seed: seed of the env's own ``torch.Generator`` (used by resets).
    """

    _supports_set_state = False

    def __init__(
        self,
        bank: TraceBank,
        *,
        num_envs: int = 1,
        protocol: str = "paper",
        reward: RewardModel | str = "paper-code",
        budget_fracs: tuple[float, ...] = DEFAULT_BUDGET_FRACS,
        network: Callable[[int], NetworkModel] | None = None,
        privileged: bool = False,
        initial_cloud_label: bool = False,
        env_id: str = "Offload",
        seed: int = 0,
    ) -> None:
        if protocol not in PROTOCOLS:
            raise ValueError(f"unknown protocol {protocol!r}; choose one of {PROTOCOLS}")
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        if not budget_fracs:
            raise ValueError("budget_fracs must not be empty")
        for frac in budget_fracs:
            budget_from_fraction(frac, bank.horizon)
        if initial_cloud_label and protocol != "staged":
            raise ValueError("initial_cloud_label is a quirk of the staged protocol only")
        super().__init__(batch_size=torch.Size([num_envs]), device="cpu")
        self.bank = bank
        self.env_id = env_id
        self.protocol = protocol
        self.staged = protocol == "staged"
        self.reward_model = reward_preset(reward) if isinstance(reward, str) else reward
        self.budget_fracs = tuple(float(f) for f in budget_fracs)
        self.privileged = privileged
        self.initial_cloud_label = initial_cloud_label
        self.num_envs = num_envs
        self.horizon = bank.horizon
        self.network = (network or FixedBudget)(num_envs)

        # Flattened [N * T] views: one index per (trace, step) makes every gather a single op.
        self._label = bank.label.reshape(-1)
        self._rp = bank.robot_pred.reshape(-1)
        self._rc = bank.robot_conf.reshape(-1)
        self._cp = bank.cloud_pred.reshape(-1)
        self._cc = bank.cloud_conf.reshape(-1)
        self._features = bank.features.reshape(-1, bank.features.shape[-1])
        self._dist = bank.pairwise_distance().reshape(-1) if bank.embedding is not None else None
        self._penalty = self.reward_model.action_penalty()
        self._loss_fn = self.reward_model.loss_fn()
        self._frac_values = torch.tensor(self.budget_fracs, dtype=torch.float64)

        self.observation_names = self._observation_names()
        self._make_specs()
        self._init_state()
        self.clear_schedule()
        self._set_seed(seed)

    # ------------------------------------------------------------------ specs
    def _observation_names(self) -> tuple[str, ...]:
        names = list(self.bank.feature_names)
        for who in ("robot", "cloud"):
            names += [f"{who}_label", f"{who}_conf"]
            if self._dist is not None:
                names.append(f"{who}_dist")
            names.append(f"{who}_age")
        names += ["budget_frac", "budget_left", "time_left"]
        if self.staged:
            names += ["robot_queried", "cloud_queried"]
        return tuple(names)

    def obs_index(self, name: str) -> int:
        """Column of a named entry of ``"observation"`` (see :attr:`observation_names`)."""
        try:
            return self.observation_names.index(name)
        except ValueError:
            raise KeyError(f"{name!r} is not in this env's observation {self.observation_names}") from None

    def _make_specs(self) -> None:
        b = self.batch_size
        n_obs = len(self.observation_names)
        feats = self.bank.features
        bounded = feats.numel() == 0 or (float(feats.min()) >= 0.0 and float(feats.max()) <= 1.0)
        obs_spec = (
            Bounded(low=0.0, high=1.0, shape=(*b, n_obs), dtype=torch.float32)
            if bounded
            else Unbounded(shape=(*b, n_obs), dtype=torch.float32)
        )
        info = Composite(
            **{k: Unbounded(shape=b, dtype=torch.float32) for k in _INFO_FLOAT},
            **{k: Categorical(2, shape=b, dtype=torch.bool) for k in _INFO_BOOL},
            action=Categorical(4, shape=b, dtype=torch.int64),
            t=Bounded(low=0, high=self.horizon, shape=b, dtype=torch.int64),
            episode=Unbounded(shape=b, dtype=torch.int64),
            shape=b,
        )
        spec = Composite(
            observation=obs_spec,
            action_mask=Binary(n=4, shape=(*b, 4), dtype=torch.bool),
            info=info,
            shape=b,
        )
        if self.privileged:
            horizon = self.horizon
            spec["privileged"] = Composite(
                row=Bounded(low=0, high=self.bank.num_traces - 1, shape=b, dtype=torch.int64),
                trace_id=Unbounded(shape=b, dtype=torch.int64),
                budget=Bounded(low=0, high=horizon, shape=b, dtype=torch.int64),
                decision=Bounded(low=0, high=3 * horizon, shape=b, dtype=torch.int64),
                shape=b,
            )
        self.observation_spec = spec
        self.action_spec = Categorical(4, shape=b, dtype=torch.int64)
        self.reward_spec = Unbounded(shape=(*b, 1), dtype=torch.float32)
        self.done_spec = Composite(
            done=Categorical(2, shape=(*b, 1), dtype=torch.bool),
            terminated=Categorical(2, shape=(*b, 1), dtype=torch.bool),
            truncated=Categorical(2, shape=(*b, 1), dtype=torch.bool),
            shape=b,
        )

    # ------------------------------------------------------------------ state
    def _init_state(self) -> None:
        n = self.num_envs
        zeros_l = torch.zeros(n, dtype=torch.int64)
        self._row = zeros_l.clone()
        self._t = zeros_l.clone()
        self._decision = zeros_l.clone()
        self._budget = zeros_l.clone()
        self._episode = torch.full((n,), -1, dtype=torch.int64)
        self._r_pred = torch.full((n,), NO_PREDICTION, dtype=torch.int64)
        self._r_conf = torch.zeros(n)
        self._r_tau = torch.full((n,), -1, dtype=torch.int64)
        self._c_pred = self._r_pred.clone()
        self._c_conf = self._r_conf.clone()
        self._c_tau = self._r_tau.clone()
        # A cloud answer in flight: the step it was asked for and the step it arrives at.
        self._p_tau = self._r_tau.clone()
        self._p_arrival = self._r_tau.clone()
        self._rq = torch.zeros(n, dtype=torch.bool)
        self._cq = torch.zeros(n, dtype=torch.bool)
        self._arange = torch.arange(n)

    def _set_seed(self, seed: int | None) -> None:
        self._seed = 0 if seed is None else int(seed)
        self.rng = torch.Generator().manual_seed(self._seed)

    # --------------------------------------------------------------- schedule
    def set_schedule(
        self,
        rows: torch.Tensor,
        budgets: torch.Tensor,
        episode_ids: torch.Tensor | None = None,
    ) -> None:
        """Fix the episodes the next resets play, for evaluation.

        Episode ``i`` goes to slot ``i % num_envs``; each slot plays its episodes in order and,
        when they run out, samples episodes as in training (their ``info.episode`` is -1).
        Call :meth:`reset` afterwards.

        Args:
            rows: ``[E]`` bank rows.
            budgets: ``[E]`` cloud queries allowed (integers in [0, T]).
            episode_ids: ``[E]`` ids written to ``info.episode`` (default ``0..E-1``).
        """
        rows = torch.as_tensor(rows, dtype=torch.int64)
        budgets = torch.as_tensor(budgets, dtype=torch.int64)
        if rows.shape != budgets.shape or rows.ndim != 1:
            raise ValueError("rows and budgets must be 1-d tensors of the same length")
        if rows.numel() and (int(rows.min()) < 0 or int(rows.max()) >= self.bank.num_traces):
            raise ValueError(f"schedule rows must lie in [0, {self.bank.num_traces - 1}]")
        if budgets.numel() and (int(budgets.min()) < 0 or int(budgets.max()) > self.horizon):
            raise ValueError(f"schedule budgets must lie in [0, {self.horizon}]")
        ids = torch.arange(rows.numel()) if episode_ids is None else torch.as_tensor(episode_ids)
        per_slot = -(-rows.numel() // self.num_envs)
        shape = (per_slot, self.num_envs)
        pad = per_slot * self.num_envs - rows.numel()

        def lay(x: torch.Tensor) -> torch.Tensor:
            return torch.cat([x, x.new_full((pad,), -1)]).reshape(shape).T.contiguous()

        self._sched_rows, self._sched_budget, self._sched_episode = lay(rows), lay(budgets), lay(ids)
        self._sched_pos = torch.zeros(self.num_envs, dtype=torch.int64)

    def clear_schedule(self) -> None:
        """Go back to sampling every episode (training mode)."""
        empty = torch.full((self.num_envs, 0), -1, dtype=torch.int64)
        self._sched_rows = self._sched_budget = self._sched_episode = empty
        self._sched_pos = torch.zeros(self.num_envs, dtype=torch.int64)

    # ------------------------------------------------------------------ reset
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        mask = None if tensordict is None else tensordict.get("_reset", None)
        mask = (
            torch.ones(self.num_envs, dtype=torch.bool)
            if mask is None
            else mask.reshape(self.num_envs).clone()
        )
        n = self.num_envs
        # Draw for every slot so the generator advances the same way whichever slots reset.
        rows = torch.randint(self.bank.num_traces, (n,), generator=self.rng)
        fracs = self._frac_values[torch.randint(len(self.budget_fracs), (n,), generator=self.rng)]
        budgets = torch.round(fracs * self.horizon).to(torch.int64)
        episode = torch.full((n,), -1, dtype=torch.int64)
        if self._sched_rows.shape[1]:
            pos = self._sched_pos.clamp(max=self._sched_rows.shape[1] - 1)
            planned = self._sched_rows[self._arange, pos]
            take = mask & (self._sched_pos < self._sched_rows.shape[1]) & (planned >= 0)
            rows = torch.where(take, planned, rows)
            budgets = torch.where(take, self._sched_budget[self._arange, pos], budgets)
            episode = torch.where(take, self._sched_episode[self._arange, pos], episode)
            self._sched_pos = self._sched_pos + (mask & (self._sched_pos < self._sched_rows.shape[1])).long()

        self._row = torch.where(mask, rows, self._row)
        self._budget = torch.where(mask, budgets, self._budget)
        self._episode = torch.where(mask, episode, self._episode)
        zero = torch.zeros_like(self._t)
        self._t = torch.where(mask, zero, self._t)
        self._decision = torch.where(mask, zero, self._decision)
        empty = torch.full_like(self._r_pred, NO_PREDICTION)
        self._r_pred = torch.where(mask, empty, self._r_pred)
        self._r_conf = torch.where(mask, 0.0, self._r_conf)
        self._r_tau = torch.where(mask, -1, self._r_tau)
        if self.initial_cloud_label:
            first = self._label[self._row * self.horizon]
            self._c_pred = torch.where(mask, first, self._c_pred)
            self._c_conf = torch.where(mask, 1.0, self._c_conf)
            self._c_tau = torch.where(mask, 0, self._c_tau)
        else:
            self._c_pred = torch.where(mask, empty, self._c_pred)
            self._c_conf = torch.where(mask, 0.0, self._c_conf)
            self._c_tau = torch.where(mask, -1, self._c_tau)
        self._p_tau = torch.where(mask, -1, self._p_tau)
        self._p_arrival = torch.where(mask, -1, self._p_arrival)
        self._rq = self._rq & ~mask
        self._cq = self._cq & ~mask
        self.network.reset(mask, self._budget)

        out = self._observe()
        false = torch.zeros(n, 1, dtype=torch.bool)
        out.update(
            {
                "info": self._blank_info(),
                "done": false,
                "terminated": false.clone(),
                "truncated": false.clone(),
            }
        )
        return self._wrap(out)

    def _blank_info(self) -> dict[str, torch.Tensor]:
        n = self.num_envs
        return {
            **{k: torch.zeros(n) for k in _INFO_FLOAT},
            **{k: torch.zeros(n, dtype=torch.bool) for k in _INFO_BOOL},
            "action": torch.zeros(n, dtype=torch.int64),
            "t": self._t.clone(),
            "episode": self._episode.clone(),
        }

    # ------------------------------------------------------------------- step
    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        horizon = self.horizon
        action = tensordict.get("action").reshape(self.num_envs).long()
        # Stepping a finished episode without a reset is the caller's error; keep indices valid.
        t = self._t.clamp(max=horizon - 1)
        idx = self._row * horizon + t

        # Conversion rules of docs/dynamics.md: no budget turns a cloud query into a robot query;
        # in the staged protocol a repeated query in the same time step becomes the matching reuse.
        can_cloud = self.network.can_query()
        action = torch.where((action == 3) & ~can_cloud, 2, action)
        if self.staged:
            action = torch.where((action == 2) & self._rq, 0, action)
            action = torch.where((action == 3) & self._cq, 1, action)
        robot_query = action == 2
        cloud_query = action == 3

        self._r_pred = torch.where(robot_query, self._rp[idx], self._r_pred)
        self._r_conf = torch.where(robot_query, self._rc[idx], self._r_conf)
        self._r_tau = torch.where(robot_query, t, self._r_tau)

        delay = self.network.request(cloud_query)
        now = cloud_query & (delay == 0)
        self._c_pred = torch.where(now, self._cp[idx], self._c_pred)
        self._c_conf = torch.where(now, self._cc[idx], self._c_conf)
        self._c_tau = torch.where(now, t, self._c_tau)
        later = cloud_query & (delay > 0)
        if later.any():
            self._p_tau = torch.where(later, t, self._p_tau)
            self._p_arrival = torch.where(later, t + delay, self._p_arrival)

        uses_robot = (action == 0) | (action == 2)
        out_pred = torch.where(uses_robot, self._r_pred, self._c_pred)
        out_conf = torch.where(uses_robot, self._r_conf, self._c_conf)
        label = self._label[idx]
        if self.staged:
            scored = action <= 1
            self._rq = (self._rq | robot_query) & ~scored
            self._cq = (self._cq | cloud_query) & ~scored
        else:
            scored = torch.ones_like(robot_query)
        loss = self._loss_fn(out_pred, out_conf, label, self.bank.num_classes)
        loss = torch.where(scored, loss, 0.0)
        cost = self._penalty[action]
        reward = -self.reward_model.alpha * loss - cost

        self._t = t + scored.long()
        self._decision = self._decision + 1
        self.network.advance(scored)
        if later.any() or (self._p_tau >= 0).any():
            self._deliver()
        done = (self._t >= horizon).unsqueeze(-1)

        out = self._observe()
        delay_f = torch.where(delay == LOST, float("inf"), delay.to(torch.float32))
        out.update(
            {
                "reward": reward.unsqueeze(-1),
                "done": done,
                "terminated": done.clone(),
                "truncated": torch.zeros_like(done),
                "info": {
                        "loss": loss,
                        "cost": cost,
                        "cloud_delay": torch.where(cloud_query, delay_f, 0.0),
                        "bytes_sent": cloud_query.to(torch.float32) * self.network.bytes_per_query,
                        "correct": scored & (out_pred == label),
                        "scored": scored,
                        "robot_query": robot_query,
                        "cloud_query": cloud_query,
                        "action": action,
                        "t": t,
                        "episode": self._episode.clone(),
                },
            }
        )
        return self._wrap(out)

    def _deliver(self) -> None:
        """Answers that have arrived by the current time step enter the cloud cache."""
        arrived = (self._p_tau >= 0) & (self._p_arrival <= self._t)
        p_idx = self._row * self.horizon + self._p_tau.clamp(min=0)
        self._c_pred = torch.where(arrived, self._cp[p_idx], self._c_pred)
        self._c_conf = torch.where(arrived, self._cc[p_idx], self._c_conf)
        self._c_tau = torch.where(arrived, self._p_tau, self._c_tau)
        self._p_tau = torch.where(arrived, -1, self._p_tau)

    # ------------------------------------------------------------ observation
    def _observe(self) -> dict[str, Any]:
        horizon = self.horizon
        t = self._t.clamp(max=horizon - 1)
        idx = self._row * horizon + t
        cols: list[torch.Tensor] = []
        if self._features.shape[1]:
            cols.extend(self._features[idx].unbind(-1))
        k = float(self.bank.num_classes)
        t_f = self._t.to(torch.float32)
        for pred, conf, tau in (
            (self._r_pred, self._r_conf, self._r_tau),
            (self._c_pred, self._c_conf, self._c_tau),
        ):
            filled = tau >= 0
            cols.append((pred + 1).to(torch.float32) / k)
            cols.append(conf)
            if self._dist is not None:
                d = self._dist[idx * horizon + tau.clamp(min=0)]
                cols.append(torch.where(filled, d, 1.0))
            cols.append(torch.where(filled, (t_f - tau) / horizon, 1.0).clamp(0.0, 1.0))
        left = self.network.budget_left()
        cols.append(self._budget.to(torch.float32) / horizon)
        cols.append(left.to(torch.float32) / horizon)
        cols.append((horizon - t_f) / horizon)
        if self.staged:
            cols.append(self._rq.to(torch.float32))
            cols.append(self._cq.to(torch.float32))
        obs = torch.stack(cols, dim=-1)

        can_cloud = self.network.can_query()
        if self.staged:
            robot_free, cloud_ok = ~self._rq, can_cloud & ~self._cq
        else:
            robot_free, cloud_ok = torch.ones_like(self._rq), can_cloud
        mask = torch.stack([self._r_tau >= 0, self._c_tau >= 0, robot_free, cloud_ok], dim=-1)
        out: dict[str, Any] = {"observation": obs, "action_mask": mask}
        if self.privileged:
            out["privileged"] = {
                "row": self._row.clone(),
                "trace_id": self.bank.trace_ids[self._row],
                "budget": self._budget.clone(),
                "decision": self._decision.clone(),
            }
        return out

    def _wrap(self, source: dict[str, Any]) -> TensorDict:
        # The hot path: values are built here with the right shapes, so skip tensordict's checks.
        return TensorDict._new_unsafe(source, batch_size=self.batch_size, device=self.device)

    def episode_trace(self, rows: torch.Tensor) -> dict[str, torch.Tensor]:
        """The whole trace of the episodes replaying bank ``rows`` (privileged: oracle only).

        The ``"privileged"`` key of a privileged env says which row each slot replays; copying
        whole traces into every step would cost more than all the rest of a step, so the oracle
        reads them here, once per episode.

        Returns:
            ``label``, ``robot_pred``, ``robot_conf``, ``cloud_pred``, ``cloud_conf``, each
            ``[len(rows), T]``.
        """
        if not self.privileged:
            raise RuntimeError("episode_trace is for the oracle: build the env with privileged=True")
        return {name: getattr(self.bank, name)[rows] for name in _PRIVILEGED_TRACE}

    # --------------------------------------------------------------- metadata
    def describe(self) -> dict[str, Any]:
        """How this env turns a trace into returns (stored in traces files and run.json)."""
        return {
            "env_id": self.env_id,
            "protocol": self.protocol,
            "horizon": self.horizon,
            "reward": self.reward_model.to_dict(),
            "budget_fracs": list(self.budget_fracs),
            "budget_rule": "N_budget = round(budget_frac * T)",
            "network": self.network.describe(),
            "initial_cloud_label": self.initial_cloud_label,
            "observation_names": list(self.observation_names),
            "dynamics": "docs/dynamics.md",
        }
