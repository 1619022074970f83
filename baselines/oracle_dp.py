"""The hindsight oracle: the exact optimum of the offloading MDP by dynamic programming.

Knowing an episode's whole trace (labels and both models' answers) and its link plan (when the
answer of a request sent at each step arrives, or that it never does, and when the link takes the
next request), the best return of an episode is a finite-horizon dynamic program over the state
``(t, request in flight, budget_left, robot cache, cloud cache)`` of ``docs/dynamics.md``:

* **Request in flight.** The link is either free or busy with the request sent at some step
  ``tau`` (``t < free_at[tau]``); in hindsight ``tau`` says everything that request will still
  do: its answer enters the cloud cache at the start of step ``arrival[tau]`` (or never), and the
  link is free again at ``free_at[tau]``. At step ``t`` the states are "free" and every ``tau < t``
  with ``free_at[tau] > t``; with the paper's instant link only "free" exists, and the program is
  exactly the instant one.

Three reductions keep it small and exact:

* **Cache values.** A cache only matters through the losses its output would score at later
  steps, so per episode the answers a cache can hold are merged when their loss vectors over the
  whole episode are identical (for the zero-one loss: the same predicted label). Slot 0 is always
  the empty cache, alone (it may not be reused), and slots are numbered in order of first
  appearance, so at step ``t`` only the slots first seen before ``t`` can be held and the tables
  are cut to that prefix.
* **Budget.** From step ``t`` on at most ``M[t]`` requests can still be sent, with
  ``M[t] = max(M[t + 1], 1 + M[free_at[t]])`` and ``M[s] = 0`` for ``s >= T`` (``T - t`` with the
  instant link, fewer when the link is busy after each request), so budget levels above ``M[t]``
  share a value and are clipped.
* **Episodes.** The backward pass computes the values of every budget level at once, so each
  distinct (trace, link plan) is solved once however many episodes (budgets) replay it; a forward
  pass then follows the stored decisions from each episode's own budget.

Per time step the oracle picks one *macro option* and emits its canonical actions:

* ``"paper"``: options ``0`` reuse robot, ``1`` reuse cloud, ``2`` query robot, ``3`` query cloud
  (only with budget left and the link free); each is the action of the same number. Option ``3``
  outputs the cloud cache as it stands once its own answer is in, if that answer comes at once.
* ``"staged"``: option ``2 * q + o`` with the query set ``q`` (``0`` none, ``1`` robot, ``2``
  cloud, ``3`` both; cloud only with budget left and the link free) and the output ``o`` (``0``
  robot cache, ``1`` cloud cache). It is emitted as ``2`` (if the robot is queried), then ``3``
  (if the cloud is), then ``o``, so no emitted action relies on a conversion rule. The order of
  the two queries within a step does not change any cache, cost, budget or link state, so these
  eight options reach every outcome a sequence of valid raw actions can.

The oracle optimises over exactly the actions every policy may take (the env's ``action_mask``):
an option that outputs a cache must output a filled one (paper: options ``0`` / ``1`` need a filled
robot / cloud cache; staged: the output cache must be filled once this step's queries are done,
which a pending answer is not), a cloud query needs budget and a free link, and no option relies
on a conversion rule.

Tie-breaking: an option is *tied* with the best when its value is within a tolerance of
``1e-13 * T * (1 + alpha * max loss + beta * sum(costs))`` of it, with the largest loss of that
trace: far above float64 rounding over an episode, far below any real difference of rewards, and
per trace so that a plan does not depend on the other episodes of the batch. Among tied options
the lowest option index wins: fewer queries first (none, then robot, then cloud, then both), then
outputting the robot cache before the cloud cache. So a plan never pays for a query that does not
strictly improve the return. The returned value is the exact maximum; the plan's return differs
from it by at most ``T`` times the tolerance (in practice it is equal up to float rounding).

The budget is the fixed budget of ``docs/dynamics.md``; without a link plan the link is the
paper's instant one (every answer arrives in the step it is requested).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from offbench.envs.links.interface import LinkPlan
from offbench.envs.rewards import LOSSES, NO_PREDICTION, RewardModel
from offbench.threads import torch_threads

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




@dataclass
class _LinkTable:
    """The link plan of each trace, as the dynamic program walks it.

    The link state at step ``t`` is ``0`` (free) or ``1..P_t``: busy with the ``j``-th request
    ``tau < t`` with ``free_at[tau] > t`` (in order of ``tau``).

    Attributes:
        n_states: ``[U, T + 1]`` int64 link states at step ``t`` (1 + the busy ones).
        next_state: ``[U, T, P]`` int64 state at ``t + 1`` of each state at ``t`` when no request
            is sent at ``t`` (``P`` = the largest state count; padded states go to 0).
        deliver: ``[U, T, P]`` int64 cloud slot whose answer enters the cache at the start of
            ``t + 1`` in each state at ``t`` (``-1``: none).
        sent_state: ``[U, T]`` int64 state at ``t + 1`` after a request sent at ``t``.
        at_once: ``[U, T]`` bool the answer of a request sent at ``t`` is in the cache for the
            output of its own decision.
        by_next: ``[U, T]`` bool that answer is in the cache at ``t + 1`` (at once, or arriving at
            the start of ``t + 1``).
        max_sends: ``[U, T + 1]`` int64 most requests that can still be sent from step ``t`` on
            with the link free at ``t`` (``M[t]`` of the module docstring).
    """

    n_states: torch.Tensor
    next_state: torch.Tensor
    deliver: torch.Tensor
    sent_state: torch.Tensor
    at_once: torch.Tensor
    by_next: torch.Tensor
    max_sends: torch.Tensor

    def select(self, idx: torch.Tensor) -> _LinkTable:
        """The table of the traces ``idx``, cut to their largest state count."""
        p = int(self.n_states[idx].max())
        return _LinkTable(
            n_states=self.n_states[idx],
            next_state=self.next_state[idx, :, :p],
            deliver=self.deliver[idx, :, :p],
            sent_state=self.sent_state[idx],
            at_once=self.at_once[idx],
            by_next=self.by_next[idx],
            max_sends=self.max_sends[idx],
        )


def _link_table(arrival: torch.Tensor, free_at: torch.Tensor, cloud_query: torch.Tensor) -> _LinkTable:
    """Enumerate the link states of each trace's plan.

    Args:
        arrival: ``[U, T]`` int64 step the answer of a request sent at ``t`` is in the cache
            (:data:`LOST`: never).
        free_at: ``[U, T]`` int64 first step the next request may be sent.
        cloud_query: ``[U, T]`` int64 cloud slot of the answer of a request sent at ``t``.

    Returns:
        The trace's :class:`_LinkTable`.
    """
    num, steps = arrival.shape
    device = arrival.device
    t_row = torch.arange(steps + 1, device=device)[:, None]  # [T + 1, 1]
    tau = torch.arange(steps, device=device)  # [T]
    # busy[u, t, tau]: at step t the link is busy with the request sent at tau.
    busy = (tau < t_row) & (free_at[:, None, :] > t_row)  # [U, T + 1, T]
    pos = busy.cumsum(dim=2)  # state index (1-based) of tau among the busy ones
    n_states = 1 + busy.sum(dim=2)
    width = int(n_states.max())
    # tau of each state: state_tau[u, t, j] (-1 for "free" and for padding).
    state_tau = torch.full((num, steps + 1, width + 1), -1, dtype=torch.int64, device=device)
    state_tau.scatter_(2, torch.where(busy, pos, width), tau.expand(num, steps + 1, steps).clone())
    state_tau = state_tau[:, :, :width]

    cur = state_tau[:, :steps]  # [U, T, P]
    has = cur >= 0
    tau_c = cur.clamp(min=0)
    nxt_busy = busy[:, 1:].gather(2, tau_c)  # still busy at t + 1
    next_state = torch.where(has & nxt_busy, pos[:, 1:].gather(2, tau_c), 0)
    t_next = torch.arange(1, steps + 1, device=device)[None, :, None]
    arrives = has & (arrival.gather(1, tau_c.reshape(num, -1)).reshape(tau_c.shape) == t_next)
    deliver = torch.where(arrives, cloud_query.gather(1, tau_c.reshape(num, -1)).reshape(tau_c.shape), -1)

    t_now = torch.arange(steps, device=device)
    sent_busy = busy[:, 1:, :].diagonal(dim1=1, dim2=2)  # busy[u, t + 1, t]
    sent_pos = pos[:, 1:, :].diagonal(dim1=1, dim2=2)
    sent_state = torch.where(sent_busy, sent_pos, 0)
    at_once = arrival == t_now
    by_next = at_once | (arrival == t_now + 1)

    max_sends = torch.zeros((num, steps + 1), dtype=torch.int64, device=device)
    free_c = free_at.clamp(max=steps)
    for t in range(steps - 1, -1, -1):
        after = max_sends.gather(1, free_c[:, t : t + 1]).squeeze(1)
        max_sends[:, t] = torch.maximum(max_sends[:, t + 1], 1 + after)
    return _LinkTable(
        n_states=n_states,
        next_state=next_state,
        deliver=deliver,
        sent_state=sent_state,
        at_once=at_once,
        by_next=by_next,
        max_sends=max_sends,
    )


def _budget_levels(link: _LinkTable, top_budget: int) -> list[int]:
    """Largest budget level each step's value tensor keeps for a group: ``min(top, max M[t])``."""
    return [min(top_budget, int(m)) for m in link.max_sends.max(dim=0).values]


