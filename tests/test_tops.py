"""Every top-level design elaborates and converts to Verilog (as Amaranth's example tests do)."""

import pytest

from golden.params import DEFAULT
from hw.tops import TOPS, make_top, verilog_of


@pytest.mark.parametrize("name", list(TOPS))
@pytest.mark.parametrize("size", [(12, 9), (176, 144)])
def test_top_converts(name, size):
    if name != "neuron" and size == (176, 144):
        pytest.skip("full size is converted by the co-simulation tests")
    p = DEFAULT.replace(width=size[0], height=size[1])
    v = verilog_of(name, p)
    assert f"module {name}(" in v


def test_unknown_top():
    with pytest.raises(ValueError, match="unknown top"):
        make_top("nope")
