"""Every top-level design by name, its stream layouts, and its Verilog."""

import os
from dataclasses import dataclass

from golden.params import DEFAULT, DETECT_DEFAULT, PcnnParams

from .layouts import (
    chip_summary_layout,
    detect_out_layout,
    detect_summary_layout,
    parts_out_layout,
    parts_top_summary_layout,
    pcnn_out_layout,
    pcnn_summary_layout,
)

__all__ = ["TOPS", "Top", "make_top", "verilog_of", "top_layouts", "default_tables",
           "tables_key"]


def tables_key(tables):
    """A string standing for ``tables`` in build-cache keys."""
    return "default-model" if tables is None else repr(tables)


@dataclass(frozen=True)
class Top:
    build: object           # (PcnnParams, DetectParams, Tables or None) -> Component
    description: str
    streams: bool = True    # the i / o / summary stream interface the simulators drive
    engine: bool = True     # holds the PCNN engine (its lanes limit the frame width)

    def layouts(self, params, dp):
        """``(out_layout, summary_layout)`` of a streaming top."""
        raise NotImplementedError


class _Pcnn(Top):
    def layouts(self, params, dp):
        return pcnn_out_layout(params), pcnn_summary_layout


class _Detect(Top):
    def layouts(self, params, dp):
        return detect_out_layout(params), detect_summary_layout(dp)


class _Parts(Top):
    def layouts(self, params, dp):
        return parts_out_layout(params), parts_top_summary_layout(dp, params)


class _Chip(Top):
    def layouts(self, params, dp):
        return parts_out_layout(params), chip_summary_layout(dp, params)


def _pcnn(params, dp, tables):
    from .pcnn import PcnnEngine
    return PcnnEngine(params)


def _neuron(params, dp, tables):
    from .pcnn import Neuron
    return Neuron(params)


def _detect(params, dp, tables):
    from .detect import Detector
    return Detector(params, dp)


def _parts(params, dp, tables):
    from .parts import PartsTop
    return PartsTop(default_tables(params) if tables is None else tables, params, dp)


def _chip(params, dp, tables):
    from golden.chip import ChipConfig

    from .top import PcnnPose
    return PcnnPose(ChipConfig(params, dp, tables))


def default_tables(params: PcnnParams = DEFAULT):
    """The shipped model's tables for the SR4000's nominal focal lengths at this frame size."""
    from golden.chip import ChipConfig
    return ChipConfig(params).resolved().tables


#: name -> Top
TOPS = {
    "top": _Chip(_chip, "the whole chip: the body-part top + frame counter and error flags "
                 "(hw/top.py): depth stream -> (T, segment id, person bit, part, weight) + "
                 "summary"),
    "pcnn": _Pcnn(_pcnn, "PCNN segmentation engine: depth stream -> (T, segment id) + summary"),
    "detect": _Detect(_detect, "floor gate + temporal difference + PCNN + person selection: "
                      "depth stream -> (T, segment id, person bit) + summary"),
    "parts": _Parts(_parts, "detection + body-part tree (summed-area table, feature bins, "
                    "leaf ROM): depth stream -> (T, segment id, person bit, part, weight) + "
                    "summary"),
    "neuron": Top(_neuron, "one neuron's update datapath up to its left neighbour (6 stages)",
                  streams=False, engine=False),
}


def _top(name):
    try:
        return TOPS[name]
    except KeyError:
        raise ValueError(f"unknown top {name!r}; choose from {', '.join(TOPS)}") from None


def make_top(name, params: PcnnParams = DEFAULT, dp=DETECT_DEFAULT, tables=None):
    """Top ``name``; ``tables`` (``golden.tree.Tables``) for the part stage, default: the
    shipped model at nominal focal lengths."""
    return _top(name).build(params, dp, tables)


def top_layouts(name, params: PcnnParams = DEFAULT, dp=DETECT_DEFAULT):
    """``(out_layout, summary_layout)`` of streaming top ``name``."""
    top = _top(name)
    if not top.streams:
        raise ValueError(f"top {name!r} has no stream interface to simulate")
    return top.layouts(params, dp)


def verilog_of(name, params: PcnnParams = DEFAULT, dp=DETECT_DEFAULT, tables=None):
    """Verilog text of top ``name``; the module is called ``name``."""
    from amaranth.back import verilog
    # The bundled Yosys keeps the output independent of whatever yosys is on PATH.
    os.environ.setdefault("AMARANTH_USE_YOSYS", "builtin")
    return verilog.convert(make_top(name, params, dp, tables), name=name, emit_src=False)
