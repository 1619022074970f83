"""Link plans: the invariants every model keeps, keyed reproducibility and the request timing."""

from __future__ import annotations

import hashlib
import math
import os
import subprocess
import sys

import pytest
import torch

from offbench.envs.links import MarkovCapacity, make_link
from offbench.envs.links.interface import LOST, InstantLink
from offbench.envs.links.keyed import keyed_uniform, stream_id
from offbench.envs.links.mahimahi import capacity_trace, write_mahimahi

E, T = 48, 40


@pytest.fixture(scope="module")
def trace_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("links") / "uplink.mahi"
    write_mahimahi(path, capacity_trace(MarkovCapacity(levels=(3.0, 12.0, 30.0)), key=4, seconds=20.0))
    return str(path)


SPECS = {
    "instant": "instant",
    "constant": {"name": "constant", "mbps": 8.0},
    "markov": "markov",
    "markov-neighbour": {"name": "markov", "jump": "neighbour", "sigma": 0.4},
    "markov-lossy": {"name": "markov", "loss": {"name": "gilbert-elliott", "p": 0.1, "r": 0.3, "loss_good": 0.05}},
    "constant-lossy": {"name": "constant", "mbps": 30.0, "timeout_steps": 2, "loss": "gilbert-elliott"},
    "trace": "TRACE",
    "shared": "shared",
    "shared-demand": {"name": "shared", "robots": 6, "demand_mbps": 2.0, "uplink": {"name": "markov", "levels": [5, 20]}},
    "wifi": "wifi",
    "cellular": "cellular",
}


def _spec(name, trace_path):
    spec = SPECS[name]
    if spec == "TRACE":
        return {"name": "trace", "path": trace_path, "loss": {"name": "gilbert-elliott", "p": 0.05}}
    return spec


def _payload(keys, steps):
    # Scan-sized payloads that vary per step, with some empty requests.
    u = keyed_uniform(keys, stream_id("test.payload"), torch.arange(steps))
    payload = 50_000.0 + 600_000.0 * u
    return torch.where(u < 0.05, 0.0, payload)


@pytest.mark.parametrize("name", list(SPECS))
def test_plan_invariants(name, trace_path):
    link = make_link(_spec(name, trace_path))
    keys = torch.arange(E, dtype=torch.int64) * 7919 - 100
    payload = _payload(keys, T)
    plan = link.plan(keys, payload)
    t = torch.arange(T).expand(E, T)
    lost = plan.arrival == LOST
    assert plan.arrival.dtype == torch.int64 and plan.free_at.dtype == torch.int64
    assert plan.arrival.shape == plan.free_at.shape == (E, T)
    assert bool(((plan.arrival >= t) | lost).all()), "an answer arrives before it is asked for"
    assert bool((plan.free_at >= t + 1).all()), "the link frees before the next step"
    assert bool((plan.free_at[~lost] >= plan.arrival[~lost]).all()), "a second request while one is in flight"
    if not isinstance(link, InstantLink):
        assert bool((plan.free_at[lost] >= t[lost] + link.timeout_steps).all()), "a lost request frees before its timeout"
        assert torch.equal(plan.extras["lost"], lost)
        for value in plan.extras.values():
            assert value.shape == (E, T)
        # Empty requests still take the cloud's compute and downlink time.
        empty = (payload == 0) & ~lost
        latency = math.ceil((link.compute_seconds + link.downlink_seconds) / link.step_seconds - 1e-9)
        assert torch.equal(plan.arrival[empty], t[empty] + latency)
    # Most requests of every model arrive within the episode (the models are not degenerate).
    assert float(((plan.arrival >= 0) & (plan.arrival < T)).double().mean()) > 0.5


@pytest.mark.parametrize("name", list(SPECS))
def test_same_key_same_plan_whatever_the_batch(name, trace_path):
    link = make_link(_spec(name, trace_path))
    keys = torch.tensor([3, 99, -4, 2**33, 17, 5], dtype=torch.int64)
    payload = _payload(keys, T)
    full = link.plan(keys, payload)
    again = make_link(_spec(name, trace_path)).plan(keys.clone(), payload.clone())
    assert torch.equal(full.arrival, again.arrival) and torch.equal(full.free_at, again.free_at)
    # Episode e's link does not depend on which other episodes share the batch, nor on their order.
    pick = torch.tensor([4, 1])
    part = link.plan(keys[pick], payload[pick])
    assert torch.equal(part.arrival, full.arrival[pick]) and torch.equal(part.free_at, full.free_at[pick])
    alone = link.plan(keys[2:3], payload[2:3])
    assert torch.equal(alone.arrival, full.arrival[2:3])
    # Different keys give different links (the instant link has no randomness).
    if name not in ("instant", "constant"):
        other = link.plan(keys + 1000, payload)
        assert not torch.equal(other.arrival, full.arrival)


@pytest.mark.parametrize("name", ["markov", "trace", "shared", "cellular"])
def test_a_longer_episode_extends_a_shorter_one(name, trace_path):
    link = make_link(_spec(name, trace_path))
    keys = torch.arange(20, dtype=torch.int64)
    long_payload = _payload(keys, 2 * T)
    short, long = link.plan(keys, long_payload[:, :T]), link.plan(keys, long_payload)
    # Arrivals are exact steps, also after the episode, so the plans agree everywhere.
    assert bool((short.arrival >= T).any()), "no answer arrives after the short episode"
    assert torch.equal(short.arrival, long.arrival[:, :T])
    assert torch.equal(short.free_at, long.free_at[:, :T])


