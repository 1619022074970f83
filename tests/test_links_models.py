"""Link models against their formulas: Gilbert-Elliott rates, Markov bandwidth, max-min shares."""

from __future__ import annotations

import math

import pytest
import torch

from offbench.envs.links import (
    ConstantCapacity,
    CrossTraffic,
    GilbertElliott,
    MarkovCapacity,
    make_link,
    max_min_level,
    max_min_shares,
)
from offbench.envs.links.interface import LOST

KEYS = torch.arange(2000, dtype=torch.int64) * 3 + 11


def _markov_mean_tolerance(share: float, lam: float, n: int, sigmas: float = 5.0) -> float:
    """``sigmas`` standard errors of the mean of a two-state chain's indicator over n samples.

    A chain with second eigenvalue ``lam`` inflates the variance of a sample mean by
    ``(1 + lam) / (1 - lam)``.
    """
    return sigmas * math.sqrt(share * (1 - share) * (1 + lam) / (1 - lam) / n)


@pytest.mark.parametrize(
    "p, r, loss_good, loss_bad",
    [(0.01, 0.4, 0.0, 1.0), (0.05, 0.3, 0.02, 0.6), (0.2, 0.5, 0.1, 0.9)],
)
def test_gilbert_elliott_rates_match_the_formulas(p, r, loss_good, loss_bad):
    model = GilbertElliott(p=p, r=r, loss_good=loss_good, loss_bad=loss_bad)
    steps = 400
    lost, bad = model.lost(KEYS, steps)
    n = bad.numel()
    pi_b = p / (p + r)
    assert model.stationary_bad == pytest.approx(pi_b)
    k, h = 1 - loss_good, 1 - loss_bad  # Hasslinger and Hohlfeld's notation
    assert model.mean_loss == pytest.approx((1 - k) * (1 - pi_b) + (1 - h) * pi_b)
    lam = 1 - p - r
    assert abs(float(bad.double().mean()) - pi_b) < _markov_mean_tolerance(pi_b, lam, n)
    # The stationary start: step 0 is bad with probability pi_B too.
    assert abs(float(bad[:, 0].double().mean()) - pi_b) < 5 * math.sqrt(pi_b * (1 - pi_b) / len(KEYS))
    # Loss: a mixture of the chain and independent draws; its variance is at most the chain's
    # share variance (inflated) plus the Bernoulli draws'.
    loss = model.mean_loss
    tol = _markov_mean_tolerance(pi_b, lam, n) * (loss_bad - loss_good) + 5 * math.sqrt(loss * (1 - loss) / n)
    assert abs(float(lost.double().mean()) - loss) < tol
    # Transition frequencies and the mean bad burst 1 / r.
    prev, nxt = bad[:, :-1], bad[:, 1:]
    assert float((nxt & ~prev).sum() / (~prev).sum()) == pytest.approx(p, rel=0.05, abs=0.002)
    assert float((~nxt & prev).sum() / prev.sum()) == pytest.approx(r, rel=0.05)
    starts = (bad[:, 1:] & ~bad[:, :-1]).sum()
    ends = (~bad[:, 1:] & bad[:, :-1]).sum()
    bursts = (starts + ends) / 2
    assert float(bad[:, 1:].sum() / bursts) == pytest.approx(model.mean_bad_burst_steps, rel=0.06)
    # Losses in the bad state at loss_bad, in the good state at loss_good.
    assert float(lost[bad].double().mean()) == pytest.approx(loss_bad, abs=0.02)
    assert float(lost[~bad].double().mean()) == pytest.approx(loss_good, abs=0.01)


def test_a_plan_loses_what_the_overlay_loses():
    spec = {"name": "markov", "loss": {"name": "gilbert-elliott", "p": 0.05, "r": 0.3, "loss_good": 0.01, "loss_bad": 0.7}}
    link = make_link(spec)
    keys = KEYS[:500]
    plan = link.plan(keys, torch.full((500, 200), 100_000.0, dtype=torch.float64))
    lost, _ = link.loss.lost(keys, 200)
    assert torch.equal(plan.arrival == LOST, lost)
    assert abs(float(lost.double().mean()) - link.loss.mean_loss) < 0.01
    assert link.describe()["loss"]["mean_loss"] == pytest.approx(0.01 * (1 - 1 / 7) + 0.7 / 7)


@pytest.mark.parametrize("jump", ["uniform", "neighbour"])
def test_markov_capacity_matches_its_chain(jump):
    model = MarkovCapacity(levels=(2.0, 5.0, 10.0, 20.0, 40.0), stay=0.9, sigma=0.15, jump=jump)
    steps = 300
    index = model.level_indices(KEYS, steps)
    n = index.numel()
    # Per step, the level stays with probability `stay` (every jump changes it).
    same = (index[:, 1:] == index[:, :-1]).double().mean()
    assert float(same) == pytest.approx(0.9, abs=0.005)
    if jump == "neighbour":
        assert int((index[:, 1:] - index[:, :-1]).abs().max()) == 1
    law = torch.tensor(model.stationary_law(), dtype=torch.float64)
    occupancy = torch.bincount(index.flatten(), minlength=5).double() / n
    assert torch.allclose(occupancy, law, atol=0.02)
    assert torch.allclose(torch.bincount(index[:, 0], minlength=5).double() / len(KEYS), law, atol=0.04)
    # Mean-one lognormal noise around the level.
    rates = model.rates_mbps(KEYS, steps, 0.1)
    levels = torch.tensor(model.levels, dtype=torch.float64)[index]
    factor = rates / levels
    assert float(factor.mean()) == pytest.approx(1.0, abs=0.003)
    assert float(torch.log(factor).std()) == pytest.approx(0.15, rel=0.01)
    assert float(rates.mean()) == pytest.approx(model.mean_mbps(), rel=0.05)


