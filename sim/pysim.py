"""Amaranth's own simulator as a backend: the same call and results as ``hw.vsim.VerilatorSim``
(slow: a few thousand cycles per second, for small frames and unit tests)."""

import time

import numpy as np
from amaranth.sim import Simulator

from hw.tops import make_top, top_layouts
from hw.vsim import timeout_cycles

__all__ = ["AmaranthSim", "stall_pattern"]


def stall_pattern(seed, prob, n=4096):
    """A seeded on/off pattern (True = stall this cycle), ``None`` for never."""
    if prob == 0:
        return None
    return np.random.default_rng(seed).random(n) < prob


class AmaranthSim:
    """Runs a fresh instance of ``top`` per call in ``amaranth.sim``."""

    def __init__(self, top="pcnn", params=None, *, dp=None, tables=None, **_):
        from golden.params import DEFAULT, DETECT_DEFAULT
        self.top = top
        self.params = DEFAULT if params is None else params
        self.dp = DETECT_DEFAULT if dp is None else dp
        self.tables = tables
        self.out_layout, self.sum_layout = top_layouts(top, self.params, self.dp)
        self.build_seconds = 0.0

    def run(self, depth, first, last, frames, *, in_gap=0.0, out_stall=0.0, sum_stall=0.0,
            seed=0, max_cycles=None, vcd_file=None, watch=None, **_):
        """``watch(dut)``, if given, returns an async testbench run in the background beside
        the producer and the consumer (for tests that look inside the design)."""
        p = self.params
        if max_cycles is None:
            max_cycles = timeout_cycles(p, frames)
        dut = make_top(self.top, p, self.dp, self.tables)
        gaps = stall_pattern(seed * 3 + 1, in_gap)
        ostall = stall_pattern(seed * 3 + 2, out_stall)
        sstall = stall_pattern(seed * 3 + 3, sum_stall)
        out_fields = [name for name, _ in self.out_layout]
        sum_fields = [name for name, _ in self.sum_layout]
        pixels, sums = [], []
        cycles = [0]

        async def producer(ctx):
            k = 0
            for i in range(len(depth)):
                while gaps is not None and gaps[k % gaps.size]:
                    k += 1
                    await ctx.tick()
                k += 1
                ctx.set(dut.i.valid, 1)
                ctx.set(dut.i.p, {"depth": int(depth[i]), "first": int(first[i]),
                                  "last": int(last[i])})
                await ctx.tick().until(dut.i.ready)
                ctx.set(dut.i.valid, 0)

        async def consumer(ctx):
            k = 0
            while len(sums) < frames:
                if k >= max_cycles:
                    raise TimeoutError(f"only {len(sums)} of {frames} frames came out in "
                                       f"{max_cycles} cycles")
                o_st = ostall is not None and ostall[k % ostall.size]
                s_st = sstall is not None and sstall[k % sstall.size]
                k += 1
                ctx.set(dut.o.ready, 0 if o_st else 1)
                ctx.set(dut.summary.ready, 0 if s_st else 1)
                *_, ov, op, sv, sp = await ctx.tick().sample(
                    dut.o.valid, dut.o.p, dut.summary.valid, dut.summary.p)
                if ov and not o_st:
                    pixels.append([int(getattr(op, f)) for f in out_fields])
                if sv and not s_st:
                    sums.append([int(getattr(sp, f)) for f in sum_fields])
            cycles[0] = k

        sim = Simulator(dut)
        sim.add_clock(1e-8)
        sim.add_testbench(producer, background=True)
        sim.add_testbench(consumer)
        if watch is not None:
            sim.add_testbench(watch(dut), background=True)
        t = time.time()
        if vcd_file is not None:
            with sim.write_vcd(str(vcd_file)):
                sim.run()
        else:
            sim.run()
        wall = time.time() - t
        pix = np.array(pixels, dtype=np.int64).reshape(-1, len(out_fields))
        sm = np.array(sums, dtype=np.int64).reshape(-1, len(sum_fields))
        out = {f: pix[:, k] for k, f in enumerate(out_fields)}
        summaries = {f: sm[:, k] for k, f in enumerate(sum_fields)}
        info = {"cycles": cycles[0], "frames": len(sums), "beats_out": len(pixels),
                "seconds": wall}
        return out, summaries, info
