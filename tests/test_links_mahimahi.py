"""Mahimahi traces: file round trip, capacity round trip, looping and offsets, format errors."""

from __future__ import annotations

import pytest
import torch

from offbench.envs.links import MarkovCapacity, TraceCapacity, make_link, write_example_traces
from offbench.envs.links.mahimahi import (
    EXAMPLE_TRACES,
    MAHIMAHI_PACKET_BYTES,
    TraceFormatError,
    capacity_trace,
    read_mahimahi,
    timestamps_from_rates,
    write_mahimahi,
)


def test_file_round_trip(tmp_path):
    times = torch.tensor([0, 1, 1, 1, 5, 9, 9, 20, 33], dtype=torch.int64)
    path = write_mahimahi(tmp_path / "t.mahi", times)
    assert path.read_text().splitlines() == [str(v) for v in times.tolist()]
    assert torch.equal(read_mahimahi(path), times)


def _packets_per_window(times: list[int], start: int, stop: int, period: int) -> int:
    """Opportunities with looped time in [start, stop) ms, counted one by one."""
    count = 0
    loop = 0
    while loop * period < stop:
        count += sum(1 for v in times if start <= (v % period) + loop * period < stop)
        loop += 1
    return count


def test_rates_survive_the_trip_through_a_trace():
    model = MarkovCapacity(levels=(1.0, 6.0, 25.0), stay=0.9, sigma=0.3)
    rates = model.rates_mbps(torch.tensor([2]), 120, 0.1)[0]
    times = timestamps_from_rates(rates, 0.1)
    assert bool((times[1:] >= times[:-1]).all()) and int(times[0]) >= 1
    per_step_bytes = rates * 1e6 / 8 * 0.1
    counts = torch.bincount(torch.div(times - 1, 100, rounding_mode="floor"), minlength=120)[:120]
    # Each step's packets carry its bytes, to within a packet at either boundary.
    assert float((counts * MAHIMAHI_PACKET_BYTES - per_step_bytes).abs().max()) <= 2 * MAHIMAHI_PACKET_BYTES
    carried = torch.cumsum(per_step_bytes, 0)
    assert abs(times.numel() * MAHIMAHI_PACKET_BYTES - float(carried[-1])) < MAHIMAHI_PACKET_BYTES


def test_trace_capacity_replays_the_looped_file_from_a_keyed_offset(tmp_path):
    times = [3, 3, 10, 40, 41, 41, 41, 77, 150, 151, 230]  # period 230 ms, phase 0 = the last line
    path = write_mahimahi(tmp_path / "small.mahi", times)
    model = TraceCapacity(path)
    assert model.period_ms == 230 and model.opportunities == 11
    keys = torch.arange(25, dtype=torch.int64)
    offsets = model.offsets_ms(keys)
    assert bool(((offsets >= 0) & (offsets < 230)).all()) and offsets.unique().numel() > 10
    rates = model.rates_mbps(keys, 12, 0.1)
    for e in range(25):
        for s in range(12):
            start = int(offsets[e]) + 100 * s
            packets = _packets_per_window(times, start, start + 100, 230)
            assert float(rates[e, s]) == pytest.approx(packets * 1500 * 8 / 1e6 / 0.1), (e, s)
    # Over whole loops the replayed capacity is the trace's mean rate.
    long = model.rates_mbps(keys, 230, 0.1)  # 23 s = 100 periods
    assert float(long.mean()) == pytest.approx(model.mean_mbps(), rel=1e-9)


def test_trace_link_from_a_markov_trace(tmp_path):
    model = MarkovCapacity(levels=(4.0, 16.0))
    path = write_mahimahi(tmp_path / "m.mahi", capacity_trace(model, key=9, seconds=30.0))
    link = make_link({"name": "trace", "path": str(path), "scale": 2.0})
    rates = link.available_mbps(torch.arange(50), 300)["capacity_mbps"]
    source = model.rates_mbps(torch.tensor([9]), 300, 0.1)[0]
    assert float(rates.mean()) == pytest.approx(2.0 * float(source.mean()), rel=0.02)
    assert link.describe()["capacity"]["period_ms"] == int(read_mahimahi(path)[-1])


