"""Key-point sums in hardware (golden model: ``golden/keypoints.py``): per body part, the sums
of ``w``, ``w * u``, ``w * v`` and ``w * s`` over the labelled pixels, accumulated as the body-part
top's result stream passes through (no stall: one pixel per cycle), latched into a summary at
each frame's last pixel.
"""

from amaranth.hdl import Array, Module, Mux, Signal
from amaranth.lib import stream, wiring
from amaranth.lib.wiring import In, Out

from golden.keypoints import sum_bits
from golden.params import DEFAULT
from golden.tree import N_PARTS, PART_NAMES

from .layouts import keypoint_summary_layout, parts_out_layout

__all__ = ["KeyPointSums"]


class KeyPointSums(wiring.Component):
    """Pass-through of the body-part result stream that accumulates the key-point sums.

    Stage 1 registers the pixel's part and the three products (8 x 8 bits); stage 2 adds them
    to the part's accumulators. At a frame's ``last`` pixel the sums go to ``summary``; the next
    frame's pixels wait until it has been taken.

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
        # stage 1: products
        s1_v, s1_last = Signal(), Signal()
        s1_part = Signal(4)
        s1_w, s1_wu, s1_wv, s1_ws = Signal(8), Signal(16), Signal(16), Signal(16)
        m.d.sync += [s1_v.eq(fire & (px.part != 0)), s1_last.eq(fire & px.last),
                     s1_part.eq(px.part), s1_w.eq(px.weight), s1_wu.eq(px.weight * cu),
                     s1_wv.eq(px.weight * cv), s1_ws.eq(px.weight * px.s)]
        # stage 2: accumulate (registers: back-to-back pixels of one part need no forwarding)
        acc = {k: Array(Signal(bits, name=f"{k}{j}") for j in range(N_PARTS))
               for k, bits in (("w", wb), ("wu", mb), ("wv", mb), ("ws", mb))}
        add = {"w": s1_w, "wu": s1_wu, "wv": s1_wv, "ws": s1_ws}
        out = keypoint_summary_layout(p)
        sum_data = Signal(out)
        s1_idx = Signal(range(N_PARTS))
        m.d.comb += s1_idx.eq(s1_part - 1)
        with m.If(s1_last):
            # this frame's sums (with its last pixel) to the summary, the accumulators cleared
            for j, name in enumerate(PART_NAMES):
                for k, prefix in (("w", "kw"), ("wu", "ku"), ("wv", "kv"), ("ws", "ks")):
                    cur = acc[k][j] + Mux(s1_v & (s1_idx == j), add[k], 0)
                    m.d.sync += [sum_data[f"{prefix}_{name}"].eq(cur), acc[k][j].eq(0)]
            m.d.sync += sum_valid.eq(1)
        with m.Elif(s1_v):
            for k in acc:
                m.d.sync += acc[k][s1_idx].eq(acc[k][s1_idx] + add[k])
        with m.If(fire & px.last):
            m.d.sync += done.eq(1)
        with m.If(self.summary.valid & self.summary.ready):
            m.d.sync += [sum_valid.eq(0), done.eq(0)]
        m.d.comb += [self.summary.valid.eq(sum_valid), self.summary.payload.eq(sum_data)]
        return m
