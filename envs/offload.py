"""The one batched offloading env every scenario runs on.

:class:`OffloadEnv` is a TorchRL ``EnvBase`` with ``batch_size=[num_envs]``: pure torch, every step
a handful of vectorised ops over the batch. Scenarios differ only in what they feed it: a
:class:`~offbench.envs.traces.TraceBank`, a :class:`~offbench.envs.rewards.RewardModel`, a budget
model and a :class:`~offbench.envs.links.interface.Link` (see :mod:`offbench.envs.links`) and a protocol.
The exact dynamics are in ``docs/dynamics.md``.

A cloud query is a request: it uploads the step's payload, and the link's plan of the episode
(drawn at reset from the episode's link key) says when its answer enters the cloud cache, or that
it never does, and when the link takes the next request. With the paper's instant link every
answer enters at once and the env runs exactly the paper's dynamics, with no pending state at all.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from offbench.envs.budget import BudgetModel, FixedBudget
from offbench.envs.links.interface import LOST, InstantLink, Link, LinkPlan, LinkPlanError
from offbench.envs.rewards import NO_PREDICTION, RewardModel, reward_preset
from offbench.envs.traces import TraceBank

__all__ = [
    "OffloadEnv", "PROTOCOLS", "budget_from_fraction", "DEFAULT_BUDGET_FRACS", "observation_names", "observation_index", "done_spec",
]

PROTOCOLS = ("paper", "staged")

#: The paper's budget fractions N_budget / T.
DEFAULT_BUDGET_FRACS = (0.1, 0.2, 0.5, 0.7, 1.0)

_INFO_FLOAT = ("loss", "cost", "cloud_answer_delay", "bytes_sent")
_INFO_BOOL = ("correct", "scored", "robot_query", "cloud_query", "masked", "cloud_answer", "lost")
_PRIVILEGED_TRACE = ("label", "robot_pred", "robot_conf", "cloud_pred", "cloud_conf")

# Arrival step of a lost answer inside the env: later than any step, so "arrived by now" is one
# comparison (the plan itself says LOST).
_NEVER = torch.iinfo(torch.int64).max
# Link keys drawn by training resets lie in [0, 2**62).
_KEY_HIGH = 1 << 62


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


def observation_names(bank: TraceBank, *, staged: bool, pending: bool) -> tuple[str, ...]:
    """The observation layout of a robot replaying ``bank`` (docs/dynamics.md).

    The bank's features, then per cache (robot, cloud) its label, confidence, distance (banks with
    an embedding) and age, then the budget and time entries, the staged protocol's query flags, and
    last (so that every other entry keeps its column whatever the link) the pending request's.
    """
    names = list(bank.feature_names)
    for who in ("robot", "cloud"):
        names += [f"{who}_label", f"{who}_conf"]
        if bank.embedding is not None:
            names.append(f"{who}_dist")
        names.append(f"{who}_age")
    names += ["budget_frac", "budget_left", "time_left"]
    if staged:
        names += ["robot_queried", "cloud_queried"]
    if pending:
        names += ["cloud_pending", "pending_age"]
    return tuple(names)


def done_spec(batch: torch.Size) -> Composite:
    """``done``, ``terminated`` and ``truncated`` (``[*batch, 1]`` bool) at the root of an env's specs."""
    return Composite(
        done=Categorical(2, shape=(*batch, 1), dtype=torch.bool),
        terminated=Categorical(2, shape=(*batch, 1), dtype=torch.bool),
        truncated=Categorical(2, shape=(*batch, 1), dtype=torch.bool),
        shape=batch,
    )


def observation_index(names: tuple[str, ...], name: str) -> int:
    """Column of ``name`` in an observation layout ``names``, or a KeyError naming the layout."""
    try:
        return names.index(name)
    except ValueError:
        raise KeyError(f"{name!r} is not in this env's observation {names}") from None