def test_constant_link_matches_the_closed_form():
    link = make_link({"name": "constant", "mbps": 16.0, "overhead": 1.2, "compute_seconds": 0.03, "downlink_seconds": 0.02})
    keys = torch.arange(4, dtype=torch.int64)
    payload = torch.tensor([[426_000.0, 100_000.0, 1_000.0, 2_000_000.0, 123_456.0]] * 4, dtype=torch.float64)
    plan = link.plan(keys, payload)
    bytes_per_second = 16e6 / 8
    for t, size in enumerate(payload[0].tolist()):
        ready = t * 0.1 + size * 1.2 / bytes_per_second + 0.05
        assert int(plan.arrival[0, t]) == math.ceil(ready / 0.1 - 1e-9)
        assert int(plan.free_at[0, t]) == max(math.ceil(ready / 0.1 - 1e-9), t + 1)
    assert torch.allclose(plan.extras["upload_seconds"][0], payload[0] * 1.2 / bytes_per_second)


def test_upload_integrates_the_varying_capacity():
    # A plain step-by-step reference: carry the share of each step until the wire bytes are sent.
    link = make_link({"name": "shared", "uplink": {"name": "markov", "sigma": 0.5}, "compute_seconds": 0.015})
    keys = torch.arange(6, dtype=torch.int64) + 40
    payload = _payload(keys, T)
    plan = link.plan(keys, payload)
    share = link.available_mbps(keys, 8 * T)["share_mbps"]
    for e in range(6):
        for t in range(0, T, 3):
            left = float(payload[e, t]) * link.overhead
            s, end = t, float(t)
            while left > 0:
                per_step = float(share[e, s]) * 1e6 / 8 * 0.1
                if per_step >= left:
                    end = s + left / per_step
                    left = 0.0
                else:
                    left -= per_step
                    s += 1
            assert int(plan.arrival[e, t]) == math.ceil(end + (0.015 + 0.01) / 0.1 - 1e-9), (e, t)


def test_timeout_and_upload_bound_a_lost_request():
    # Everything is lost; the link frees after the timeout, or when the upload has left the robot.
    spec = {"name": "constant", "mbps": 4.0, "timeout_steps": 4, "loss": {"name": "gilbert-elliott", "loss_good": 1.0}}
    link = make_link(spec)
    payload = torch.tensor([[10_000.0, 1_000_000.0, 0.0]])
    plan = link.plan(torch.tensor([1]), payload)
    assert plan.arrival.tolist() == [[LOST, LOST, LOST]]
    upload_steps = 1_000_000 * 1.23 / (4e6 / 8) / 0.1  # 24.6 steps
    assert plan.free_at.tolist() == [[4, 1 + math.ceil(upload_steps), 6]]


def test_bad_plan_inputs_are_refused():
    link = make_link("markov")
    with pytest.raises(ValueError, match="payload_bytes"):
        link.plan(torch.arange(2), torch.tensor([[1.0, -1.0], [0.0, 0.0]]))
    with pytest.raises(ValueError, match=r"\[E, T\]"):
        link.plan(torch.arange(3), torch.zeros(2, 5))


_DIGEST_SCRIPT = """
import hashlib, torch
from offbench.envs.links import make_link
keys = torch.arange(30, dtype=torch.int64) * 31 + 5
payload = torch.full((30, 50), 426000.0)
out = hashlib.sha256()
for spec in ("wifi", "cellular", {"name": "markov", "jump": "neighbour"}):
    plan = make_link(spec).plan(keys, payload)
    out.update(plan.arrival.numpy().tobytes()); out.update(plan.free_at.numpy().tobytes())
print(out.hexdigest())
"""


@pytest.mark.slow
@pytest.mark.subprocess
def test_same_plan_in_any_process():
    # Another interpreter with another hash seed than this one (whose seed is random or fixed by
    # the caller) computes the same plans.
    hash_seed = "12345" if os.environ.get("PYTHONHASHSEED") != "12345" else "54321"
    env = {**os.environ, "PYTHONHASHSEED": hash_seed}
    run = subprocess.run([sys.executable, "-c", _DIGEST_SCRIPT], env=env, capture_output=True, text=True, check=True)
    keys = torch.arange(30, dtype=torch.int64) * 31 + 5
    payload = torch.full((30, 50), 426000.0)
    here = hashlib.sha256()
    for spec in ("wifi", "cellular", {"name": "markov", "jump": "neighbour"}):
        plan = make_link(spec).plan(keys, payload)
        here.update(plan.arrival.numpy().tobytes())
        here.update(plan.free_at.numpy().tobytes())
    assert run.stdout.strip() == here.hexdigest()


def test_an_empty_episode_has_an_empty_plan():
    plan = make_link("cellular").plan(torch.arange(3), torch.zeros(3, 0, dtype=torch.float64))
    assert plan.arrival.shape == plan.free_at.shape == (3, 0)