def test_example_traces_are_written_and_reproducible(tmp_path):
    written = write_example_traces(tmp_path / "a", seconds=10.0)
    again = write_example_traces(tmp_path / "b", seconds=10.0)
    assert [p.name for p in written] == list(EXAMPLE_TRACES)
    for one, two in zip(written, again):
        assert one.read_bytes() == two.read_bytes()
        times = read_mahimahi(one)
        assert 9_900 <= int(times[-1]) <= 10_000
        params = EXAMPLE_TRACES[one.name]
        mean = times.numel() * 1500 * 8 / 1e6 / 10.0
        assert min(params["levels"]) * 0.5 < mean < max(params["levels"]) * 1.5


@pytest.mark.parametrize(
    "text, message",
    [
        ("", "no delivery opportunities"),
        ("\n\n", "no delivery opportunities"),
        ("1\n2\nthree\n", "line 3"),
        ("1\n2.5\n", "line 2"),
        ("-4\n", "line 1"),
        ("5\n7\n6\n", "line 3: time 6 ms is before"),
        ("0\n0\n", "loop period"),
        # "²" passes str.isdigit() but not int(): named with its file and line, not int()'s words.
        ("0\n5\n\u00b2\n10\n", "line 3: expected a whole number of ms >= 0, got '\u00b2'"),
        ("0\n99999999999999999999999\n", r"line 2: time 99999999999999999999999 ms is beyond the largest, 1e\+12 ms"),
    ],
)
def test_format_errors_name_the_line(tmp_path, text, message):
    path = tmp_path / "bad.mahi"
    path.write_text(text)
    with pytest.raises(TraceFormatError, match=message) as info:
        read_mahimahi(path)
    assert "\n" not in str(info.value)


def test_missing_file_and_bad_writes():
    with pytest.raises(TraceFormatError, match="does not exist"):
        read_mahimahi("/nonexistent/uplink.mahi")
    with pytest.raises(TraceFormatError, match="non-decreasing"):
        write_mahimahi("/tmp/never-written.mahi", [3, 2])
    with pytest.raises(ValueError, match="less than one"):
        timestamps_from_rates(torch.zeros(5, dtype=torch.float64), 0.1)


def test_a_trace_with_a_huge_period_replays_without_a_table_per_millisecond(tmp_path):
    # Two opportunities 10**12 ms apart: counting them once took 8 bytes per millisecond (8 TB).
    path = write_mahimahi(tmp_path / "sparse.mahi", [0, 10**12])
    capacity = TraceCapacity(path)
    rates = capacity.rates_mbps(torch.arange(3, dtype=torch.int64), 20, 0.1)
    # At most one opportunity falls in the 2 s of an episode; a step that holds it carries 1,500 B.
    assert rates.shape == (3, 20) and set(rates.unique().tolist()) <= {0.0, 1500 * 8 / 1e6 / 0.1}
    assert capacity.period_ms == 10**12 and capacity.mean_mbps() > 0


@pytest.mark.parametrize("seconds, key, message", [
    (1e300, 0, r"seconds must be a number in \(0, 3600\]"),
    (float("nan"), 0, "seconds must be a number"),
    (60.0, 2**70, r"key must be an integer in \[0, 2\*\*63 - 1\]"),
    (60.0, -1, "key must be an integer"),
])
def test_example_traces_refuse_sizes_and_keys_out_of_range_before_writing(tmp_path, seconds, key, message):
    with pytest.raises(ValueError, match=message):
        write_example_traces(tmp_path / "out", seconds=seconds, key=key)
    assert not (tmp_path / "out").exists()
