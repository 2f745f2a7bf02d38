"""Every top-level design elaborates and converts to Verilog (as Amaranth's example tests do).
The full-size PCNN engine is converted by the co-simulation tests."""

import pytest

from golden.params import DEFAULT
from hw.tops import TOPS, make_top, verilog_of


@pytest.mark.parametrize("name", list(TOPS))
def test_top_converts(name):
    v = verilog_of(name, DEFAULT.replace(width=18, height=9))
    assert f"module {name}(" in v


def test_unknown_top():
    with pytest.raises(ValueError, match="unknown top"):
        make_top("nope")
