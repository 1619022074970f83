"""Raw-torch reference loops: the yardsticks the speed benchmarks are divided by.

Absolute times differ between machines (and, on a shared machine, between minutes), so every
speed figure of the regression benchmarks is a ratio to a reference loop timed in the same run,
interleaved with it round by round. A reference does comparable work with plain torch ops and no
offbench or TorchRL code, so the ratio moves when offbench (or the TorchRL machinery it runs
through) gets slower or faster, and stays put when the machine does.

The recipes are fixed: changing one changes what every ratio means, so each has a version
(:data:`ENV_REFERENCE`, :data:`DP_REFERENCE`, :data:`STARTUP_REFERENCE`) that the baseline
records, and the compare step refuses a baseline measured against another version.
"""

from __future__ import annotations

import subprocess
import sys

import torch

__all__ = [
    "ENV_REFERENCE",
    "DP_REFERENCE",
    "STARTUP_REFERENCE",
    "EnvStepReference",
    "BackwardInductionReference",
    "startup_command",
    "run_startup_reference",
]

#: Version of :class:`EnvStepReference`'s recipe.
ENV_REFERENCE = "env-step-v1"
#: Version of :class:`BackwardInductionReference`'s recipe.
DP_REFERENCE = "backward-induction-v1"
#: Version of :func:`startup_command`'s recipe.
STARTUP_REFERENCE = "interpreter-startup-v1"


class EnvStepReference:
    """One batched env step's worth of raw tensor ops, repeated.

    A batched offloading step on ``num_envs`` slots is a fixed mix of small ops on
    ``[num_envs]`` tensors: on Faces-v0 the profiler counts about 120 top-level aten ops per
    step, of which 9 gathers from the flattened ``[traces * T]`` bank, 17 ``where``, about 70
    arithmetic, comparison and conversion ops, and a ``stack`` of the observation columns. At
    4096 slots each op costs a few microseconds of dispatch and little memory traffic, so a loop
    of the same op mix on tensors of the same size costs what the step's tensor work costs on this
    machine, without TorchRL's step bookkeeping, the policy module or offbench's Python. The
    env's speed divided by this loop's speed is therefore a property of the code, not of the
    machine.

    Args:
        num_envs: slots of the batch (the env benchmark's ``num_envs``).
        horizon: steps per trace (80, as Faces).
        num_traces: traces of the flattened table (2,000, as the Faces train split).
        seed: seed of the loop's own generator.
    """

    GATHERS = 9
    WHERES = 17
    ARITHMETIC = 70
    COLUMNS = 14

    def __init__(self, num_envs: int = 4096, *, horizon: int = 80, num_traces: int = 2000, seed: int = 0) -> None:
        if num_envs < 1 or horizon < 1 or num_traces < 1:
            raise ValueError("num_envs, horizon and num_traces must be >= 1")
        self.generator = torch.Generator().manual_seed(seed)
        self.num_envs = num_envs
        self.horizon = horizon
        self.table = torch.rand(num_traces * horizon, generator=self.generator)
        self.labels = torch.randint(12, (num_traces * horizon,), generator=self.generator)
        self.row = torch.randint(num_traces, (num_envs,), generator=self.generator)
        self.t = torch.zeros(num_envs, dtype=torch.int64)
        self.state = torch.zeros(num_envs)
        self.mask = torch.ones(num_envs, 4, dtype=torch.bool)

    def step(self) -> torch.Tensor:
        """One step: a random valid action, gathers, wheres, arithmetic, the observation stack."""
        u = torch.rand(self.mask.shape, generator=self.generator)
        action = torch.where(self.mask, u, -1.0).argmax(-1)
        idx = self.row * self.horizon + self.t.clamp(max=self.horizon - 1)
        chosen = action == 2
        values = [self.table[(idx + k) % self.table.numel()] for k in range(self.GATHERS - 1)]
        label = self.labels[idx]
        x = self.state
        # Where and arithmetic in the proportions of the step; each result feeds the next, as in
        # the env, so nothing is a no-op.
        for k in range(self.WHERES):
            x = torch.where(chosen, values[k % len(values)], x)
        ops = 0
        while ops < self.ARITHMETIC:
            y = x * 0.5 + values[ops % len(values)]
            z = (y > 0.25) & ~chosen
            x = torch.where(z, y, x).to(torch.float32)
            ops += 6
        columns = [x] + values + [label.to(torch.float32)]
        columns += [x] * (self.COLUMNS - len(columns))
        obs = torch.stack(columns[: self.COLUMNS], dim=-1)
        self.state = x.clamp(0.0, 1.0)
        self.t = torch.where(self.t + 1 >= self.horizon, 0, self.t + 1)
        self.mask = obs[:, :4] >= 0.0
        return obs

    def run(self, steps: int) -> None:
        """``steps`` steps of the loop."""
        for _ in range(steps):
            self.step()


