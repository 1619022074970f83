"""Typed options: integers beyond 64 bits are refused naming the option."""

from __future__ import annotations

import pytest

from offbench.options import Option, OptionError, validate_options


@pytest.mark.parametrize("value", [2**63, 2**70, -(2**63) - 1])
def test_an_integer_beyond_64_bits_is_refused_naming_the_option(value):
    # Every integer option ends in a tensor, a seed or a count of 64 bits: without this, 2**70
    # reached torch and came back as "Overflow when unpacking long long", naming nothing.
    with pytest.raises(OptionError, match=r"Lidar-v0: option 'data_seed' must be an integer that fits in 64 bits"):
        validate_options({"data_seed": Option("int")}, {"data_seed": value}, "Lidar-v0")


def test_the_64_bit_rule_leaves_declared_ranges_to_themselves():
    assert Option("int").check("n", 2**63 - 1) == 2**63 - 1
    assert Option("int").check("n", -(2**63)) == -(2**63)
    # A declared bound refuses by itself, with its own words; a range that reaches beyond 64 bits is kept.
    with pytest.raises(OptionError, match=r"option 'n' must be an integer in \[1, 10\], got 1180591620717411303424$"):
        Option("int", low=1, high=10).check("n", 2**70)
    with pytest.raises(OptionError, match=r"option 'n' must be an integer >= 0, got -1180591620717411303424$"):
        Option("int", low=0).check("n", -(2**70))
    assert Option("int", low=0, high=2**64 - 1).check("seed", 2**64 - 1) == 2**64 - 1