def _chunks(robot: _ValueTable, cloud: _ValueTable, link: _LinkTable, top: torch.Tensor) -> list[torch.Tensor]:
    """Split the traces into groups whose padded DP fits :data:`_MAX_CHUNK_STATES`.

    Traces are sorted by size so that a group pads little; results do not depend on the grouping
    (every DP entry is computed elementwise from the same numbers whatever the padding).

    Args:
        robot: robot slot table of all traces.
        cloud: cloud slot table of all traces.
        link: link table of all traces.
        top: ``[U]`` largest (clipped) budget any episode of the trace starts with.

    Returns:
        Index tensors of the traces of each group.
    """
    num = robot.avail.shape[0]
    ravail, cavail, top_cpu = robot.avail.cpu(), cloud.avail.cpu(), top.cpu()
    states, sends = link.n_states.cpu(), link.max_sends.cpu()
    levels_each = torch.minimum(sends, top_cpu[:, None]) + 1
    size = (ravail * cavail * states * levels_each).sum(dim=1)
    order = torch.argsort(size, stable=True)
    groups: list[torch.Tensor] = []
    start = 0
    r_max = c_max = j_max = l_max = torch.zeros(ravail.shape[1], dtype=torch.int64)
    for pos in range(num):
        i = int(order[pos])
        r_new, c_new = torch.maximum(r_max, ravail[i]), torch.maximum(c_max, cavail[i])
        j_new, l_new = torch.maximum(j_max, states[i]), torch.maximum(l_max, levels_each[i])
        total = int((r_new * c_new * j_new * l_new).sum()) * (pos - start + 1)
        if pos > start and total > _MAX_CHUNK_STATES:
            groups.append(order[start:pos])
            start = pos
            r_new, c_new, j_new, l_new = ravail[i], cavail[i], states[i], levels_each[i]
        r_max, c_max, j_max, l_max = r_new, c_new, j_new, l_new
    if num > start:
        groups.append(order[start:num])
    return groups


