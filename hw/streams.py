"""Stream helpers shared by the stages."""

from amaranth.hdl import Module, Signal
from amaranth.lib import stream, wiring
from amaranth.lib.wiring import In, Out

__all__ = ["SkidBuffer"]


class SkidBuffer(wiring.Component):
    """A two-entry register slice: full rate, one cycle of latency, and ``i.ready`` comes from a
    register, so the ready of whatever is downstream never reaches the upstream's logic in the
    same cycle (it cuts a chain of combinational readies between stages).

    Members
    -------
    i : In(stream.Signature(shape))
    o : Out(stream.Signature(shape))
    """

    def __init__(self, shape):
        self._shape = shape
        super().__init__({"i": In(stream.Signature(shape)), "o": Out(stream.Signature(shape))})

    def elaborate(self, platform):
        m = Module()
        main = Signal(self._shape)
        main_v = Signal()
        skid = Signal(self._shape)
        skid_v = Signal()
        m.d.comb += [self.i.ready.eq(~skid_v), self.o.valid.eq(main_v),
                     self.o.payload.eq(main)]
        take = self.i.valid & ~skid_v
        with m.If(~main_v | self.o.ready):
            # the main register is free this cycle: refill it from the skid, else the input
            with m.If(skid_v):
                m.d.sync += [main.eq(skid), skid_v.eq(0)]
            with m.Elif(take):
                m.d.sync += [main.eq(self.i.payload), main_v.eq(1)]
            with m.Else():
                m.d.sync += main_v.eq(0)
        with m.Elif(take):
            m.d.sync += [skid.eq(self.i.payload), skid_v.eq(1)]
        return m
