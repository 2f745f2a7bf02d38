"""Every top-level design by name, and its Verilog."""

import os

from golden.params import DEFAULT, PcnnParams

from .pcnn import Neuron, PcnnEngine

__all__ = ["TOPS", "make_top", "verilog_of"]

#: name -> (constructor taking PcnnParams, one-line description)
TOPS = {
    "pcnn": (PcnnEngine, "PCNN segmentation engine: depth stream -> (T, segment id) + summary"),
    "neuron": (Neuron, "one neuron's update datapath up to its left neighbour (5 stages)"),
}


def make_top(name, params: PcnnParams = DEFAULT):
    try:
        ctor, _ = TOPS[name]
    except KeyError:
        raise ValueError(f"unknown top {name!r}; choose from {', '.join(TOPS)}") from None
    return ctor(params)


def verilog_of(name, params: PcnnParams = DEFAULT):
    """Verilog text of top ``name``; the module is called ``name``."""
    from amaranth.back import verilog
    # The bundled Yosys keeps the output independent of whatever yosys is on PATH.
    os.environ.setdefault("AMARANTH_USE_YOSYS", "builtin")
    return verilog.convert(make_top(name, params), name=name, emit_src=False)
