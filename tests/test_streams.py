"""``hw.streams.SkidBuffer``: nothing lost, reordered or duplicated under random stalls on both
sides, full rate when nothing stalls, and ``i.ready`` independent of ``o.ready`` in a cycle."""

import numpy as np
from amaranth.sim import Simulator

from hw.streams import SkidBuffer


def _run(in_gap, out_stall, n=300, seed=0):
    dut = SkidBuffer(16)
    rng = np.random.default_rng(seed)
    sent = [int(x) for x in rng.integers(0, 1 << 16, n)]
    got, cycles = [], [0]

    async def producer(ctx):
        for v in sent:
            while rng.random() < in_gap:
                await ctx.tick()
            ctx.set(dut.i.valid, 1)
            ctx.set(dut.i.payload, v)
            await ctx.tick().until(dut.i.ready)
            ctx.set(dut.i.valid, 0)

    async def consumer(ctx):
        while len(got) < n:
            stall = rng.random() < out_stall
            ctx.set(dut.o.ready, 0 if stall else 1)
            ready_before = ctx.get(dut.i.ready)
            ctx.set(dut.o.ready, 1 if stall else 0)        # flip: i.ready must not follow
            assert ctx.get(dut.i.ready) == ready_before
            ctx.set(dut.o.ready, 0 if stall else 1)
            _, _, v, p = await ctx.tick().sample(dut.o.valid, dut.o.payload)
            if v and not stall:
                got.append(p)
            cycles[0] += 1

    sim = Simulator(dut)
    sim.add_clock(1e-6)
    sim.add_testbench(producer)
    sim.add_testbench(consumer)
    sim.run()
    return sent, got, cycles[0]


def test_order_and_no_loss_under_stalls():
    sent, got, _ = _run(0.3, 0.4, seed=1)
    assert got == sent


def test_full_rate():
    sent, got, cycles = _run(0.0, 0.0, n=200)
    assert got == sent and cycles <= 200 + 3
