"""The whole chip: depth pixel stream in, per-pixel results and a per-frame summary out.

Stages, in stream order (each overlaps the next frame's): the floor gate and temporal difference
(``hw/detect.py``), the PCNN engine (``hw/pcnn.py``), person selection, the summed-area table,
feature bins and leaf ROM (``hw/parts.py``), and the key-point sums (``hw/keypoints.py``). The
summary carries every stage's figures and cycle counts, the frame counter and the error flags
(``golden.chip``), which is what the chip must equal.
"""

from amaranth.hdl import Module, Signal
from amaranth.lib import stream, wiring
from amaranth.lib.wiring import In, Out

from golden.chip import FLAGS, FRAME_BITS, ChipConfig

from .layouts import (
    chip_summary_layout,
    depth_in_layout,
    parts_out_layout,
    parts_top_summary_layout,
)

__all__ = ["PcnnPose"]


class PcnnPose(wiring.Component):
    """The chip, built from one :class:`golden.chip.ChipConfig`.

    Members
    -------
    i : In(stream.Signature(depth_in_layout))
        Depth in mm, raster order, ``first`` on pixel 0 and ``last`` on the final one;
        malformed frames are cut as ``golden.pcnn.split_stream`` says and flagged.
    o : Out(stream.Signature(parts_out_layout(params)))
        Per pixel: firing time, segment id, person bit, stimulus, body part and its weight.
    summary : Out(stream.Signature(chip_summary_layout(dp, params)))
        Per frame, after its pixels: the stage summaries (``cycles``/``stalls`` of the PCNN,
        ``d_cycles``/``d_stalls`` of the selection, ``p_cycles``/``p_stalls`` of the part
        stage), the key-point sums, ``frame`` and ``flags``.
    """

    def __init__(self, config: ChipConfig = None):
        self.config = (config or ChipConfig()).resolved()
        p, dp = self.config.params, self.config.dp
        super().__init__({
            "i": In(stream.Signature(depth_in_layout)),
            "o": Out(stream.Signature(parts_out_layout(p))),
            "summary": Out(stream.Signature(chip_summary_layout(dp, p))),
        })

    def elaborate(self, platform):
        from .parts import PartsTop
        m = Module()
        cfg = self.config
        p, dp = cfg.params, cfg.dp
        m.submodules.core = core = PartsTop(cfg.tables, p, dp)
        wiring.connect(m, wiring.flipped(self.i), core.i)
        wiring.connect(m, core.o, wiring.flipped(self.o))

        inner = parts_top_summary_layout(dp, p)
        src = inner(core.summary.payload)
        out = chip_summary_layout(dp, p)(self.summary.payload)
        frame = Signal(FRAME_BITS)
        on = {"short": src.short, "long": src.long, "dropped": src.dropped != 0,
              "unconverged": ~src.converged, "overflow": src.overflow}
        m.d.comb += [out[name].eq(src[name]) for name, _ in inner]
        m.d.comb += [out.frame.eq(frame),
                     out.flags.eq(sum(on[name] << k for k, name in enumerate(FLAGS))),
                     self.summary.valid.eq(core.summary.valid),
                     core.summary.ready.eq(self.summary.ready)]
        with m.If(self.summary.valid & self.summary.ready):
            m.d.sync += frame.eq(frame + 1)
        return m
