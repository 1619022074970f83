"""A fleet of robots on one uplink, every one of them deciding: the batched multi-agent env.

:class:`FleetEnv` is a TorchRL ``EnvBase`` with ``batch_size=[num_envs]`` (one fleet per slot)
and TorchRL's multi-agent layout: the robots' entries sit in the group ``"agents"`` with shape
``[num_envs, robots]`` (``("agents", "observation")``, ``("agents", "action_mask")``,
``("agents", "action")``, ``("agents", "reward")``), ``done`` is at the root (a fleet's robots
start and end their episodes together), and the root ``"state"`` (every robot's observation,
concatenated) is there for centralised critics.

Each robot replays its own trace of the bank, keeps its own caches and its own budget, and plays
the single-robot MDP of :class:`~offbench.envs.offload.OffloadEnv` under the paper's protocol (one
decision per step, actions 0-3, the same masks, losses and costs). What couples the robots is the
uplink (:class:`~offbench.envs.fleet.link.FleetLink`): their uploads share its capacity, so one
robot's keyframe delays the others' answers. The rules are in docs/dynamics.md ("A fleet on one
uplink"). Pure torch: every step is a handful of vectorised ops over ``[num_envs, robots]``.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from offbench.envs.budget import FixedBudget
from offbench.envs.fleet.link import MAX_FLEET_ROBOTS, FleetLink, share_step
from offbench.envs.offload import (
    DEFAULT_BUDGET_FRACS,
    budget_from_fraction,
    done_spec,
    observation_index,
    observation_names,
)
from offbench.envs.rewards import NO_PREDICTION, RewardModel, reward_preset
from offbench.envs.traces import TraceBank

__all__ = ["FleetEnv", "FLEET_GROUP"]

#: The group that holds the robots' entries (TorchRL's default name for one group of agents).
FLEET_GROUP = "agents"

_NEVER = torch.iinfo(torch.int64).max
_KEY_HIGH = 1 << 62
_INFO_FLOAT = ("loss", "cost", "cloud_answer_delay", "bytes_sent")
_INFO_BOOL = ("correct", "robot_query", "cloud_query", "masked", "cloud_answer", "lost")


class FleetEnv(EnvBase):
    """Batched fleets of ``robots`` robots sharing one uplink.

    Args:
        bank: the traces the robots replay (with per-step ``payload_bytes``, or give
            ``payload_bytes``).
        robots: robots per fleet, 1 to :data:`~offbench.envs.fleet.link.MAX_FLEET_ROBOTS` (one
            robot is the single-robot env on the same link, which the tests use).
        link: the fleet's :class:`FleetLink`.
        num_envs: fleets in the batch.
        reward: a :class:`RewardModel` or a preset name.
        budget_fracs: budget fractions a reset samples from (one per robot).
        payload_bytes: bytes of every request, for banks without per-step payloads.
        privileged: also emit each robot's bank row and budget and the fleet's link key.
        env_id: registry id, recorded in metadata.
        seed: seed of the env's own generator (training resets).
    """

    _supports_set_state = False

    def __init__(
        self,
        bank: TraceBank,
        *,
        robots: int = 4,
        link: FleetLink | None = None,
        num_envs: int = 1,
        reward: RewardModel | str = "paper-code",
        budget_fracs: tuple[float, ...] = DEFAULT_BUDGET_FRACS,
        payload_bytes: float | None = None,
        privileged: bool = False,
        env_id: str = "Fleet",
        seed: int = 0,
    ) -> None:
        if isinstance(robots, bool) or not isinstance(robots, int) or not 1 <= robots <= MAX_FLEET_ROBOTS:
            raise ValueError(f"robots must be an integer in [1, {MAX_FLEET_ROBOTS}], got {robots!r}")
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        if not budget_fracs:
            raise ValueError("budget_fracs must not be empty")
        for frac in budget_fracs:
            budget_from_fraction(frac, bank.horizon)
        if payload_bytes is not None and bank.payload_bytes is not None:
            raise ValueError("the bank has per-step payload_bytes; do not also give a constant payload_bytes")
        if payload_bytes is None and bank.payload_bytes is None:
            raise ValueError("a fleet's requests need a size: give payload_bytes or a bank with per-step payload_bytes")
        if payload_bytes is not None and not (math.isfinite(float(payload_bytes)) and float(payload_bytes) >= 0):
            raise ValueError(f"payload_bytes must be finite and non-negative, got {payload_bytes}")
        super().__init__(batch_size=torch.Size([num_envs]), device="cpu")
        self.bank = bank
        self.robots = robots
        self.link = link if link is not None else FleetLink.from_spec("cellular")
        if not isinstance(self.link, FleetLink):
            raise ValueError(f"link must be a FleetLink, got {type(self.link).__name__}")
        self.num_envs = num_envs
        self.horizon = bank.horizon
        self.protocol = "paper"
        self.staged = False
        self.env_id = env_id
        self.reward_model = reward_preset(reward) if isinstance(reward, str) else reward
        self.budget_fracs = tuple(float(f) for f in budget_fracs)
        self.privileged = privileged

        T = self.horizon
        self._label = bank.label.reshape(-1)
        self._rp = bank.robot_pred.reshape(-1)
        self._rc = bank.robot_conf.reshape(-1)
        self._cp = bank.cloud_pred.reshape(-1)
        self._cc = bank.cloud_conf.reshape(-1)
        self._features = bank.features.reshape(-1, bank.features.shape[-1])
        self._dist = bank.pairwise_distance().reshape(-1) if bank.embedding is not None else None
        if bank.payload_bytes is not None:
            self._payload = bank.payload_bytes.reshape(-1).to(torch.float64)
        else:
            self._payload = torch.full((bank.num_traces * T,), float(payload_bytes), dtype=torch.float64)
        self._penalty = self.reward_model.action_penalty()
        self._loss_fn = self.reward_model.loss_fn()
        self._frac_values = torch.tensor(self.budget_fracs, dtype=torch.float64)
        self._robot_index = (
            torch.arange(robots, dtype=torch.float32) / max(robots - 1, 1)
        ).expand(num_envs, robots)

        self.observation_names = self._observation_names()
        self._make_specs()
        self._init_state()
        self.clear_schedule()
        self.rng = torch.Generator().manual_seed(int(seed))

    # ------------------------------------------------------------------ specs
    def _observation_names(self) -> tuple[str, ...]:
        # The single-robot env's names on a congested link, in its order, then the fleet's own.
        return (*observation_names(self.bank, staged=False, pending=True), "robot_index", "others_uploading")

    def obs_index(self, name: str) -> int:
        """Column of a named entry of ``("agents", "observation")``."""
        return observation_index(self.observation_names, name)

    def _make_specs(self) -> None:
        E, N, D = self.num_envs, self.robots, len(self.observation_names)
        b, g = torch.Size([E]), torch.Size([E, N])
        feats = self.bank.features
        bounded = feats.numel() == 0 or (float(feats.min()) >= 0.0 and float(feats.max()) <= 1.0)
        obs = Bounded(low=0.0, high=1.0, shape=(*g, D)) if bounded else Unbounded(shape=(*g, D))
        state = Bounded(low=0.0, high=1.0, shape=(*b, N * D)) if bounded else Unbounded(shape=(*b, N * D))
        info = Composite(
            **{k: Unbounded(shape=g, dtype=torch.float32) for k in _INFO_FLOAT},
            **{k: Categorical(2, shape=g, dtype=torch.bool) for k in _INFO_BOOL},
            action=Categorical(4, shape=g, dtype=torch.int64),
            shape=g,
        )
        group = Composite(observation=obs, action_mask=Binary(n=4, shape=(*g, 4), dtype=torch.bool), info=info, shape=g)
        spec = Composite(
            {
                FLEET_GROUP: group,
                "state": state,
                "t": Bounded(low=0, high=self.horizon, shape=b, dtype=torch.int64),
                "episode": Unbounded(shape=b, dtype=torch.int64),
            },
            shape=b,
        )
        if self.privileged:
            spec["privileged"] = Composite(
                row=Bounded(low=0, high=self.bank.num_traces - 1, shape=g, dtype=torch.int64),
                budget=Bounded(low=0, high=self.horizon, shape=g, dtype=torch.int64),
                link_key=Unbounded(shape=b, dtype=torch.int64),
                shape=b,
            )
        self.observation_spec = spec
        self.action_spec = Composite(
            {FLEET_GROUP: Composite(action=Categorical(4, shape=g, dtype=torch.int64), shape=g)}, shape=b
        )
        self.reward_spec = Composite(
            {FLEET_GROUP: Composite(reward=Unbounded(shape=(*g, 1), dtype=torch.float32), shape=g)}, shape=b
        )
        self.done_spec = done_spec(b)

    # ------------------------------------------------------------------ state
    def _init_state(self) -> None:
        E, N, T = self.num_envs, self.robots, self.horizon
        zeros = torch.zeros(E, N, dtype=torch.int64)
        self._row = zeros.clone()
        self._budget = zeros.clone()
        self._t = torch.zeros(E, dtype=torch.int64)
        self._episode = torch.full((E,), -1, dtype=torch.int64)
        self._link_key = torch.zeros(E, dtype=torch.int64)
        self._r_pred = torch.full((E, N), NO_PREDICTION, dtype=torch.int64)
        self._r_conf = torch.zeros(E, N)
        self._r_tau = torch.full((E, N), -1, dtype=torch.int64)
        self._c_pred = self._r_pred.clone()
        self._c_conf = self._r_conf.clone()
        self._c_tau = self._r_tau.clone()
        self._budgets = FixedBudget(E * N)
        # The link: the fleet's bytes per step and each robot's loss draws (drawn at reset), and
        # per robot the request in flight: its send step (-1: none), bytes left to upload, whether
        # it is lost, the step its answer arrives at (_NEVER until known or if lost) and the step
        # its link takes the next request (_NEVER while the fate is not known yet).
        self._capacity = torch.zeros(E, T, dtype=torch.float64)
        self._lost = torch.zeros(E, N, T, dtype=torch.bool)
        self._q_tau = self._r_tau.clone()
        self._q_left = torch.zeros(E, N, dtype=torch.float64)
        self._q_lost = torch.zeros(E, N, dtype=torch.bool)
        self._q_arrival = torch.full((E, N), _NEVER, dtype=torch.int64)
        self._link_free = zeros.clone()
        self._slots = torch.arange(E)

    # --------------------------------------------------------------- schedule
    def set_schedule(
        self,
        rows: torch.Tensor,
        budgets: torch.Tensor,
        episode_ids: torch.Tensor | None = None,
        link_keys: torch.Tensor | None = None,
    ) -> None:
        """Fix the fleet episodes the next resets play (episode ``i`` goes to slot ``i % num_envs``).

        Args:
            rows: ``[F, robots]`` bank rows, one per robot of each fleet episode.
            budgets: ``[F, robots]`` (or ``[F]``, the same for every robot) cloud queries allowed.
            episode_ids: ``[F]`` ids written to ``"episode"`` (default ``0..F-1``).
            link_keys: ``[F]`` int64 keys of the fleet's link randomness (default: the first
                robot's trace id).

        Raises:
            ValueError: for shapes that do not match, rows outside the bank or budgets outside [0, T].
        """
        rows = torch.as_tensor(rows, dtype=torch.int64)
        if rows.ndim != 2 or rows.shape[1] != self.robots:
            raise ValueError(f"schedule rows must be [episodes, {self.robots}], got {tuple(rows.shape)}")
        F = rows.shape[0]
        budgets = torch.as_tensor(budgets, dtype=torch.int64)
        if budgets.ndim == 1:
            budgets = budgets[:, None].expand(F, self.robots)
        if budgets.shape != rows.shape:
            raise ValueError(f"schedule budgets must be [{F}] or [{F}, {self.robots}], got {tuple(budgets.shape)}")
        if rows.numel() and (int(rows.min()) < 0 or int(rows.max()) >= self.bank.num_traces):
            raise ValueError(f"schedule rows must lie in [0, {self.bank.num_traces - 1}]")
        if budgets.numel() and (int(budgets.min()) < 0 or int(budgets.max()) > self.horizon):
            raise ValueError(f"schedule budgets must lie in [0, {self.horizon}]")
        ids = torch.arange(F) if episode_ids is None else torch.as_tensor(episode_ids, dtype=torch.int64)
        keys = self.bank.trace_ids[rows[:, 0]] if link_keys is None else torch.as_tensor(link_keys)
        if ids.shape != (F,) or keys.shape != (F,) or keys.is_floating_point() or keys.dtype == torch.bool:
            raise ValueError(f"episode_ids and link_keys must be {F} integers, one per fleet episode")
        per_slot = -(-F // self.num_envs)
        pad = per_slot * self.num_envs - F

        def lay(x: torch.Tensor) -> torch.Tensor:
            filler = x.new_full((pad, *x.shape[1:]), -1)
            out = torch.cat([x, filler]).reshape(per_slot, self.num_envs, *x.shape[1:])
            return out.transpose(0, 1).contiguous()

        self._sched_rows, self._sched_budget = lay(rows), lay(budgets)
        self._sched_episode, self._sched_key = lay(ids), lay(keys.to(torch.int64))
        self._sched_count = (lay(torch.ones(F, dtype=torch.int64)) > 0).sum(dim=1)
        self._sched_pos = torch.zeros(self.num_envs, dtype=torch.int64)

    def clear_schedule(self) -> None:
        """Go back to sampling every episode (training mode)."""
        E, N = self.num_envs, self.robots
        self._sched_rows = self._sched_budget = torch.full((E, 0, N), -1, dtype=torch.int64)
        self._sched_episode = self._sched_key = torch.full((E, 0), -1, dtype=torch.int64)
        self._sched_count = torch.zeros(E, dtype=torch.int64)
        self._sched_pos = torch.zeros(E, dtype=torch.int64)

    # ------------------------------------------------------------------ reset
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        E, N, T = self.num_envs, self.robots, self.horizon
        mask = None if tensordict is None else tensordict.get("_reset", None)
        mask = torch.ones(E, dtype=torch.bool) if mask is None else mask.reshape(E).clone()
        # Draw for every slot so that the generator advances the same way whichever slots reset.
        rows = torch.randint(self.bank.num_traces, (E, N), generator=self.rng)
        fracs = self._frac_values[torch.randint(len(self.budget_fracs), (E, N), generator=self.rng)]
        budgets = torch.round(fracs * T).to(torch.int64)
        keys = torch.randint(_KEY_HIGH, (E,), generator=self.rng)
        episode = torch.full((E,), -1, dtype=torch.int64)
        if self._sched_rows.shape[1]:
            count = self._sched_count
            ahead = self._sched_pos < count
            pos = torch.minimum(self._sched_pos, count - 1).clamp(min=0)
            take = mask & (count > 0)
            rows = torch.where(take[:, None], self._sched_rows[self._slots, pos], rows)
            budgets = torch.where(take[:, None], self._sched_budget[self._slots, pos], budgets)
            episode = torch.where(take & ahead, self._sched_episode[self._slots, pos], episode)
            keys = torch.where(take, self._sched_key[self._slots, pos], keys)
            self._sched_pos = self._sched_pos + (mask & ahead).long()

        m = mask[:, None]
        self._row = torch.where(m, rows, self._row)
        self._budget = torch.where(m, budgets, self._budget)
        self._episode = torch.where(mask, episode, self._episode)
        self._link_key = torch.where(mask, keys, self._link_key)
        self._t = torch.where(mask, 0, self._t)
        empty = torch.full_like(self._r_pred, NO_PREDICTION)
        for name in ("_r", "_c"):
            setattr(self, f"{name}_pred", torch.where(m, empty, getattr(self, f"{name}_pred")))
            setattr(self, f"{name}_conf", torch.where(m, 0.0, getattr(self, f"{name}_conf")))
            setattr(self, f"{name}_tau", torch.where(m, -1, getattr(self, f"{name}_tau")))
        self._budgets.reset(m.expand(E, N).reshape(-1), self._budget.reshape(-1))
        slots = mask.nonzero().squeeze(-1)
        if slots.numel():
            self._capacity[slots] = self.link.bytes_per_step(self._link_key[slots], T)
            self._lost[slots] = self.link.lost(self._link_key[slots], N, T)
        self._q_tau = torch.where(m, -1, self._q_tau)
        self._q_left = torch.where(m, 0.0, self._q_left)
        self._q_lost = torch.where(m, False, self._q_lost)
        self._q_arrival = torch.where(m, _NEVER, self._q_arrival)
        self._link_free = torch.where(m, 0, self._link_free)

        out = self._observe()
        false = torch.zeros(E, 1, dtype=torch.bool)
        out[FLEET_GROUP]["info"] = self._blank_info()
        out.update(done=false, terminated=false.clone(), truncated=false.clone())
        return self._wrap(out)

    def _blank_info(self) -> dict[str, torch.Tensor]:
        shape = (self.num_envs, self.robots)
        return {
            **{k: torch.zeros(shape) for k in _INFO_FLOAT},
            **{k: torch.zeros(shape, dtype=torch.bool) for k in _INFO_BOOL},
            "action": torch.zeros(shape, dtype=torch.int64),
        }

    # ------------------------------------------------------------------- step
    def _cloud_ok(self) -> torch.Tensor:
        """``[E, N]``: the robot's budget allows a request and its link takes one now."""
        can = self._budgets.can_query().reshape(self.num_envs, self.robots)
        return can & (self._t[:, None] >= self._link_free)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        E, N, T = self.num_envs, self.robots, self.horizon
        action = tensordict.get((FLEET_GROUP, "action")).reshape(E, N).long()
        t = self._t.clamp(max=T - 1)
        tt = t[:, None].expand(E, N)
        idx = self._row * T + tt

        can_cloud = self._cloud_ok()
        masked = ~self._action_mask(can_cloud).gather(-1, action.unsqueeze(-1)).squeeze(-1)
        # The single-robot conversion rule: a cloud query the budget or the link cannot take
        # becomes a robot query.
        action = torch.where((action == 3) & ~can_cloud, 2, action)
        robot_query = action == 2
        cloud_query = action == 3
        self._r_pred = torch.where(robot_query, self._rp[idx], self._r_pred)
        self._r_conf = torch.where(robot_query, self._rc[idx], self._r_conf)
        self._r_tau = torch.where(robot_query, tt, self._r_tau)
        self._budgets.spend(cloud_query.reshape(-1))

        # New requests start uploading at time t; then the link carries step t's bytes.
        wire = self._payload[idx] * self.link.overhead
        self._q_tau = torch.where(cloud_query, tt, self._q_tau)
        self._q_left = torch.where(cloud_query, wire, self._q_left)
        self._q_lost = torch.where(cloud_query, self._lost[self._slots, :, t], self._q_lost)
        self._q_arrival = torch.where(cloud_query, _NEVER, self._q_arrival)
        self._link_free = torch.where(cloud_query, _NEVER, self._link_free)
        uploading = self._q_left > 0
        left, ends, offset = share_step(self._q_left, self._capacity[self._slots, t])
        # An upload of no bytes ends at its send time.
        instant = cloud_query & ~uploading
        ends = ends | instant
        offset = torch.where(instant, 0.0, offset)
        self._q_left = left
        finish = t[:, None].to(torch.float64) + offset
        arrival = self.link.arrival_step(finish + self.link.latency_steps, self._q_tau)
        delivered_end = ends & ~self._q_lost
        lost_end = ends & self._q_lost
        upload_done = torch.ceil(finish - 1e-9).to(torch.int64)
        self._q_arrival = torch.where(delivered_end, arrival, self._q_arrival)
        free_lost = torch.maximum(torch.maximum(self._q_tau + self.link.timeout_steps, upload_done), self._q_tau + 1)
        self._link_free = torch.where(delivered_end, torch.maximum(arrival, self._q_tau + 1), self._link_free)
        self._link_free = torch.where(lost_end, free_lost, self._link_free)
        now = cloud_query & delivered_end & (arrival == tt)
        self._c_pred = torch.where(now, self._cp[idx], self._c_pred)
        self._c_conf = torch.where(now, self._cc[idx], self._c_conf)
        self._c_tau = torch.where(now, tt, self._c_tau)
        self._q_tau = torch.where(now, -1, self._q_tau)

        uses_robot = (action == 0) | (action == 2)
        out_pred = torch.where(uses_robot, self._r_pred, self._c_pred)
        out_conf = torch.where(uses_robot, self._r_conf, self._c_conf)
        label = self._label[idx]
        loss = self._loss_fn(out_pred, out_conf, label, self.bank.num_classes)
        cost = self._penalty[action]
        reward = -self.reward_model.alpha * loss - cost

        self._t = t + 1
        cloud_answer, delay = self._deliver(now)
        done = (self._t >= T).unsqueeze(-1)
        out = self._observe()
        out[FLEET_GROUP]["reward"] = reward.unsqueeze(-1)
        out[FLEET_GROUP]["info"] = {
            "loss": loss,
            "cost": cost,
            "cloud_answer_delay": delay,
            "bytes_sent": torch.where(cloud_query, self._payload[idx], 0.0).to(torch.float32),
            "correct": out_pred == label,
            "robot_query": robot_query,
            "cloud_query": cloud_query,
            "masked": masked,
            "cloud_answer": cloud_answer,
            "lost": cloud_query & self._lost[self._slots, :, t],
            "action": action,
        }
        out.update(done=done, terminated=done.clone(), truncated=torch.zeros_like(done))
        return self._wrap(out)

    def _deliver(self, now: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Answers due by the new current step enter their robot's cloud cache (as in OffloadEnv)."""
        T = self.horizon
        t = self._t[:, None]
        waiting = self._q_tau >= 0
        arrived = waiting & (self._q_arrival <= t) & (t < T)
        p_idx = self._row * T + self._q_tau.clamp(min=0)
        self._c_pred = torch.where(arrived, self._cp[p_idx], self._c_pred)
        self._c_conf = torch.where(arrived, self._cc[p_idx], self._c_conf)
        self._c_tau = torch.where(arrived, self._q_tau, self._c_tau)
        delay = torch.where(arrived, (self._q_arrival - self._q_tau).to(torch.float32), 0.0)
        over = arrived | (t >= self._link_free)
        self._q_tau = torch.where(over, -1, self._q_tau)
        self._q_arrival = torch.where(over, _NEVER, self._q_arrival)
        return now | arrived, delay

    def _action_mask(self, cloud_ok: torch.Tensor) -> torch.Tensor:
        return torch.stack([self._r_tau >= 0, self._c_tau >= 0, torch.ones_like(cloud_ok), cloud_ok], dim=-1)

    # ------------------------------------------------------------ observation
    def _observe(self) -> dict[str, Any]:
        E, N, T = self.num_envs, self.robots, self.horizon
        t = self._t.clamp(max=T - 1)[:, None].expand(E, N)
        idx = self._row * T + t
        t_f = self._t.to(torch.float32)[:, None].expand(E, N)
        cols: list[torch.Tensor] = []
        if self._features.shape[1]:
            cols.extend(self._features[idx].unbind(-1))
        k = float(self.bank.num_classes)
        for pred, conf, tau in ((self._r_pred, self._r_conf, self._r_tau), (self._c_pred, self._c_conf, self._c_tau)):
            filled = tau >= 0
            cols.append((pred + 1).to(torch.float32) / k)
            cols.append(conf)
            if self._dist is not None:
                cols.append(torch.where(filled, self._dist[idx * T + tau.clamp(min=0)], 1.0))
            cols.append(torch.where(filled, (t_f - tau) / T, 1.0).clamp(0.0, 1.0))
        left = self._budgets.budget_left().reshape(E, N)
        cols.append(self._budget.to(torch.float32) / T)
        cols.append(left.to(torch.float32) / T)
        cols.append((T - t_f) / T)
        pending = self._q_tau >= 0
        cols.append(pending.to(torch.float32))
        cols.append(torch.where(pending, (t_f - self._q_tau) / T, 0.0).clamp(0.0, 1.0))
        cols.append(self._robot_index)
        uploading = (self._q_left > 0).to(torch.float32)
        others = (uploading.sum(-1, keepdim=True) - uploading) / max(N - 1, 1)
        cols.append(others)
        obs = torch.stack(cols, dim=-1)
        out: dict[str, Any] = {
            FLEET_GROUP: {"observation": obs, "action_mask": self._action_mask(self._cloud_ok())},
            "state": obs.reshape(E, -1),
            "episode": self._episode.clone(),
            "t": self._t.clone(),
        }
        if self.privileged:
            out["privileged"] = {"row": self._row.clone(), "budget": self._budget.clone(), "link_key": self._link_key.clone()}
        return out

    def _wrap(self, source: dict[str, Any]) -> TensorDict:
        group = TensorDict._new_unsafe(
            {k: (TensorDict._new_unsafe(v, batch_size=(self.num_envs, self.robots)) if isinstance(v, dict) else v)
             for k, v in source.pop(FLEET_GROUP).items()},
            batch_size=(self.num_envs, self.robots),
        )
        if "privileged" in source:
            source["privileged"] = TensorDict._new_unsafe(source["privileged"], batch_size=self.batch_size)
        return TensorDict._new_unsafe({**source, FLEET_GROUP: group}, batch_size=self.batch_size, device=self.device)

    def _set_seed(self, seed: int | None) -> None:
        self.rng = torch.Generator().manual_seed(0 if seed is None else int(seed))

    # --------------------------------------------------------------- metadata
    def describe(self) -> dict[str, Any]:
        """How this env turns traces into returns (for run metadata)."""
        return {
            "env_id": self.env_id,
            "protocol": self.protocol,
            "robots": self.robots,
            "horizon": self.horizon,
            "reward": self.reward_model.to_dict(),
            "budget_fracs": list(self.budget_fracs),
            "budget_rule": "N_budget = round(budget_frac * T), per robot",
            "link": self.link.describe(),
            "observation_names": list(self.observation_names),
            "dynamics": "docs/dynamics.md (A fleet on one uplink)",
        }
