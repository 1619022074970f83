"""The stream policy's figures from a plan, and the presets' calibration to the paper's measurement."""

from __future__ import annotations

import pytest
import torch

from offbench.envs.links import (
    make_link,
    mathis_throughput_mbps,
    stream_figures,
    stream_figures_from_plan,
    stream_sends,
)
from offbench.envs.links.interface import LOST, InstantLink


def test_stream_over_a_constant_link_by_hand():
    # 426,000 B x 1.2 at 20 Mbit/s: 0.2045 s upload, no latency, so the answer is in the cache
    # 3 steps after the send and the link is busy until then: sends at 0, 3, ..., 27.
    link = make_link({"name": "constant", "mbps": 20.0, "overhead": 1.2, "compute_seconds": 0.0, "downlink_seconds": 0.0})
    figures = stream_figures(link, torch.arange(3), torch.full((30,), 426_000.0))
    sends = stream_sends(link.plan(torch.arange(3), torch.full((3, 30), 426_000.0, dtype=torch.float64)))
    assert sends[0].nonzero().flatten().tolist() == list(range(0, 30, 3))
    # The answer to the send at 27 arrives at step 30, after the episode: 9 of 10 received in 3 s.
    assert torch.allclose(figures.hz, torch.tensor(3.0, dtype=torch.float64))
    assert torch.allclose(figures.sent_hz, torch.tensor(10 / 3, dtype=torch.float64))
    assert torch.allclose(figures.goodput_mbps, torch.tensor(9 * 426_000 * 8 / 3.0 / 1e6, dtype=torch.float64))
    assert torch.allclose(figures.wire_mbps, figures.goodput_mbps * 1.2)
    assert torch.allclose(figures.delay_steps, torch.tensor(3.0, dtype=torch.float64))
    assert float(figures.lost_share.max()) == 0.0


def test_stream_over_the_instant_link_answers_every_step():
    figures = stream_figures(InstantLink(0.1), torch.arange(2), torch.full((50,), 1000.0))
    assert torch.allclose(figures.hz, torch.tensor(10.0, dtype=torch.float64))
    assert torch.allclose(figures.goodput_mbps, torch.tensor(1000 * 8 * 10 / 1e6, dtype=torch.float64))


def test_stream_figures_match_a_plain_walk_of_each_episode():
    link = make_link("cellular")
    keys = torch.arange(12, dtype=torch.int64) + 500
    payload = torch.linspace(20_000, 300_000, 90, dtype=torch.float64).expand(12, 90).contiguous()
    plan = link.plan(keys, payload)
    figures = stream_figures_from_plan(plan, payload, 0.1, link.overhead)
    for e in range(12):
        t, received, lost, sent, bits = 0, 0, 0, 0, 0.0
        while t < 90:
            sent += 1
            arrival = int(plan.arrival[e, t])
            if arrival == LOST:
                lost += 1
            elif arrival <= 89:
                received += 1
                bits += float(payload[e, t]) * 8
            t = int(plan.free_at[e, t])
        assert float(figures.hz[e]) == pytest.approx(received / 9.0)
        assert float(figures.sent_hz[e]) == pytest.approx(sent / 9.0)
        assert float(figures.lost_share[e]) == pytest.approx(lost / sent)
        assert float(figures.goodput_mbps[e]) == pytest.approx(bits / 9.0 / 1e6)


def test_wifi_preset_reproduces_the_paper_lidar_measurement():
    # Streaming 426 KB scans at 10 Hz over WiFi: the paper received 16.4 Mbit/s at 3.92 Hz.
    figures = stream_figures(make_link("wifi"), torch.arange(200, dtype=torch.int64), torch.full((600,), 426_000.0))
    summary = figures.summary()
    assert summary["wire_mbps"] == pytest.approx(16.4, abs=1.0)
    assert summary["hz"] == pytest.approx(3.9, abs=0.3)
    assert summary["lost_share"] == 0.0


def test_cellular_preset_is_congested_and_lossy():
    link = make_link("cellular")
    figures = stream_figures(link, torch.arange(200, dtype=torch.int64), torch.full((600,), 426_000.0)).summary()
    assert figures["hz"] < 1.0 and figures["wire_mbps"] < 4.0
    assert figures["lost_share"] == pytest.approx(link.loss.mean_loss, abs=0.01)


def test_mathis_bound():
    # 1460-byte segments, 100 ms RTT, 1% loss: 1460 * 8 / 0.1 * 1.22 / 0.1 = 1.425 Mbit/s.
    assert mathis_throughput_mbps(1460, 0.1, 0.01) == pytest.approx(1.42496)
    with pytest.raises(ValueError, match="loss_rate"):
        mathis_throughput_mbps(1460, 0.1, 0.0)