def test_markov_without_noise_stays_on_its_levels_and_constant_is_constant():
    model = MarkovCapacity(levels=(3.0, 7.0), stay=0.5, sigma=0.0)
    rates = model.rates_mbps(KEYS[:50], 100, 0.1)
    assert set(rates.unique().tolist()) == {3.0, 7.0}
    constant = ConstantCapacity(12.5).rates_mbps(KEYS[:3], 9, 0.1)
    assert torch.equal(constant, torch.full((3, 9), 12.5, dtype=torch.float64))
    one_level = MarkovCapacity(levels=(6.0,), sigma=0.0).rates_mbps(KEYS[:3], 9, 0.1)
    assert torch.equal(one_level, torch.full((3, 9), 6.0, dtype=torch.float64))


def _water_level_by_bisection(capacity: float, demands: list[float]) -> float:
    if sum(demands) <= capacity:
        return math.inf
    low, high = 0.0, capacity
    for _ in range(200):
        mid = (low + high) / 2
        if sum(min(d, mid) for d in demands) < capacity:
            low = mid
        else:
            high = mid
    return (low + high) / 2


def test_max_min_level_solves_the_water_filling_equation():
    gen = torch.Generator().manual_seed(3)
    capacity = torch.rand(300, generator=gen, dtype=torch.float64) * 50
    demands = torch.rand(300, 5, generator=gen, dtype=torch.float64) * 20
    demands[::3, 0] = math.inf  # some flows are greedy
    demands[::7] = math.inf  # and sometimes all of them
    level = max_min_level(capacity, demands)
    shares = max_min_shares(capacity, demands)
    for i in range(300):
        expected = _water_level_by_bisection(float(capacity[i]), demands[i].tolist())
        if math.isinf(expected):
            assert math.isinf(float(level[i]))
        else:
            assert float(level[i]) == pytest.approx(expected, rel=1e-9, abs=1e-9)
    total = torch.minimum(capacity, demands.sum(dim=1))
    assert torch.allclose(shares.sum(dim=1), total)


def test_equal_greedy_demands_get_an_equal_share():
    capacity = torch.tensor([10.0, 7.0, 0.0], dtype=torch.float64)
    for n in (1, 2, 4, 9):
        shares = max_min_shares(capacity, torch.full((3, n), math.inf, dtype=torch.float64))
        assert torch.allclose(shares, (capacity / n)[:, None].expand(3, n))


def test_shared_link_share_is_max_min():
    steps = 200
    keys = KEYS[:400]
    always = make_link({"name": "shared", "robots": 4, "active": 1.0, "uplink": {"name": "constant", "mbps": 12.0}})
    assert torch.allclose(always.available_mbps(keys, steps)["share_mbps"], torch.tensor(3.0, dtype=torch.float64))
    never = make_link({"name": "shared", "robots": 4, "active": 0.0, "uplink": {"name": "constant", "mbps": 12.0}})
    assert torch.allclose(never.available_mbps(keys, steps)["share_mbps"], torch.tensor(12.0, dtype=torch.float64))
    # Independent steps (burst 1 / (1 - q)): the mean share is E[C / (1 + K)], K ~ Binomial(N - 1, q).
    q = 0.3
    uplink = {"name": "constant", "mbps": 12.0}
    iid = make_link({"name": "shared", "robots": 5, "active": q, "burst_steps": 1 / (1 - q), "uplink": uplink})
    rates = iid.available_mbps(keys, steps)
    expected = iid.sharing.mean_share_greedy(12.0)
    assert float(rates["share_mbps"].mean()) == pytest.approx(expected, rel=0.01)
    assert torch.allclose(rates["share_mbps"], 12.0 / (1 + rates["active_others"]).double())
    # Finite demands d: the robot gets max(C / (n + 1), C - n d) with n others streaming.
    capped = make_link({"name": "shared", "robots": 6, "demand_mbps": 1.5, "uplink": {"name": "markov"}})
    rates = capped.available_mbps(keys, steps)
    c, n = rates["capacity_mbps"], rates["active_others"].double()
    assert torch.allclose(rates["share_mbps"], torch.maximum(c / (n + 1), c - n * 1.5))


@pytest.mark.parametrize("active, burst", [(0.5, 10.0), (0.2, 4.0), (0.8, 5.0)])
def test_cross_traffic_on_off_statistics(active, burst):
    traffic = CrossTraffic(robots=4, active=active, burst_steps=burst)
    on = traffic.active_sources(KEYS[:1000], 300)
    assert on.shape == (1000, 300, 3)
    assert float(on.double().mean()) == pytest.approx(active, abs=0.01)
    spells = (on[:, 1:] & ~on[:, :-1]).sum()
    assert float(on[:, 1:].sum() / spells) == pytest.approx(burst, rel=0.05)
    # The sources are independent of each other: their correlation is within five standard errors
    # of zero (two independent chains with eigenvalue lam: var r = (1 + lam^2) / (1 - lam^2) / n).
    a, b = on[..., 0].double().flatten(), on[..., 1].double().flatten()
    lam = 1 - traffic.p_on - traffic.p_off
    assert abs(float(torch.corrcoef(torch.stack([a, b]))[0, 1])) < 5 * math.sqrt((1 + lam**2) / (1 - lam**2) / a.numel())


def test_cross_traffic_refuses_impossible_spells():
    with pytest.raises(ValueError, match="burst_steps"):
        CrossTraffic(robots=3, active=0.9, burst_steps=2.0)
    assert CrossTraffic(robots=3, active=0.9, burst_steps=9.0).p_on == pytest.approx(1.0)