def _backward(
    robot: _ValueTable,
    cloud: _ValueTable,
    link: _LinkTable,
    top_budget: int,
    reward: RewardModel,
    staged: bool,
    tol: torch.Tensor,
) -> tuple[torch.Tensor, list[tuple[torch.Tensor, torch.Tensor]]]:
    """Values of all states and the preferred option of each, from the last step back.

    The value tensor of step ``t`` is laid out ``[U, J_t, R_t, C_t, B_t + 1]`` (link state, robot
    slot, cloud slot, budget left), with ``J_t`` the link states, ``R_t``/``C_t`` the slots that
    can be held at ``t`` and ``B_t`` the budget levels kept (:func:`_budget_levels`); the budget
    is the innermost dimension because it is the longest, which keeps the broadcast loops long.

    Args:
        robot: robot slot table of the group.
        cloud: cloud slot table of the group.
        link: link table of the group.
        top_budget: largest budget of the group, at most ``T``.
        reward: the reward model.
        staged: protocol ``"staged"`` (else ``"paper"``).
        tol: ``[U]`` tie tolerance of each trace.

    Returns:
        ``[U, J_0, R_0, C_0, B_0 + 1]`` values at reset and, per step, the preferred query group
        of every state (int8 ``[U, J_t, R_t, C_t, B_t + 1]``) with the option each group stands
        for in each cache state (int8 ``[U, R_t, C_t, G]``, ``G`` = 3 paper / 4 staged groups).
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
    j_avail = [int(x) for x in link.n_states.max(dim=0).values]
    levels = _budget_levels(link, top_budget)
    u_idx = torch.arange(num, device=device)
    neg_inf = float("-inf")

    value = torch.zeros((num, j_avail[steps], r_avail[steps], c_avail[steps], 1), dtype=f64, device=device)
    decisions: list[tuple[torch.Tensor, torch.Tensor]] = [(torch.empty(0), torch.empty(0))] * steps
    for t in range(steps - 1, -1, -1):
        n_j, n_r, n_c = j_avail[t], r_avail[t], c_avail[t]
        b_now, b_next = levels[t], value.shape[4] - 1
        qr = robot.query[:, t]
        qc = cloud.query[:, t]
        rr = out_r[:, t, :n_r]  # [U, R]
        rc = out_c[:, t, :n_c]  # [U, C]
        rr_q = out_r[u_idx, t, qr]  # [U]
        # Budget b maps to b (clipped to the next step's levels) without a request, to b - 1 with
        # one; b_now <= b_next + 1 always, so b - 1 needs no clipping.
        keep = torch.arange(b_now + 1, device=device).clamp(max=b_next)

        # ---- No request sent: the link state moves on and a due answer enters the cloud cache.
        if n_j == 1 and value.shape[1] == 1:
            nxt = value  # the link is free now and next step: nothing to move or deliver
        else:
            nxt = value[u_idx[:, None], link.next_state[:, t, :n_j]]  # [U, J, R', C', B'+1]
            deliver = link.deliver[:, t, :n_j]
            if bool((deliver >= 0).any()):
                c_map = torch.where(deliver[:, :, None] >= 0, deliver[:, :, None], torch.arange(n_c, device=device))
                shape = (num, n_j, nxt.shape[2], n_c, nxt.shape[4])
                nxt = nxt.gather(3, c_map[:, :, None, :, None].expand(shape))
        nxt = nxt[:, :, :, :n_c]
        # Robot query: robot holds qr (paper and staged alike).
        v_rq = nxt[u_idx, :, qr]  # [U, J, C, B'+1]
        if b_now != b_next:
            v_rq = v_rq[..., keep]

        # ---- A request sent now (link free, budget left): the cloud cache holds its answer once
        # it is in; otherwise the current cache stays until the arrival.
        in_next = link.by_next[:, t]
        if bool(in_next.all()):
            # The next cache is qc whatever the current one: [U, R', 1, B'+1].
            v_cq = value[u_idx, link.sent_state[:, t], :, qc][:, :, None, :]
        else:
            sent = value[u_idx, link.sent_state[:, t]]  # [U, R', C', B'+1]
            c_map = torch.where(in_next[:, None], qc[:, None], torch.arange(n_c, device=device))
            v_cq = sent.gather(2, c_map[:, None, :, None].expand(num, sent.shape[1], n_c, sent.shape[3]))
        v_cq = v_cq[..., :b_now]
        blank = torch.full((*v_cq.shape[:3], 1), neg_inf, dtype=f64, device=device)
        v_cq = torch.cat([blank, v_cq], dim=3)  # budget 0: no request
        v_both = v_cq[u_idx, qr]  # [U, Cq, B+1]
        v_cq = v_cq[:, :n_r]  # [U, R, Cq, B+1]
        at_once = link.at_once[:, t]
        now_all = bool(at_once.all())
        # The cloud cache a step's output sees after the request: its answer if it came at once.
        if now_all:
            rc_after = out_c[u_idx, t, qc][:, None]  # [U, 1]
        else:
            rc_after = torch.where(at_once[:, None], out_c[u_idx, t, qc][:, None], rc)  # [U, C]

        # No query: both outputs lead to the same state, so the immediate reward decides.
        none_out = rc[:, None, :] > rr[:, :, None] + tol[:, None, None]  # [U, R, C]
        none_rew = torch.maximum(rr[:, :, None], rc[:, None, :])
        q_none = torch.empty((num, n_j, n_r, n_c, b_now + 1), dtype=f64, device=device)
        torch.add(nxt[:, :, :n_r], none_rew[:, None, :, :, None], out=q_none[..., : b_next + 1])
        if b_now > b_next:
            # Budget b_now is worth what b_next is worth once the step is taken without a request.
            q_none[..., b_next + 1 :] = q_none[..., b_next : b_next + 1]

        if staged:
            # Query robot, then output either cache: robot holds qr, cloud unchanged.
            rob_rew = torch.maximum(rr_q[:, None], rc) - c2  # [U, C]
            rob_out = (rc > rr_q[:, None] + tol[:, None]).to(torch.int8) + 2
            # Query cloud, then output either cache: robot unchanged, cloud as above.
            cld_rew = torch.maximum(rr[:, :, None], rc_after[:, None, :]) - c3  # [U, R, Ca]
            cld_out = (rc_after[:, None, :] > rr[:, :, None] + tol[:, None, None]).to(torch.int8) + 4
            both_rew = torch.maximum(rr_q[:, None], rc_after) - c2 - c3  # [U, Ca]
            both_out = (rc_after > rr_q[:, None] + tol[:, None]).to(torch.int8) + 6
            q_rob = (v_rq + rob_rew[:, None, :, None])[:, :, None]  # [U, J, 1, C, B+1]
            q_cld = v_cq + cld_rew[:, :, :, None]  # [U, R, C or 1, B+1]
            q_both = (v_both + both_rew[:, :, None])[:, None]  # [U, 1, C or 1, B+1]
        else:
            # Paper: a robot query outputs its own answer; a cloud query outputs the cloud cache
            # once its answer is in (a pending answer leaves the current cache, even an empty one).
            rob_rew = -alpha * robot.loss[u_idx, t, qr] - c2
            cld_loss = cloud.loss[u_idx, t, qc][:, None] if now_all else torch.where(
                at_once[:, None], cloud.loss[u_idx, t, qc][:, None], cloud.loss[:, t, :n_c]
            )
            cld_rew = -alpha * cld_loss - c3  # [U, C or 1]
            q_rob = (v_rq + rob_rew[:, None, None, None])[:, :, None]
            q_cld = v_cq + cld_rew[:, None, :, None]

        best = torch.maximum(q_none, q_rob)
        free = best[:, 0]  # requests go out only from the free link state
        torch.maximum(free, q_cld, out=free)
        if staged:
            torch.maximum(free, q_both, out=free)
        threshold = best - tol[:, None, None, None, None]
        # Group of the preferred tied option (0 none, 1 robot, 2 cloud, 3 both queried): the first
        # group within the tolerance of the best, as n0 * (1 + n1 * (1 + n2)) with n_g "group g is
        # not tied" (integer arithmetic is much faster than chained where). In a busy link state
        # one of the first two groups is always tied.
        n_none = (q_none < threshold).to(torch.int8)
        n_rob = (q_rob < threshold).to(torch.int8)
        if not staged:
            # Paper: group 2 (cloud) is n0 * n1, which in a busy state never happens.
            group = n_none * (n_rob + 1)
        else:
            n_cld = (q_cld < threshold[:, 0]).to(torch.int8)
            if n_j == 1:
                group = n_none * (n_rob * (n_cld[:, None] + 1) + 1)
            else:
                group = n_none * (n_rob + 1)
                group[:, 0] = n_none[:, 0] * (n_rob[:, 0] * (n_cld + 1) + 1)
        # The option of each group does not depend on the budget or the link: one per (r, c).
        table = torch.empty((num, n_r, n_c, 4 if staged else 3), dtype=torch.int8, device=device)
        table[..., 0] = none_out
        if staged:
            table[..., 1] = rob_out[:, None, :]
            table[..., 2] = cld_out
            table[..., 3] = both_out[:, None, :]
        else:
            table[..., 1] = 2
            table[..., 2] = 3
        decisions[t] = (group, table)
        value = best
    return value, decisions


def _forward(
    robot: _ValueTable,
    cloud: _ValueTable,
    link: _LinkTable,
    decisions: list[tuple[torch.Tensor, torch.Tensor]],
    trace: torch.Tensor,
    budget: torch.Tensor,
    staged: bool,
) -> torch.Tensor:
    """Follow the stored options from reset for each episode.

    Args:
        robot: robot slot table of the group.
        cloud: cloud slot table of the group.
        link: link table of the group.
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
    j = torch.zeros_like(trace)
    b = budget.clone()
    options = torch.empty((trace.shape[0], steps), dtype=torch.int64, device=trace.device)
    for t in range(steps):
        group, table = decisions[t]
        _, n_j, n_r, n_c, n_b = group.shape
        cell = ((trace * n_j + j) * n_r + r) * n_c + c
        g = group.reshape(-1)[cell * n_b + b.clamp(max=n_b - 1)].to(torch.int64)
        opt = table.reshape(-1)[((trace * n_r + r) * n_c + c) * table.shape[3] + g].to(torch.int64)
        options[:, t] = opt
        if staged:
            rq = ((opt >> 1) & 1).bool()
            cq = ((opt >> 2) & 1).bool()
        else:
            rq = opt == 2
            cq = opt == 3
        r = torch.where(rq, robot.query[trace, t], r)
        qc = cloud.query[trace, t]
        delivered = link.deliver[trace, t, j.clamp(max=link.deliver.shape[2] - 1)]
        c_wait = torch.where(delivered >= 0, delivered, c)
        c = torch.where(cq, torch.where(link.by_next[trace, t], qc, c), c_wait)
        j = torch.where(cq, link.sent_state[trace, t], link.next_state[trace, t, j.clamp(max=link.next_state.shape[2] - 1)])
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
    link: LinkPlan | None = None,
) -> OracleSolution:
    """The exact hindsight optimum of each episode of the offloading MDP.

    Episodes with the same trace and link plan are solved once (the DP covers every budget at
    once).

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
        link: the episodes' link plans (``[E, T]``, e.g. from ``env.episode_link``); ``None`` is
            the paper's instant link.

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
    if link is not None and link.arrival.shape != label.shape:
        raise ValueError(f"the link plan is {tuple(link.arrival.shape)}, expected {tuple(label.shape)}")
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
    if link is None:
        t = torch.arange(steps, dtype=torch.int64, device=device).expand(num, steps)
        arrival, free_at = t, t + 1
    else:
        arrival, free_at = link.arrival.to(device), link.free_at.to(device)
    # The DP is a few thousand memory-bound elementwise ops: one thread is fastest, and a second
    # one makes every op wait for a descheduled thread whenever the other core is busy.
    with torch_threads(1):
        trace_fields = (label, robot_pred, robot_conf, cloud_pred, cloud_conf)
        return _solve(*trace_fields, arrival, free_at, budget, reward, num_classes, staged, initial_cloud_label)


def _solve(
    label: torch.Tensor,
    robot_pred: torch.Tensor,
    robot_conf: torch.Tensor,
    cloud_pred: torch.Tensor,
    cloud_conf: torch.Tensor,
    arrival: torch.Tensor,
    free_at: torch.Tensor,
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

    # Episodes replaying the same trace over the same link plan share one DP.
    key_fields = (label, robot_pred, robot_conf, cloud_pred, cloud_conf, arrival, free_at)
    key = torch.cat([x.to(torch.float64) for x in key_fields], dim=1)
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
    link = _link_table(arrival[first], free_at[first], cloud.query)

    # Per trace, so that a trace's plan does not depend on the other traces of the batch.
    max_loss = torch.maximum(robot.loss.abs().amax(dim=(1, 2)), cloud.loss.abs().amax(dim=(1, 2)))
    scale = 1.0 + float(reward.alpha) * max_loss + float(reward.beta) * sum(float(c) for c in reward.costs)
    tol = _TIE_RTOL * steps * scale

    value = torch.empty(num, dtype=torch.float64, device=device)
    options = torch.empty((num, steps), dtype=torch.int64, device=device)
    for group in _chunks(robot, cloud, link, top):
        group = group.to(device)
        g_robot, g_cloud, g_link = robot.select(group), cloud.select(group), link.select(group)
        v0, decisions = _backward(g_robot, g_cloud, g_link, int(top[group].max()), reward, staged, tol[group])
        local = torch.full((n_traces,), -1, dtype=torch.int64, device=device)
        local[group] = torch.arange(group.shape[0], device=device)
        episodes = torch.nonzero(local[inverse] >= 0).squeeze(1)
        trace = local[inverse[episodes]]
        b0 = budget[episodes]
        c_init = g_cloud.initial[trace]
        value[episodes] = v0[trace, 0, 0, c_init, b0.clamp(max=v0.shape[4] - 1)]
        options[episodes] = _forward(g_robot, g_cloud, g_link, decisions, trace, b0, staged)
        # Free this group's decisions before the next group's backward pass allocates its own.
        del v0, decisions

    actions = _staged_actions(options) if staged else options
    return OracleSolution(value=value, actions=actions)
