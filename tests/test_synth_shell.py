"""SummaryShell (hw/synth.py): every 32-bit word of a wide summary reaches ``sum_word``,
``SummaryShell.LATENCY`` clocks after its ``sum_sel``, and the streams pass through."""

import pytest
from amaranth.hdl import Module, Signal
from amaranth.lib import stream, wiring
from amaranth.lib.wiring import In, Out
from amaranth.sim import Simulator

from hw.synth import SummaryShell


class _Wide(wiring.Component):
    """A stand-in top: 8-bit streams ``i`` -> ``o`` and a summary of ``bits`` bits whose value
    is a register the bench sets through ``load``."""

    def __init__(self, bits):
        self._bits = bits
        super().__init__({"i": In(stream.Signature(8)), "o": Out(stream.Signature(8)),
                          "summary": Out(stream.Signature(bits))})
        self.load = Signal(bits)

    def elaborate(self, platform):
        m = Module()
        m.d.comb += [self.o.payload.eq(self.i.payload), self.o.valid.eq(self.i.valid),
                     self.i.ready.eq(self.o.ready), self.summary.valid.eq(1),
                     self.summary.payload.eq(self.load)]
        return m


@pytest.mark.parametrize("bits", [40, 300, 1000, 2100])
def test_every_word_reads_out_latency_clocks_after_its_select(bits):
    inner = _Wide(bits)
    shell = SummaryShell(inner)
    value = int.from_bytes(bytes((37 * k + 11) & 255 for k in range((bits + 7) // 8)),
                           "little") & ((1 << bits) - 1)
    words = (bits + 31) // 32
    got = {}

    async def bench(ctx):
        ctx.set(inner.load, value)
        ctx.set(shell.i.payload, 0x5A)
        ctx.set(shell.i.valid, 1)
        ctx.set(shell.o.ready, 1)
        assert ctx.get(shell.o.payload) == 0x5A and ctx.get(shell.o.valid) == 1
        assert ctx.get(shell.sum_valid) == 1
        lat = shell.LATENCY
        order = list(range(words))[::-1] + [0] * lat
        for n, k in enumerate(order):
            ctx.set(shell.sum_sel, k)
            await ctx.tick()
            if n >= lat - 1:
                got.setdefault(order[n - lat + 1], ctx.get(shell.sum_word))

    top = Module()
    top.submodules.shell = shell
    sim = Simulator(top)
    sim.add_clock(1e-8)
    sim.add_testbench(bench)
    sim.run()
    assert sorted(got) == list(range(words))
    for k in range(words):
        assert got[k] == (value >> (32 * k)) & 0xFFFFFFFF, k
