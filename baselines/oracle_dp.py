"""The hindsight oracle: the exact optimum of the offloading MDP by dynamic programming.

Knowing an episode's whole trace (labels and both models' answers), the best return of an
episode is a finite-horizon dynamic program over the state ``(t, budget_left, robot cache, cloud
cache)`` of ``docs/dynamics.md``. Two reductions keep it small and exact:

* **Cache values.** A cache only matters through the losses its output would score at later
  steps, so per episode the answers a cache can hold are merged when their loss vectors over the
  whole episode are identical (for the zero-one loss: the same predicted label, or any label that
  never occurs, which scores like the empty cache). Slot 0 is always the empty cache and slots are
  numbered in order of first appearance, so at step ``t`` only the slots first seen before ``t``
  can be held and the tables are cut to that prefix.
* **Budget.** At step ``t`` at most ``T - t`` cloud queries can still be spent (one per step in
  both protocols), so budget levels above ``T - t`` share a value and are clipped.

The backward pass computes the values of every budget level at once, so each distinct trace is
solved once however many episodes (budgets, trials) replay it; a forward pass then follows the
stored decisions from each episode's own budget.

Per time step the oracle picks one *macro option* and emits its canonical actions:

* ``"paper"``: options ``0`` reuse robot, ``1`` reuse cloud, ``2`` query robot, ``3`` query cloud
  (only with budget left); each is the action of the same number.
* ``"staged"``: option ``2 * q + o`` with the query set ``q`` (``0`` none, ``1`` robot, ``2``
  cloud, ``3`` both; cloud only with budget left) and the output ``o`` (``0`` robot cache, ``1``
  cloud cache). It is emitted as ``2`` (if the robot is queried), then ``3`` (if the cloud is),
  then ``o``, so no emitted action relies on a conversion rule. The order of the two queries
  within a step does not change any cache, cost or budget, so these eight options reach every
  outcome a sequence of valid raw actions can.

The oracle optimises over exactly the actions every policy may take (the env's ``action_mask``):
an option that outputs a cache must output a filled one (paper: options ``0`` / ``1`` need a filled
robot / cloud cache; staged: the output cache must be filled once this step's queries are done),
and no option relies on a conversion rule.

Tie-breaking: an option is *tied* with the best when its value is within a tolerance of
``1e-13 * T * (1 + alpha * max loss + beta * sum(costs))`` of it, with the largest loss of that
trace: far above float64 rounding over an episode, far below any real difference of rewards, and
per trace so that a plan does not depend on the other episodes of the batch. Among tied options
the lowest option index wins: fewer queries first (none, then robot, then cloud, then both), then
outputting the robot cache before the cloud cache. So a plan never pays for a query that does not
strictly improve the return. The returned value is the exact maximum; the plan's return differs
from it by at most ``T`` times the tolerance (in practice it is equal up to float rounding).

The network model is the fixed budget of ``docs/dynamics.md``: a cloud answer arrives in the step
it is requested.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..envs.rewards import LOSSES, NO_PREDICTION, RewardModel
from ..threads import torch_threads

__all__ = ["OracleSolution", "solve_oracle", "PROTOCOLS"]

#: Protocols the oracle solves (see ``docs/dynamics.md``).
PROTOCOLS = ("paper", "staged")

# Cap on the DP states (summed over steps) solved at once: bounds memory (one int8 decision per
# state is kept for the forward pass) when many distinct long traces have many cache values.
_MAX_CHUNK_STATES = 1 << 26

# Traces whose cache values are grouped at once (bounds the memory of the loss vectors).
_TABLE_BLOCK = 256

_TIE_RTOL = 1e-13


@dataclass
class OracleSolution:
    """The hindsight optimum of a batch of episodes.

    Attributes:
        value: ``[E]`` float64 optimal episode return (sum of rewards).
        actions: ``[E, L]`` int64 optimal action sequence from reset, padded with ``-1``;
            ``L = T`` for ``"paper"`` and ``3 * T`` for ``"staged"``.
    """

    value: torch.Tensor
    actions: torch.Tensor


@dataclass
class _ValueTable:
    """Distinct values one cache can hold, per trace.

    Attributes:
        loss: ``[U, T, K]`` float64 loss of outputting value slot ``k`` at step ``t`` (0 in padded
            slots, which are never reached).
        query: ``[U, T]`` int64 slot the cache holds after a query at step ``t``.
        initial: ``[U]`` int64 slot the cache holds at reset.
        avail: ``[U, T + 1]`` int64 number of leading slots that can be held at the start of step
            ``t`` (``avail[:, T]`` is the number of slots of the trace).
    """

    loss: torch.Tensor
    query: torch.Tensor
    initial: torch.Tensor
    avail: torch.Tensor

    def select(self, idx: torch.Tensor) -> _ValueTable:
        """The table of the traces ``idx``, cut to their largest slot count."""
        k = int(self.avail[idx, -1].max())
        return _ValueTable(self.loss[idx, :, :k], self.query[idx], self.initial[idx], self.avail[idx])


def _value_table(
    label: torch.Tensor,
    pred: torch.Tensor,
    conf: torch.Tensor,
    loss_name: str,
    num_classes: int,
    initial_label: bool,
) -> _ValueTable:
    """Merge the answers one cache can hold into slots of equal loss vectors.

    Candidates are, in order: the empty cache, optionally ``(label[0], 1.0)`` held from reset,
    then the query answers of steps ``0..T-1``. Two filled candidates share a slot when their
    losses at every step of the episode are bitwise equal, which makes them interchangeable for the
    return; the empty cache is always slot 0, alone (it may not be reused).

    Args:
        label: ``[U, T]`` labels.
        pred: ``[U, T]`` the model's predictions.
        conf: ``[U, T]`` the model's confidences (losses are computed in this dtype, as the env
            scores its caches).
        loss_name: key of :data:`LOSSES`.
        num_classes: number of classes.
        initial_label: whether the cache starts holding ``(label[0], 1.0)``.

    Returns:
        The slot table of every trace.
    """
    num, steps = label.shape
    device = label.device
    preds = [torch.full((num, 1), NO_PREDICTION, dtype=pred.dtype, device=device)]
    confs = [torch.zeros((num, 1), dtype=conf.dtype, device=device)]
    times = [-1]
    if initial_label:
        preds.append(label[:, :1].to(pred.dtype))
        confs.append(torch.ones((num, 1), dtype=conf.dtype, device=device))
        times.append(-1)
    offset = len(times)
    preds.append(pred)
    confs.append(conf)
    cand_pred = torch.cat(preds, dim=1)
    cand_conf = torch.cat(confs, dim=1)
    cand_time = torch.tensor(times + list(range(steps)), dtype=torch.int64, device=device)
    n_cand = cand_pred.shape[1]
    shape = (num, n_cand, steps)
    # Expand every argument to the full shape so that any loss in LOSSES sees equal shapes.
    loss = LOSSES[loss_name](
        cand_pred[:, :, None].expand(shape),
        cand_conf[:, :, None].expand(shape),
        label[:, None, :].expand(shape),
        num_classes,
    ).to(torch.float64)

    # Exact grouping of equal loss vectors within each trace: unique rows of (trace, losses).
    # The empty cache never shares a slot: its losses may equal a filled cache's (a label that never
    # occurs), but only a filled cache may be reused (the action mask forbids reusing an empty one).
    is_empty = torch.zeros((num, n_cand, 1), dtype=torch.float64, device=device)
    is_empty[:, 0] = 1.0
    flat = torch.cat(
        [
            torch.arange(num, dtype=torch.float64, device=device).repeat_interleave(n_cand)[:, None],
            is_empty.reshape(num * n_cand, 1),
            loss.reshape(num * n_cand, steps),
        ],
        dim=1,
    )
    _, group = torch.unique(flat, dim=0, return_inverse=True)
    n_groups = int(group.max()) + 1
    first = torch.full((n_groups,), num * n_cand, dtype=torch.int64, device=device)
    first.scatter_reduce_(0, group, torch.arange(num * n_cand, device=device), reduce="amin")
    # The representative of a candidate is the first candidate of its trace with the same losses.
    arange = torch.arange(n_cand, device=device)
    rep = first[group].view(num, n_cand) - n_cand * torch.arange(num, device=device)[:, None]
    is_rep = rep == arange
    slot_of_rep = is_rep.cumsum(dim=1) - 1
    slot = slot_of_rep.gather(1, rep)
    n_slots = int(is_rep.sum(dim=1).max())

    table = torch.zeros((num, n_slots, steps), dtype=torch.float64, device=device)
    # Candidates of one slot have identical rows, so the scatter is deterministic.
    table.scatter_(1, slot[:, :, None].expand(shape), loss)
    first_time = torch.full((num, n_slots), steps, dtype=torch.int64, device=device)
    first_time.scatter_reduce_(1, slot, cand_time.expand(num, n_cand), reduce="amin")
    t_grid = torch.arange(steps + 1, device=device)
    avail = (first_time[:, :, None] < t_grid).sum(dim=1)
    initial = slot[:, 1] if initial_label else torch.zeros(num, dtype=torch.int64, device=device)
    return _ValueTable(
        loss=table.transpose(1, 2).contiguous(),
        query=slot[:, offset:].contiguous(),
        initial=initial.contiguous(),
        avail=avail,
    )


def _value_tables(
    label: torch.Tensor,
    pred: torch.Tensor,
    conf: torch.Tensor,
    loss_name: str,
    num_classes: int,
    initial_label: bool,
) -> _ValueTable:
    """:func:`_value_table` of all traces, built in blocks to bound memory, padded to one width."""
    parts = []
    for lo in range(0, label.shape[0], _TABLE_BLOCK):
        rows = slice(lo, lo + _TABLE_BLOCK)
        parts.append(_value_table(label[rows], pred[rows], conf[rows], loss_name, num_classes, initial_label))
    if len(parts) == 1:
        return parts[0]
    width = max(p.loss.shape[2] for p in parts)
    return _ValueTable(
        loss=torch.cat([torch.nn.functional.pad(p.loss, (0, width - p.loss.shape[2])) for p in parts]),
        query=torch.cat([p.query for p in parts]),
        initial=torch.cat([p.initial for p in parts]),
        avail=torch.cat([p.avail for p in parts]),
    )


def _chunks(robot: _ValueTable, cloud: _ValueTable, top: torch.Tensor) -> list[torch.Tensor]:
    """Split the traces into groups whose padded DP fits :data:`_MAX_CHUNK_STATES`.

    Traces are sorted by size so that a group pads little; results do not depend on the grouping
    (every DP entry is computed elementwise from the same numbers whatever the padding).

    Args:
        robot: robot slot table of all traces.
        cloud: cloud slot table of all traces.
        top: ``[U]`` largest (clipped) budget any episode of the trace starts with.

    Returns:
        Index tensors of the traces of each group.
    """
    num, steps_plus = robot.avail.shape
    steps = steps_plus - 1
    t_grid = torch.arange(steps + 1)
    size = (robot.avail[:, -1] * cloud.avail[:, -1] * (top + 1)).cpu()
    order = torch.argsort(size, stable=True)
    ravail, cavail, top_cpu = robot.avail.cpu(), cloud.avail.cpu(), top.cpu()
    groups: list[torch.Tensor] = []
    start = 0
    r_max = torch.zeros(steps + 1, dtype=torch.int64)
    c_max = torch.zeros(steps + 1, dtype=torch.int64)
    b_max = 0
    for pos in range(num):
        i = int(order[pos])
        r_new = torch.maximum(r_max, ravail[i])
        c_new = torch.maximum(c_max, cavail[i])
        b_new = max(b_max, int(top_cpu[i]))
        levels = (steps - t_grid).clamp(max=b_new) + 1
        states = int((r_new * c_new * levels).sum()) * (pos - start + 1)
        if pos > start and states > _MAX_CHUNK_STATES:
            groups.append(order[start:pos])
            start = pos
            r_new, c_new, b_new = ravail[i], cavail[i], int(top_cpu[i])
        r_max, c_max, b_max = r_new, c_new, b_new
    if num > start:
        groups.append(order[start:num])
    return groups


def _backward(
    robot: _ValueTable,
    cloud: _ValueTable,
    top_budget: int,
    reward: RewardModel,
    staged: bool,
    tol: torch.Tensor,
) -> tuple[torch.Tensor, list[tuple[torch.Tensor, torch.Tensor]]]:
    """Values of all states and the preferred option of each, from the last step back.

    The value tensor of step ``t`` is laid out ``[U, R_t, C_t, B_t + 1]`` (robot slot, cloud
    slot, budget left), with ``R_t``/``C_t`` the slots that can be held at ``t`` and
    ``B_t = min(top_budget, T - t)``; the budget is the innermost dimension because it is the
    longest, which keeps the broadcast loops long.

    Args:
        robot: robot slot table of the group.
        cloud: cloud slot table of the group.
        top_budget: largest budget of the group, at most ``T``.
        reward: the reward model.
        staged: protocol ``"staged"`` (else ``"paper"``).
        tol: ``[U]`` tie tolerance of each trace.

    Returns:
        ``[U, R_0, C_0, B_0 + 1]`` values at reset and, per step, the preferred query group of
        every state (int8 ``[U, R_t, C_t, B_t + 1]``) with the option each group stands for in
        each cache state (int8 ``[U, R_t, C_t, G]``, ``G`` = 3 paper / 4 staged groups).
    """
    num, steps, _ = robot.loss.shape
    device = robot.loss.device
    f64 = torch.float64
    alpha, beta = float(reward.alpha), float(reward.beta)
    c0, c1, c2, c3 = (beta * float(c) for c in reward.costs)
    # Reward of outputting each slot by a reuse action (loss and the reuse action's cost). Reusing
    # the empty cache (slot 0) is masked for every policy, so it is no option of the oracle either.
    out_r = -alpha * robot.loss - c0
    out_c = -alpha * cloud.loss - c1
    out_r[:, :, 0] = float("-inf")
    out_c[:, :, 0] = float("-inf")
    r_avail = [int(x) for x in robot.avail.max(dim=0).values]
    c_avail = [int(x) for x in cloud.avail.max(dim=0).values]
    u_idx = torch.arange(num, device=device)
    neg_inf = float("-inf")

    value = torch.zeros((num, r_avail[steps], c_avail[steps], 1), dtype=f64, device=device)
    decisions: list[tuple[torch.Tensor, torch.Tensor]] = [(torch.empty(0), torch.empty(0))] * steps
    for t in range(steps - 1, -1, -1):
        n_r, n_c = r_avail[t], c_avail[t]
        b_now = min(top_budget, steps - t)
        b_next = value.shape[3] - 1
        qr = robot.query[:, t]
        qc = cloud.query[:, t]
        rr = out_r[:, t, :n_r]  # [U, R]
        rc = out_c[:, t, :n_c]  # [U, C]
        rr_q = out_r[u_idx, t, qr]  # [U]
        rc_q = out_c[u_idx, t, qc]

        # No query: both outputs lead to the same state, so the immediate reward decides.
        none_out = rc[:, None, :] > rr[:, :, None] + tol[:, None, None]  # [U, R, C]
        none_rew = torch.maximum(rr[:, :, None], rc[:, None, :])
        best_none = torch.empty((num, n_r, n_c, b_now + 1), dtype=f64, device=device)
        torch.add(value[:, :n_r, :n_c, :], none_rew[:, :, :, None], out=best_none[..., : b_next + 1])
        if b_now > b_next:
            # Budget b_now = T - t is worth what T - t - 1 is worth once the step is taken.
            best_none[..., b_next + 1 :] = best_none[..., b_next : b_next + 1]

        keep = torch.arange(b_now + 1, device=device).clamp(max=b_next)
        # Next values after a robot query (budget kept) / a cloud query (budget - 1).
        v_rq = value[u_idx, qr][:, :n_c][:, :, keep]  # [U, C, B+1]
        if b_now > 0:
            v_cq = value[u_idx, :, qc][:, :n_r, :b_now]  # [U, R, B]
            v_cq = torch.cat([torch.full((num, n_r, 1), neg_inf, dtype=f64, device=device), v_cq], dim=2)
        else:
            v_cq = torch.full((num, n_r, 1), neg_inf, dtype=f64, device=device)

        if staged:
            # Query robot, then output either cache: robot holds qr, cloud unchanged.
            rob_rew = torch.maximum(rr_q[:, None], rc) - c2  # [U, C]
            rob_out = (rc > rr_q[:, None] + tol[:, None]).to(torch.int8) + 2
            # Query cloud, then output either cache: robot unchanged, cloud holds qc.
            cld_rew = torch.maximum(rr, rc_q[:, None]) - c3  # [U, R]
            cld_out = (rc_q[:, None] > rr + tol[:, None]).to(torch.int8) + 4
            both_rew = torch.maximum(rr_q, rc_q) - c2 - c3  # [U]
            both_out = (rc_q > rr_q + tol).to(torch.int8) + 6
            q_rob = (v_rq + rob_rew[:, :, None])[:, None, :, :]  # [U, 1, C, B+1]
            q_cld = (v_cq + cld_rew[:, :, None])[:, :, None, :]  # [U, R, 1, B+1]
            if b_now > 0:
                v_both = value[u_idx, qr, qc][:, :b_now]  # [U, B]
                v_both = torch.cat([torch.full((num, 1), neg_inf, dtype=f64, device=device), v_both], dim=1)
            else:
                v_both = torch.full((num, 1), neg_inf, dtype=f64, device=device)
            q_both = (v_both + both_rew[:, None])[:, None, None, :]  # [U, 1, 1, B+1]
        else:
            # Paper: a query outputs its own answer and no reuse cost is paid.
            rob_rew = -alpha * robot.loss[u_idx, t, qr] - c2
            cld_rew = -alpha * cloud.loss[u_idx, t, qc] - c3
            q_rob = (v_rq + rob_rew[:, None, None])[:, None, :, :]
            q_cld = (v_cq + cld_rew[:, None, None])[:, :, None, :]

        best = torch.maximum(best_none, q_rob)
        torch.maximum(best, q_cld, out=best)
        if staged:
            torch.maximum(best, q_both, out=best)
        threshold = best - tol[:, None, None, None]
        # Group of the preferred tied option (0 none, 1 robot, 2 cloud, 3 both queried):
        # the first group within the tolerance of the best, as n0 * (1 + n1 * (1 + n2)) with
        # n_g "group g is not tied" (integer arithmetic is much faster than chained where).
        group = (q_cld < threshold).to(torch.int8) if staged else torch.zeros((), dtype=torch.int8)
        group = (q_rob < threshold) * (group + 1)
        group = (best_none < threshold) * (group + 1)
        # The option of each group does not depend on the budget left: one table per (r, c).
        table = torch.empty((num, n_r, n_c, 4 if staged else 3), dtype=torch.int8, device=device)
        table[..., 0] = none_out
        if staged:
            table[..., 1] = rob_out[:, None, :]
            table[..., 2] = cld_out[:, :, None]
            table[..., 3] = both_out[:, None, None]
        else:
            table[..., 1] = 2
            table[..., 2] = 3
        decisions[t] = (group.to(torch.int8), table)
        value = best
    return value, decisions


def _forward(
    robot: _ValueTable,
    cloud: _ValueTable,
    decisions: list[tuple[torch.Tensor, torch.Tensor]],
    trace: torch.Tensor,
    budget: torch.Tensor,
    staged: bool,
) -> torch.Tensor:
    """Follow the stored options from reset for each episode.

    Args:
        robot: robot slot table of the group.
        cloud: cloud slot table of the group.
        decisions: per step, the preferred group of every state and the option of each group
            (from :func:`_backward`).
        trace: ``[n]`` group-local trace of each episode.
        budget: ``[n]`` budget of each episode, at most ``T``.
        staged: protocol ``"staged"``.

    Returns:
        ``[n, T]`` int64 option of each episode at each step.
    """
    steps = len(decisions)
    r = torch.zeros_like(trace)
    c = cloud.initial[trace]
    b = budget.clone()
    options = torch.empty((trace.shape[0], steps), dtype=torch.int64, device=trace.device)
    for t in range(steps):
        group, table = decisions[t]
        _, n_r, n_c, n_b = group.shape
        cell = (trace * n_r + r) * n_c + c
        g = group.reshape(-1)[cell * n_b + b.clamp(max=n_b - 1)].to(torch.int64)
        opt = table.reshape(-1)[cell * table.shape[3] + g].to(torch.int64)
        options[:, t] = opt
        if staged:
            rq = ((opt >> 1) & 1).bool()
            cq = ((opt >> 2) & 1).bool()
        else:
            rq = opt == 2
            cq = opt == 3
        r = torch.where(rq, robot.query[trace, t], r)
        c = torch.where(cq, cloud.query[trace, t], c)
        b = b - cq.to(b.dtype)
    return options


def _staged_actions(options: torch.Tensor) -> torch.Tensor:
    """Canonical raw actions of staged options: ``2`` if robot, ``3`` if cloud, then the output.

    Args:
        options: ``[E, T]`` staged options ``2 * q + o``.

    Returns:
        ``[E, 3 * T]`` int64 actions, padded with ``-1``.
    """
    num, steps = options.shape
    slots = torch.full((num, steps, 3), -1, dtype=torch.int64, device=options.device)
    slots[:, :, 0] = torch.where(((options >> 1) & 1) == 1, 2, -1)
    slots[:, :, 1] = torch.where(((options >> 2) & 1) == 1, 3, -1)
    slots[:, :, 2] = options & 1
    slots = slots.reshape(num, 3 * steps)
    valid = slots >= 0
    pos = valid.cumsum(dim=1) - 1
    # Invalid slots are written to the spare column 3T and dropped.
    pos = torch.where(valid, pos, 3 * steps)
    out = torch.full((num, 3 * steps + 1), -1, dtype=torch.int64, device=options.device)
    out.scatter_(1, pos, torch.where(valid, slots, -1))
    return out[:, : 3 * steps]


def solve_oracle(
    label: torch.Tensor,
    robot_pred: torch.Tensor,
    robot_conf: torch.Tensor,
    cloud_pred: torch.Tensor,
    cloud_conf: torch.Tensor,
    budget: torch.Tensor | int,
    reward: RewardModel,
    num_classes: int,
    protocol: str = "paper",
    initial_cloud_label: bool = False,
) -> OracleSolution:
    """The exact hindsight optimum of each episode of the offloading MDP.

    Episodes with the same trace are solved once (the DP covers every budget at once).

    Args:
        label: ``[E, T]`` int64 ground truth.
        robot_pred: ``[E, T]`` int64 robot predictions.
        robot_conf: ``[E, T]`` float robot confidences (losses are computed in this dtype).
        cloud_pred: ``[E, T]`` int64 cloud predictions.
        cloud_conf: ``[E, T]`` float cloud confidences.
        budget: ``[E]`` (or a scalar) number of cloud queries allowed, ``>= 0``; values above
            ``T`` act as ``T``.
        reward: the reward model (its loss, weights and the costs of all four actions).
        num_classes: number of classes ``K``.
        protocol: ``"paper"`` (one decision per step) or ``"staged"`` (queries, then a reuse).
        initial_cloud_label: staged only: the cloud cache starts holding ``(label[0], 1.0)``.

    Returns:
        The optimal returns and one optimal action sequence per episode (see the module
        docstring for the tie-breaking rule).

    Raises:
        ValueError: for an unknown protocol, ``initial_cloud_label`` with ``"paper"``,
            mismatched shapes or a negative budget.
    """
    if protocol not in PROTOCOLS:
        raise ValueError(f"unknown protocol {protocol!r}; choose one of {PROTOCOLS}")
    if initial_cloud_label and protocol != "staged":
        raise ValueError("initial_cloud_label is defined for the 'staged' protocol only")
    if num_classes < 1:
        raise ValueError(f"num_classes must be positive, got {num_classes}")
    label = torch.as_tensor(label)
    if label.dim() != 2:
        raise ValueError(f"label must be [E, T], got shape {tuple(label.shape)}")
    device = label.device
    fields = [torch.as_tensor(x, device=device) for x in (robot_pred, robot_conf, cloud_pred, cloud_conf)]
    for name, x in zip(("robot_pred", "robot_conf", "cloud_pred", "cloud_conf"), fields):
        if x.shape != label.shape:
            raise ValueError(f"{name} has shape {tuple(x.shape)}, expected {tuple(label.shape)}")
    robot_pred, robot_conf, cloud_pred, cloud_conf = fields
    num, steps = label.shape
    budget = torch.as_tensor(budget, dtype=torch.int64, device=device)
    if budget.dim() == 0:
        budget = budget.expand(num)
    elif budget.numel() == num:
        # Accept [E, 1] and similar layouts of one budget per episode.
        budget = budget.reshape(num)
    if budget.shape != (num,):
        raise ValueError(f"budget must be [E] = [{num}], got shape {tuple(budget.shape)}")
    if bool((budget < 0).any()):
        raise ValueError("budget must be non-negative")
    staged = protocol == "staged"
    width = 3 * steps if staged else steps
    if num == 0 or steps == 0:
        return OracleSolution(
            value=torch.zeros(num, dtype=torch.float64, device=device),
            actions=torch.full((num, width), -1, dtype=torch.int64, device=device),
        )
    budget = budget.clamp(max=steps)
    # The DP is a few thousand memory-bound elementwise ops: one thread is fastest, and a second
    # one makes every op wait for a descheduled thread whenever the other core is busy.
    with torch_threads(1):
        trace_fields = (label, robot_pred, robot_conf, cloud_pred, cloud_conf)
        return _solve(*trace_fields, budget, reward, num_classes, staged, initial_cloud_label)


def _solve(
    label: torch.Tensor,
    robot_pred: torch.Tensor,
    robot_conf: torch.Tensor,
    cloud_pred: torch.Tensor,
    cloud_conf: torch.Tensor,
    budget: torch.Tensor,
    reward: RewardModel,
    num_classes: int,
    staged: bool,
    initial_cloud_label: bool,
) -> OracleSolution:
    """:func:`solve_oracle` on validated inputs (non-empty, budgets clipped to ``T``)."""
    device = label.device
    num, steps = label.shape
    if not robot_conf.is_floating_point():
        robot_conf = robot_conf.to(torch.float32)
    if not cloud_conf.is_floating_point():
        cloud_conf = cloud_conf.to(torch.float32)

    # Episodes replaying the same trace share one DP.
    trace_fields = (label, robot_pred, robot_conf, cloud_pred, cloud_conf)
    key = torch.cat([x.to(torch.float64) for x in trace_fields], dim=1)
    _, inverse = torch.unique(key, dim=0, return_inverse=True)
    n_traces = int(inverse.max()) + 1
    first = torch.full((n_traces,), num, dtype=torch.int64, device=device)
    first.scatter_reduce_(0, inverse, torch.arange(num, device=device), reduce="amin")
    top = torch.zeros(n_traces, dtype=torch.int64, device=device)
    top.scatter_reduce_(0, inverse, budget, reduce="amax")

    u_label = label[first].to(torch.int64)
    loss_name, init = reward.loss, initial_cloud_label
    robot = _value_tables(u_label, robot_pred[first], robot_conf[first], loss_name, num_classes, False)
    cloud = _value_tables(u_label, cloud_pred[first], cloud_conf[first], loss_name, num_classes, init)

    # Per trace, so that a trace's plan does not depend on the other traces of the batch.
    max_loss = torch.maximum(robot.loss.abs().amax(dim=(1, 2)), cloud.loss.abs().amax(dim=(1, 2)))
    scale = 1.0 + float(reward.alpha) * max_loss + float(reward.beta) * sum(float(c) for c in reward.costs)
    tol = _TIE_RTOL * steps * scale

    value = torch.empty(num, dtype=torch.float64, device=device)
    options = torch.empty((num, steps), dtype=torch.int64, device=device)
    for group in _chunks(robot, cloud, top):
        group = group.to(device)
        g_robot, g_cloud = robot.select(group), cloud.select(group)
        v0, decisions = _backward(g_robot, g_cloud, int(top[group].max()), reward, staged, tol[group])
        local = torch.full((n_traces,), -1, dtype=torch.int64, device=device)
        local[group] = torch.arange(group.shape[0], device=device)
        episodes = torch.nonzero(local[inverse] >= 0).squeeze(1)
        trace = local[inverse[episodes]]
        b0 = budget[episodes]
        c_init = g_cloud.initial[trace]
        value[episodes] = v0[trace, 0, c_init, b0.clamp(max=v0.shape[3] - 1)]
        options[episodes] = _forward(g_robot, g_cloud, decisions, trace, b0, staged)
        # Free this group's decisions before the next group's backward pass allocates its own.
        del v0, decisions

    actions = _staged_actions(options) if staged else options
    return OracleSolution(value=value, actions=actions)