class OffloadEnv(EnvBase):
    """Batched offloading MDP over a trace bank.

    Args:
        bank: the traces to replay.
        num_envs: batch size.
        protocol: ``"paper"`` (one decision per time step) or ``"staged"`` (queries do not end the
            time step; see docs/dynamics.md).
        reward: a :class:`RewardModel` or a preset name (default ``"paper-code"``).
        budget_fracs: budget fractions a reset samples from (uniformly).
        budget_model: factory ``(num_envs) -> BudgetModel``; default :class:`FixedBudget` (the
            paper's ``N_budget`` requests per episode).
        link: the uplink to the cloud; default :class:`InstantLink` (the paper's: every answer
            arrives at once).
        payload_bytes: bytes every cloud request uploads, for banks without per-step
            ``payload_bytes`` (default 0).
        privileged: also emit which episode each slot plays under ``"privileged"`` (for the oracle).
        initial_cloud_label: staged protocol only: the cloud cache starts with the true label of
            x_0 (the published code's quirk).
        env_id: registry id, recorded in metadata.
        seed: seed of the env's own ``torch.Generator`` (used by resets).

    Raises:
        ValueError: for an unknown protocol, an empty or out-of-range budget fraction, a link that
            is not a :class:`Link`, or a payload given both by the bank and as a constant.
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
        budget_model: Callable[[int], BudgetModel] | None = None,
        link: Link | None = None,
        payload_bytes: float | None = None,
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
        if link is not None and not isinstance(link, Link):
            raise ValueError(f"link must be an offbench.envs.links.Link, got {type(link).__name__}")
        if payload_bytes is not None:
            if bank.payload_bytes is not None:
                raise ValueError("the bank has per-step payload_bytes; do not also give a constant payload_bytes")
            if not math.isfinite(float(payload_bytes)) or float(payload_bytes) < 0:
                raise ValueError(f"payload_bytes must be finite and non-negative, got {payload_bytes}")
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
        self.budget_model = (budget_model or FixedBudget)(num_envs)
        self.link = link if link is not None else InstantLink()
        # With the instant link there is never a pending answer: the step skips all link state.
        self.instant_link = self.link.instant

        # Flattened [N * T] views: one index per (trace, step) makes every gather a single op.
        self._label = bank.label.reshape(-1)
        self._rp = bank.robot_pred.reshape(-1)
        self._rc = bank.robot_conf.reshape(-1)
        self._cp = bank.cloud_pred.reshape(-1)
        self._cc = bank.cloud_conf.reshape(-1)
        self._features = bank.features.reshape(-1, bank.features.shape[-1])
        self._dist = bank.pairwise_distance().reshape(-1) if bank.embedding is not None else None
        self._payload_const = 0.0 if payload_bytes is None else float(payload_bytes)
        self._payload_flat = (
            None if bank.payload_bytes is None else bank.payload_bytes.reshape(-1).to(torch.float32)
        )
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
        return observation_names(self.bank, staged=self.staged, pending=not self.instant_link)

    def obs_index(self, name: str) -> int:
        """Column of a named entry of ``"observation"`` (see :attr:`observation_names`)."""
        return observation_index(self.observation_names, name)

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
                link_key=Unbounded(shape=b, dtype=torch.int64),
                shape=b,
            )
        self.observation_spec = spec
        self.action_spec = Categorical(4, shape=b, dtype=torch.int64)
        self.reward_spec = Unbounded(shape=(*b, 1), dtype=torch.float32)
        self.done_spec = done_spec(b)

    # ------------------------------------------------------------------ state
    def _init_state(self) -> None:
        n = self.num_envs
        zeros_l = torch.zeros(n, dtype=torch.int64)
        self._row = zeros_l.clone()
        self._t = zeros_l.clone()
        self._decision = zeros_l.clone()
        self._budget = zeros_l.clone()
        self._link_key = zeros_l.clone()
        self._episode = torch.full((n,), -1, dtype=torch.int64)
        self._r_pred = torch.full((n,), NO_PREDICTION, dtype=torch.int64)
        self._r_conf = torch.zeros(n)
        self._r_tau = torch.full((n,), -1, dtype=torch.int64)
        self._c_pred = self._r_pred.clone()
        self._c_conf = self._r_conf.clone()
        self._c_tau = self._r_tau.clone()
        self._rq = torch.zeros(n, dtype=torch.bool)
        self._cq = torch.zeros(n, dtype=torch.bool)
        self._all_true = torch.ones(n, dtype=torch.bool)
        self._arange = torch.arange(n)
        if not self.instant_link:
            # The episode's link plan, and the request awaiting its answer: the step it was sent
            # at (-1: none) and the step its answer arrives at (_NEVER if lost).
            self._arrival = torch.full((n, self.horizon), _NEVER, dtype=torch.int64)
            self._free_at = torch.zeros((n, self.horizon), dtype=torch.int64)
            self._link_free = zeros_l.clone()
            self._q_tau = self._r_tau.clone()
            self._q_arrival = torch.full((n,), _NEVER, dtype=torch.int64)

    def _set_seed(self, seed: int | None) -> None:
        self._seed = 0 if seed is None else int(seed)
        self.rng = torch.Generator().manual_seed(self._seed)

    # --------------------------------------------------------------- schedule
    def set_schedule(
        self,
        rows: torch.Tensor,
        budgets: torch.Tensor,
        episode_ids: torch.Tensor | None = None,
        link_keys: torch.Tensor | None = None,
    ) -> None:
        """Fix the episodes the next resets play, for evaluation.

        Episode ``i`` goes to slot ``i % num_envs``; each slot plays its episodes in order and,
        when they run out, replays its last one with ``info.episode`` -1 (frames that belong to no
        scheduled episode, while other slots finish theirs; replaying keeps every slot on the
        schedule's traces and links, so the oracle has nothing new to solve). A slot with no
        scheduled episode samples episodes as in training. Call :meth:`reset` afterwards.

        Args:
            rows: ``[E]`` bank rows.
            budgets: ``[E]`` cloud queries allowed (integers in [0, T]).
            episode_ids: ``[E]`` ids written to ``info.episode`` (default ``0..E-1``).
            link_keys: ``[E]`` int64 link keys of the episodes (the seeds of the link's
                randomness). Default: the trace id of each row, so every budget and every trial
                of a trace sees the same link. Pass keys that depend only on the trace and the
                trial so that every policy plays the same links.

        Raises:
            ValueError: for mismatched lengths, rows outside the bank or budgets outside [0, T].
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
        if link_keys is None:
            keys = self.bank.trace_ids[rows]
        else:
            keys = torch.as_tensor(link_keys)
            if keys.shape != rows.shape or keys.is_floating_point() or keys.dtype == torch.bool:
                raise ValueError(f"link_keys must be {rows.numel()} integers, one per scheduled episode")
            keys = keys.to(torch.int64)
        per_slot = -(-rows.numel() // self.num_envs)
        shape = (per_slot, self.num_envs)
        pad = per_slot * self.num_envs - rows.numel()

        def lay(x: torch.Tensor) -> torch.Tensor:
            return torch.cat([x, x.new_full((pad,), -1)]).reshape(shape).T.contiguous()

        self._sched_rows, self._sched_budget, self._sched_episode = lay(rows), lay(budgets), lay(ids)
        self._sched_key = lay(keys)
        self._sched_count = (self._sched_rows >= 0).sum(dim=1)
        self._sched_pos = torch.zeros(self.num_envs, dtype=torch.int64)

    def clear_schedule(self) -> None:
        """Go back to sampling every episode (training mode)."""
        empty = torch.full((self.num_envs, 0), -1, dtype=torch.int64)
        self._sched_rows = self._sched_budget = self._sched_episode = self._sched_key = empty
        self._sched_count = torch.zeros(self.num_envs, dtype=torch.int64)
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
        # The instant link has no randomness: drawing its keys would only shift the episodes.
        if self.instant_link:
            keys = torch.zeros(n, dtype=torch.int64)
        else:
            keys = torch.randint(_KEY_HIGH, (n,), generator=self.rng)
        episode = torch.full((n,), -1, dtype=torch.int64)
        if self._sched_rows.shape[1]:
            count = self._sched_count
            ahead = self._sched_pos < count
            # The next scheduled episode, or (schedule done) the slot's last one again.
            pos = torch.minimum(self._sched_pos, count - 1).clamp(min=0)
            take = mask & (count > 0)
            rows = torch.where(take, self._sched_rows[self._arange, pos], rows)
            budgets = torch.where(take, self._sched_budget[self._arange, pos], budgets)
            episode = torch.where(take & ahead, self._sched_episode[self._arange, pos], episode)
            keys = torch.where(take, self._sched_key[self._arange, pos], keys)
            self._sched_pos = self._sched_pos + (mask & ahead).long()

        self._row = torch.where(mask, rows, self._row)
        self._budget = torch.where(mask, budgets, self._budget)
        self._episode = torch.where(mask, episode, self._episode)
        self._link_key = torch.where(mask, keys, self._link_key)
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
        self._rq = self._rq & ~mask
        self._cq = self._cq & ~mask
        self.budget_model.reset(mask, self._budget)
        if not self.instant_link:
            self._reset_link(mask)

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

    def _reset_link(self, mask: torch.Tensor) -> None:
        """Ask the link for the plans of the episodes that start where ``mask`` is set."""
        slots = mask.nonzero().squeeze(-1)
        if slots.numel():
            plan = self._plan(self._row[slots], self._link_key[slots])
            self._arrival[slots] = torch.where(plan.arrival == LOST, _NEVER, plan.arrival)
            self._free_at[slots] = plan.free_at
        self._link_free = torch.where(mask, 0, self._link_free)
        self._q_tau = torch.where(mask, -1, self._q_tau)
        self._q_arrival = torch.where(mask, _NEVER, self._q_arrival)

    def _plan(self, rows: torch.Tensor, keys: torch.Tensor) -> LinkPlan:
        if self.bank.payload_bytes is not None:
            payload = self.bank.payload_bytes[rows]
        else:
            payload = torch.full((rows.numel(), self.horizon), self._payload_const, dtype=torch.float64)
        plan = self.link.plan(keys, payload)
        if not isinstance(plan, LinkPlan) or plan.arrival.shape != (rows.numel(), self.horizon):
            got = tuple(plan.arrival.shape) if isinstance(plan, LinkPlan) else type(plan).__name__
            raise LinkPlanError(
                f"link {self.link.name!r} returned {got} for {rows.numel()} episodes of "
                f"{self.horizon} steps; expected a LinkPlan of [{rows.numel()}, {self.horizon}]"
            )
        return plan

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
    def _cloud_ok(self, t: torch.Tensor) -> torch.Tensor:
        """``[num_envs]`` bool: the budget allows a request and the link takes one at step ``t``."""
        ok = self.budget_model.can_query()
        if not self.instant_link:
            ok = ok & (t >= self._link_free)
        return ok

    def _action_mask(self, cloud_ok: torch.Tensor) -> torch.Tensor:
        """``[num_envs, 4]`` the actions valid now (docs/dynamics.md)."""
        if self.staged:
            robot_free, cloud_free = ~self._rq, cloud_ok & ~self._cq
        else:
            robot_free, cloud_free = self._all_true, cloud_ok
        return torch.stack([self._r_tau >= 0, self._c_tau >= 0, robot_free, cloud_free], dim=-1)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        horizon = self.horizon
        action = tensordict.get("action").reshape(self.num_envs).long()
        # Stepping a finished episode without a reset is the caller's error; keep indices valid.
        t = self._t.clamp(max=horizon - 1)
        idx = self._row * horizon + t

        # Whether the chosen action was valid, before any conversion rule turns it into another.
        can_cloud = self._cloud_ok(t)
        masked = ~self._action_mask(can_cloud).gather(1, action.unsqueeze(-1)).squeeze(-1)
        # Conversion rules of docs/dynamics.md: a cloud query the budget or the link cannot take
        # becomes a robot query; in the staged protocol a repeated query in the same time step
        # becomes the matching reuse.
        action = torch.where((action == 3) & ~can_cloud, 2, action)
        if self.staged:
            action = torch.where((action == 2) & self._rq, 0, action)
            action = torch.where((action == 3) & self._cq, 1, action)
        robot_query = action == 2
        cloud_query = action == 3

        self._r_pred = torch.where(robot_query, self._rp[idx], self._r_pred)
        self._r_conf = torch.where(robot_query, self._rc[idx], self._r_conf)
        self._r_tau = torch.where(robot_query, t, self._r_tau)

        self.budget_model.spend(cloud_query)
        if self.instant_link:
            now = cloud_query
        else:
            arrival = self._arrival[self._arange, t]
            now = cloud_query & (arrival == t)
            later = cloud_query & (arrival > t)
            lost = cloud_query & (arrival == _NEVER)
            self._link_free = torch.where(cloud_query, self._free_at[self._arange, t], self._link_free)
            self._q_tau = torch.where(later, t, self._q_tau)
            self._q_arrival = torch.where(later, arrival, self._q_arrival)
        self._c_pred = torch.where(now, self._cp[idx], self._c_pred)
        self._c_conf = torch.where(now, self._cc[idx], self._c_conf)
        self._c_tau = torch.where(now, t, self._c_tau)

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
        if self.instant_link:
            cloud_answer = cloud_query.clone()
            answer_delay = torch.zeros(self.num_envs)
            lost = torch.zeros_like(cloud_query)
        else:
            cloud_answer, answer_delay = self._deliver(now)
        done = (self._t >= horizon).unsqueeze(-1)
        if self._payload_flat is None:
            bytes_sent = cloud_query.to(torch.float32) * self._payload_const
        else:
            bytes_sent = torch.where(cloud_query, self._payload_flat[idx], 0.0)

        out = self._observe()
        out.update(
            {
                "reward": reward.unsqueeze(-1),
                "done": done,
                "terminated": done.clone(),
                "truncated": torch.zeros_like(done),
                "info": {
                    "loss": loss,
                    "cost": cost,
                    "cloud_answer_delay": answer_delay,
                    "bytes_sent": bytes_sent,
                    "correct": scored & (out_pred == label),
                    "scored": scored,
                    "robot_query": robot_query,
                    "cloud_query": cloud_query,
                    "masked": masked,
                    "cloud_answer": cloud_answer,
                    "lost": lost,
                    "action": action,
                    "t": t,
                    "episode": self._episode.clone(),
                },
            }
        )
        return self._wrap(out)

    def _deliver(self, now: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Answers that arrive by the (new) current step enter the cloud cache.

        An answer due at step ``s`` enters at the start of step ``s``, before its first decision;
        one due at or after ``T`` is never used. A request whose link timed out (lost) stops
        being pending.

        Args:
            now: ``[num_envs]`` bool, an answer entered the cache at once in this transition.

        Returns:
            ``cloud_answer`` (an answer entered the cache in this transition) and
            ``cloud_answer_delay`` (steps from its request to its arrival, 0 where none).
        """
        waiting = self._q_tau >= 0
        arrived = waiting & (self._q_arrival <= self._t) & (self._t < self.horizon)
        p_idx = self._row * self.horizon + self._q_tau.clamp(min=0)
        self._c_pred = torch.where(arrived, self._cp[p_idx], self._c_pred)
        self._c_conf = torch.where(arrived, self._cc[p_idx], self._c_conf)
        self._c_tau = torch.where(arrived, self._q_tau, self._c_tau)
        delay = torch.where(arrived, (self._q_arrival - self._q_tau).to(torch.float32), 0.0)
        over = arrived | (self._t >= self._link_free)
        self._q_tau = torch.where(over, -1, self._q_tau)
        self._q_arrival = torch.where(over, _NEVER, self._q_arrival)
        return now | arrived, delay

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
        left = self.budget_model.budget_left()
        cols.append(self._budget.to(torch.float32) / horizon)
        cols.append(left.to(torch.float32) / horizon)
        cols.append((horizon - t_f) / horizon)
        if self.staged:
            cols.append(self._rq.to(torch.float32))
            cols.append(self._cq.to(torch.float32))
        if not self.instant_link:
            pending = self._q_tau >= 0
            cols.append(pending.to(torch.float32))
            cols.append(torch.where(pending, (t_f - self._q_tau) / horizon, 0.0).clamp(0.0, 1.0))
        obs = torch.stack(cols, dim=-1)

        out: dict[str, Any] = {"observation": obs, "action_mask": self._action_mask(self._cloud_ok(self._t))}
        if self.privileged:
            out["privileged"] = {
                "row": self._row.clone(),
                "trace_id": self.bank.trace_ids[self._row],
                "budget": self._budget.clone(),
                "decision": self._decision.clone(),
                "link_key": self._link_key.clone(),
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

    def episode_link(self, rows: torch.Tensor, link_keys: torch.Tensor) -> LinkPlan:
        """The link plan of the episodes replaying bank ``rows`` with ``link_keys`` (oracle only).

        The same plan the env drew at the reset of those episodes (``"privileged"`` says each
        slot's row and link key): a link's plan is a pure function of the key and the payloads.

        Returns:
            The :class:`LinkPlan` of the episodes, ``[len(rows), T]``.
        """
        if not self.privileged:
            raise RuntimeError("episode_link is for the oracle: build the env with privileged=True")
        rows = torch.as_tensor(rows, dtype=torch.int64).reshape(-1)
        keys = torch.as_tensor(link_keys, dtype=torch.int64).reshape(-1)
        return self._plan(rows, keys)

    # --------------------------------------------------------------- metadata
    def describe(self) -> dict[str, Any]:
        """How this env turns a trace into returns (stored in traces files and run.json).

        One layout for every scenario (docs/dynamics.md, "What a traces file holds"): ``link``
        always holds ``name``, ``step_seconds``, ``instant`` and ``spec`` (the normalised spec
        ``make_link`` rebuilds it from, or None); ``payload_bytes`` is the bytes every request
        uploads, or None when ``payload_per_step`` says the bank's ``payload_bytes`` gives them.
        """
        link = {"name": self.link.name, "step_seconds": self.link.step_seconds, "spec": None, **self.link.describe()}
        link["instant"] = self.instant_link
        per_step = self._payload_flat is not None
        return {
            "env_id": self.env_id,
            "protocol": self.protocol,
            "horizon": self.horizon,
            "reward": self.reward_model.to_dict(),
            "budget_fracs": list(self.budget_fracs),
            "budget_rule": "N_budget = round(budget_frac * T)",
            "budget_model": self.budget_model.describe(),
            "link": link,
            "payload_per_step": per_step,
            "payload_bytes": None if per_step else float(self._payload_const),
            "initial_cloud_label": self.initial_cloud_label,
            "observation_names": list(self.observation_names),
            "dynamics": "docs/dynamics.md",
        }
