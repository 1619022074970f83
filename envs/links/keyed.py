"""Counter-based keyed randomness: a number for every (episode key, stream, index), in torch.

A link's randomness must be a pure function of the episode's key: the same key gives the same
capacity, losses and cross-traffic in any process, whatever other episodes share the batch and
however long the horizon is. A stateful generator cannot promise that (its draws depend on the
batch size and on the order of calls), so every draw here is a hash: SplitMix64 (Steele, Lea and
Flood, "Fast splittable pseudorandom number generators", OOPSLA 2014) of the key, a stream id and
an index, computed with int64 torch ops (multiplication wraps modulo 2**64, and right shifts are
made logical with a mask).

Streams separate the independent random quantities of a model (capacity jumps, noise, losses, the
other robots' traffic): :func:`stream_id` turns a stable name into a 64-bit id, so adding a stream
never shifts the numbers of another.
"""

from __future__ import annotations

import math
import zlib

import torch

__all__ = [
    "GOLDEN_GAMMA",
    "splitmix64",
    "splitmix64_reference",
    "stream_id",
    "keyed_bits",
    "keyed_uniform",
    "keyed_normal",
]

_MASK64 = (1 << 64) - 1


def _signed(value: int) -> int:
    """An unsigned 64-bit constant as the int64 with the same bits."""
    value &= _MASK64
    return value - (1 << 64) if value >= 1 << 63 else value


#: SplitMix64's increment (the odd integer closest to 2**64 / golden ratio), as an int64.
GOLDEN_GAMMA = _signed(0x9E3779B97F4A7C15)
_MIX1 = _signed(0xBF58476D1CE4E5B9)
_MIX2 = _signed(0x94D049BB133111EB)
_UNIT = 2.0**-53


def _shift_right(z: torch.Tensor, bits: int) -> torch.Tensor:
    # torch's >> on int64 is arithmetic (it copies the sign bit); the hash needs a logical shift.
    return (z >> bits) & ((1 << (64 - bits)) - 1)


def splitmix64(z: torch.Tensor) -> torch.Tensor:
    """SplitMix64's finaliser of int64 values (bit-for-bit the unsigned 64-bit algorithm).

    Args:
        z: int64 tensor (any shape); it is not modified.

    Returns:
        The mixed values, int64, same shape.
    """
    return _mix_(z ^ _shift_right(z, 30))


def _mix_(z: torch.Tensor) -> torch.Tensor:
    # The rest of the finaliser, in place on a fresh tensor: a link's plan hashes every step of
    # every episode, and fewer temporaries make that about 2.5x faster.
    z.mul_(_MIX1)
    z.bitwise_xor_((z >> 27).bitwise_and_((1 << 37) - 1))
    z.mul_(_MIX2)
    return z.bitwise_xor_((z >> 31).bitwise_and_((1 << 33) - 1))


def splitmix64_reference(value: int) -> int:
    """The same finaliser in plain Python integers (unsigned), to check :func:`splitmix64`."""
    z = value & _MASK64
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _MASK64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _MASK64
    return z ^ (z >> 31)


def stream_id(name: str) -> int:
    """A stable 64-bit id (as int64) for a named random stream, the same in every process.

    Python's ``hash`` of a string changes with ``PYTHONHASHSEED``; CRC-32 does not.
    """
    return _signed(splitmix64_reference(zlib.crc32(name.encode("utf-8"))))


def keyed_bits(keys: torch.Tensor, stream: int, index: torch.Tensor) -> torch.Tensor:
    """64 random bits for every (key, index) of one stream.

    The draw for ``(keys[e], stream, index[j])`` is element ``n = index[j]`` of the SplitMix64
    sequence seeded with ``mix(mix(key) ^ stream)``: it depends on nothing else.

    Args:
        keys: ``[E]`` int64 episode keys.
        stream: a stream id (:func:`stream_id`).
        index: int64 counters of any shape ``S`` (usually time steps).

    Returns:
        ``[E, *S]`` int64 random bits.
    """
    keys = torch.as_tensor(keys, dtype=torch.int64)
    index = torch.as_tensor(index, dtype=torch.int64)
    seed = splitmix64(splitmix64(keys) ^ _signed(stream))
    seed = seed.reshape(seed.shape + (1,) * index.ndim)
    z = seed + (index + 1) * GOLDEN_GAMMA
    return _mix_(z.bitwise_xor_((z >> 30).bitwise_and_((1 << 34) - 1)))


def keyed_uniform(keys: torch.Tensor, stream: int, index: torch.Tensor) -> torch.Tensor:
    """Uniform float64 draws in [0, 1) for every (key, index): the top 53 bits of :func:`keyed_bits`.

    Returns:
        ``[E, *index.shape]`` float64.
    """
    bits = keyed_bits(keys, stream, index)
    bits = (bits >> 11).bitwise_and_((1 << 53) - 1)
    return bits.to(torch.float64).mul_(_UNIT)


def keyed_normal(keys: torch.Tensor, stream: int, index: torch.Tensor) -> torch.Tensor:
    """Standard normal float64 draws for every (key, index), by the Box-Muller transform.

    Draw ``n`` uses the uniforms ``2n`` and ``2n + 1`` of the stream.

    Returns:
        ``[E, *index.shape]`` float64.
    """
    index = torch.as_tensor(index, dtype=torch.int64)
    u1 = keyed_uniform(keys, stream, 2 * index)
    u2 = keyed_uniform(keys, stream, 2 * index + 1)
    # 1 - u1 lies in (0, 1], so the logarithm is finite.
    return torch.sqrt(-2.0 * torch.log1p(-u1)) * torch.cos((2.0 * math.pi) * u2)
