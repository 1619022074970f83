"""Two-state chains without a loop over steps: the same states as the step-by-step definition."""

from __future__ import annotations

import pytest
import torch

from offbench.envs.links.chains import two_state_chain, two_state_chain_reference


@pytest.mark.parametrize(
    "p_up, p_down", [(0.01, 0.4), (0.3, 0.1), (0.5, 0.5), (1.0, 0.0), (0.0, 1.0), (0.9, 0.8), (0.2, 0.2)]
)
def test_matches_the_step_by_step_chain(p_up, p_down):
    gen = torch.Generator().manual_seed(7)
    u = torch.rand(300, 4, 90, generator=gen, dtype=torch.float64)
    start = torch.rand(300, 4, generator=gen) < 0.5
    got = two_state_chain(start, u, p_up, p_down)
    assert torch.equal(got, two_state_chain_reference(start, u, p_up, p_down))
    assert torch.equal(got[..., 0], start)


def test_empty_and_single_step():
    start = torch.tensor([True, False])
    assert two_state_chain(start, torch.zeros(2, 0, dtype=torch.float64), 0.1, 0.1).shape == (2, 0)
    assert torch.equal(two_state_chain(start, torch.rand(2, 1, dtype=torch.float64), 0.1, 0.1)[:, 0], start)
