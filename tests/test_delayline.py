"""DelayLine: a delay of exactly `length` enabled cycles: registers, LUT RAM banks of 16 words
(one bank, several, a part-filled last one), or one memory beyond ``BANKED_DEPTH``."""

import pytest
from amaranth.hdl import Module, Signal
from amaranth.sim import Simulator

from hw.pcnn import DelayLine


@pytest.mark.parametrize("length", [0, 1, 2, 3, 4, 5, 9, 18, 19, 42, 130, 131, 200])
def test_delay_is_exact_under_enable(length):
    dut = DelayLine(8, length)
    seen = []

    async def bench(ctx):
        value = 0
        for cycle in range(3 * length + 60):
            en = cycle % 3 != 1            # one idle cycle in three
            ctx.set(dut.en, en)
            ctx.set(dut.i, value)
            *_, o = await ctx.tick().sample(dut.o)
            if en:
                seen.append((value, o))
                value += 1

    # A sync domain even when the delay is a plain wire.
    top = Module()
    top.submodules.dut = dut
    tick = Signal()
    top.d.sync += tick.eq(~tick)
    sim = Simulator(top)
    sim.add_clock(1e-8)
    sim.add_testbench(bench)
    sim.run()
    # On each enabled cycle the output shows the input of `length` enabled cycles before.
    for k in range(length + 2, len(seen)):
        assert seen[k][1] == seen[k - length][0]