class BackwardInductionReference:
    """A finite-horizon dynamic program over (cache, cache, budget) states in raw torch.

    The hindsight oracle solves, per distinct trace, a backward pass over values laid out
    ``[traces, robot slots, cloud slots, budget left]`` (float64), choosing at each step between
    reusing, a robot query (a gather along the robot slots) and a cloud query (a gather along the
    cloud slots, one budget level down), then follows the stored decisions forward for every
    episode. This loop does the same passes on tensors of the evaluation protocol's size (2,000
    episodes replaying 100 traces, T = 80, about as many cache slots as Faces traces hold), with
    random rewards, so its time is what that amount of DP work costs on this machine.

    Args:
        episodes: episodes of the forward pass.
        traces: distinct traces of the backward pass.
        horizon: T.
        robot_slots: values the robot cache can hold.
        cloud_slots: values the cloud cache can hold.
        seed: seed of the random rewards.
    """

    def __init__(
        self,
        episodes: int = 2000,
        *,
        traces: int = 100,
        horizon: int = 80,
        robot_slots: int = 6,
        cloud_slots: int = 8,
        seed: int = 0,
    ) -> None:
        g = torch.Generator().manual_seed(seed)
        self.horizon = horizon
        self.reward_robot = -torch.rand(traces, horizon, robot_slots, generator=g, dtype=torch.float64)
        self.reward_cloud = -torch.rand(traces, horizon, cloud_slots, generator=g, dtype=torch.float64)
        self.query_robot = torch.randint(robot_slots, (traces, horizon), generator=g)
        self.query_cloud = torch.randint(cloud_slots, (traces, horizon), generator=g)
        self.trace = torch.randint(traces, (episodes,), generator=g)
        self.budget = torch.randint(horizon + 1, (episodes,), generator=g)
        self.keys = torch.rand(episodes, 5 * horizon, generator=g, dtype=torch.float64)

    def run(self) -> torch.Tensor:
        """Backward pass, then forward pass; returns the value of every episode."""
        torch.unique(self.keys, dim=0, return_inverse=True)  # the oracle groups episodes by trace
        num, steps, n_r = self.reward_robot.shape
        n_c = self.reward_cloud.shape[2]
        u = torch.arange(num)
        value = torch.zeros(num, n_r, n_c, 1, dtype=torch.float64)
        decisions = []
        for t in range(steps - 1, -1, -1):
            b_now = steps - t
            rr, rc = self.reward_robot[:, t], self.reward_cloud[:, t]
            qr, qc = self.query_robot[:, t], self.query_cloud[:, t]
            keep = torch.arange(b_now + 1).clamp(max=value.shape[3] - 1)
            none = value[..., keep] + torch.maximum(rr[:, :, None], rc[:, None, :])[..., None]
            v_rq = value[u, qr][:, :, keep] + rr[u, qr][:, None, None]
            v_cq = value[u, :, qc][:, :, : b_now]
            v_cq = torch.cat([torch.full((num, n_r, 1), float("-inf"), dtype=torch.float64), v_cq], dim=2)
            v_cq = v_cq + rc[u, qc][:, None, None]
            best = torch.maximum(none, v_rq[:, None])
            torch.maximum(best, v_cq[:, :, None], out=best)
            group = (none < best).to(torch.int8) * ((v_rq[:, None] < best).to(torch.int8) + 1)
            decisions.append(group)
            value = best
        decisions.reverse()
        r = torch.zeros_like(self.trace)
        c = torch.zeros_like(self.trace)
        b = self.budget.clone()
        for t in range(steps):
            group = decisions[t]
            n_b = group.shape[3]
            cell = ((self.trace * n_r + r) * n_c + c) * n_b + b.clamp(max=n_b - 1)
            g = group.reshape(-1)[cell].to(torch.int64)
            r = torch.where(g == 1, self.query_robot[self.trace, t], r)
            c = torch.where(g == 2, self.query_cloud[self.trace, t], c)
            b = b - (g == 2).to(torch.int64)
        return value[self.trace, 0, 0, self.budget.clamp(max=value.shape[3] - 1)]


def startup_command() -> list[str]:
    """A fresh interpreter that imports the libraries every ``offbench`` command loads.

    The CLI benchmark's fixed cost is a new Python process importing torch, TorchRL, tensordict,
    scikit-learn, pandas and pyarrow; this command pays exactly that and nothing of offbench, so
    the CLI's time divided by it counts offbench's own work (and its own imports) in units of an
    unavoidable start-up on this machine.
    """
    return [sys.executable, "-c", "import torch, torchrl, tensordict, sklearn, pandas, pyarrow"]


def run_startup_reference() -> None:
    """Run :func:`startup_command` once (raises if it fails)."""
    subprocess.run(startup_command(), check=True, stdout=subprocess.DEVNULL)
