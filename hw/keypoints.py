"""Key-point sums in hardware (golden model: ``golden/keypoints.py``): per body part, the sums
of ``w``, ``w * u``, ``w * v`` and ``w * s`` over the labelled pixels, accumulated as the body-part
top's result stream passes through (no stall: one pixel per cycle), latched into a summary at
each frame's last pixel.
"""

from amaranth.hdl import Module, Mux, Signal
from amaranth.lib import stream, wiring
from amaranth.lib.wiring import In, Out

from golden.keypoints import sum_bits
from golden.params import DEFAULT
from golden.tree import N_PARTS, PART_NAMES

from .layouts import keypoint_summary_layout, parts_out_layout

__all__ = ["KeyPointSums"]


class KeyPointSums(wiring.Component):
    """Pass-through of the body-part result stream that accumulates the key-point sums.

    Stage 0 registers the beat; stage 1 the products (8 x 8 bits) and the part as one-hot;
    stage 2 adds them to the part's accumulators, each of the 60 with its own adder (an indexed
    read-modify-write made 15:1 multiplexers in front of four shared adders, which did not
    route on the 85F). Two cycles after a frame's ``last`` pixel the sums go to ``summary``;
    the next frame's pixels wait until it has been taken.

    Members
    -------
    i : In(stream.Signature(parts_out_layout(params)))
    o : Out(stream.Signature(parts_out_layout(params)))
    summary : Out(stream.Signature(keypoint_summary_layout(params)))
    """

    def __init__(self, params=DEFAULT):
        self._params = params
        super().__init__({
            "i": In(stream.Signature(parts_out_layout(params))),
            "o": Out(stream.Signature(parts_out_layout(params))),
            "summary": Out(stream.Signature(keypoint_summary_layout(params))),
        })

    def elaborate(self, platform):
        m = Module()
        p = self._params
        wb, mb = sum_bits(p)
        px = parts_out_layout(p)(self.i.payload)
        sum_valid = Signal()
        done = Signal()                  # the frame's last pixel went through; summary pending
        m.d.comb += [self.o.payload.eq(self.i.payload),
                     self.o.valid.eq(self.i.valid & ~done),
                     self.i.ready.eq(self.o.ready & ~done)]
        fire = self.i.valid & self.i.ready
        u = Signal(range(p.width))
        v = Signal(range(p.height))
        cu = Mux(px.first, 0, u)
        cv = Mux(px.first, 0, v)
        with m.If(fire):
            m.d.sync += [u.eq(Mux(cu == p.width - 1, 0, cu + 1)),
                         v.eq(Mux(cu == p.width - 1, cv + 1, cv))]
        # stage 0: the beat registered, so the multipliers start from flip-flops (the merge's
        # label multiplexer in front of them was the chip's slowest path, docs/chip.md 6)
        s0_fire, s0_last = Signal(), Signal()
        s0_w, s0_u, s0_v, s0_s = Signal(8), Signal.like(u), Signal.like(v), Signal(8)
        s0_part = Signal.like(px.part)
        m.d.sync += [s0_fire.eq(fire), s0_last.eq(fire & px.last), s0_w.eq(px.weight),
                     s0_u.eq(cu), s0_v.eq(cv), s0_s.eq(px.s), s0_part.eq(px.part)]
        # stage 1: products and the part decoded to one hot
        s1_last = Signal()
        s1_hit = Signal(N_PARTS)
        s1_w, s1_wu, s1_wv, s1_ws = Signal(8), Signal(16), Signal(16), Signal(16)
        m.d.sync += [s1_last.eq(s0_last), s1_w.eq(s0_w),
                     s1_wu.eq(s0_w * s0_u), s1_wv.eq(s0_w * s0_v),
                     s1_ws.eq(s0_w * s0_s)]
        for j in range(N_PARTS):
            m.d.sync += s1_hit[j].eq(s0_fire & (s0_part == j + 1))
        # stage 2: each accumulator adds its own term (no read multiplexer: back-to-back
        # pixels of one part need no forwarding); at the frame's last pixel the sums, with
        # that pixel, go to the summary and the accumulators restart from zero
        add = {"w": s1_w, "wu": s1_wu, "wv": s1_wv, "ws": s1_ws}
        out = keypoint_summary_layout(p)
        sum_data = Signal(out)
        for j, name in enumerate(PART_NAMES):
            for k, prefix in (("w", "kw"), ("wu", "ku"), ("wv", "kv"), ("ws", "ks")):
                acc = Signal(wb if k == "w" else mb, name=f"acc_{prefix}_{name}")
                nxt = acc + Mux(s1_hit[j], add[k], 0)
                with m.If(s1_last):
                    m.d.sync += [sum_data[f"{prefix}_{name}"].eq(nxt), acc.eq(0)]
                with m.Elif(s1_hit[j]):
                    m.d.sync += acc.eq(nxt)
        with m.If(s1_last):
            m.d.sync += sum_valid.eq(1)
        with m.If(fire & px.last):
            m.d.sync += done.eq(1)
        with m.If(self.summary.valid & self.summary.ready):
            m.d.sync += [sum_valid.eq(0), done.eq(0)]
        m.d.comb += [self.summary.valid.eq(sum_valid), self.summary.payload.eq(sum_data)]
        return m
