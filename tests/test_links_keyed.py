"""Keyed randomness: bit-exact SplitMix64, draws that depend only on (key, stream, index)."""

from __future__ import annotations

import math

import torch
from scipy import stats

from offbench.envs.links.keyed import (
    keyed_bits,
    keyed_normal,
    keyed_uniform,
    splitmix64,
    splitmix64_reference,
    stream_id,
)


def test_splitmix64_matches_the_unsigned_algorithm_bit_for_bit():
    values = [0, 1, -1, 2**63 - 1, -(2**63), 123456789, -987654321] + list(range(-50, 50, 7))
    gen = torch.Generator().manual_seed(0)
    values += torch.randint(-(2**63), 2**63 - 1, (200,), generator=gen, dtype=torch.int64).tolist()
    got = splitmix64(torch.tensor(values, dtype=torch.int64)).tolist()
    for value, mixed in zip(values, got):
        assert mixed & (2**64 - 1) == splitmix64_reference(value), value


def test_splitmix64_known_value():
    # SplitMix64 seeded with 0 first returns 0xE220A8397B1DCDAF (the published test vector).
    assert splitmix64_reference(0x9E3779B97F4A7C15) == 0xE220A8397B1DCDAF


def test_stream_ids_are_fixed_numbers():
    # Changing a stream id changes every link's numbers (and so every benchmark episode).
    assert stream_id("a") != stream_id("b")
    assert stream_id("loss.gilbert-elliott.state") == 2921575032945588146


def test_draws_depend_only_on_key_stream_and_index():
    keys = torch.tensor([5, -3, 2**40, 0, 7], dtype=torch.int64)
    index = torch.arange(30, dtype=torch.int64)
    full = keyed_bits(keys, 11, index)
    assert full.shape == (5, 30)
    # One episode alone, in another batch order, or with a longer horizon: the same numbers.
    assert torch.equal(keyed_bits(keys[2:3], 11, index), full[2:3])
    assert torch.equal(keyed_bits(keys.flip(0), 11, index), full.flip(0))
    assert torch.equal(keyed_bits(keys, 11, torch.arange(60))[:, :30], full)
    assert torch.equal(keyed_bits(keys, 11, index[7:9]), full[:, 7:9])
    assert not torch.equal(keyed_bits(keys, 12, index), full)


def test_uniforms_are_uniform_and_streams_uncorrelated():
    keys = torch.arange(400, dtype=torch.int64)
    index = torch.arange(500, dtype=torch.int64)
    u = keyed_uniform(keys, stream_id("test.a"), index).flatten()
    v = keyed_uniform(keys, stream_id("test.b"), index).flatten()
    assert float(u.min()) >= 0.0 and float(u.max()) < 1.0
    assert stats.kstest(u.numpy(), "uniform").pvalue > 1e-3
    assert abs(float(torch.corrcoef(torch.stack([u, v]))[0, 1])) < 0.01
    # Neighbouring keys and indices are not correlated either.
    w = keyed_uniform(keys + 1, stream_id("test.a"), index).flatten()
    assert abs(float(torch.corrcoef(torch.stack([u, w]))[0, 1])) < 0.01


def test_normals_are_standard_normal():
    z = keyed_normal(torch.arange(300, dtype=torch.int64), stream_id("test.normal"), torch.arange(400)).flatten()
    assert torch.isfinite(z).all()
    assert abs(float(z.mean())) < 0.01
    assert abs(float(z.std()) - 1.0) < 0.01
    assert stats.kstest(z.numpy(), "norm").pvalue > 1e-3
    assert math.isclose(float((z.abs() > 1.96).double().mean()), 0.05, abs_tol=0.003)
