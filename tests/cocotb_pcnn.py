"""cocotb bench for the PCNN engine's generated Verilog (run by ``test_pcnn_cocotb.py``).

Driver (input beats with seeded gaps), monitor (result pixels and summaries under seeded
backpressure), model (``golden.pcnn``) and checker (bit-exact, every pixel and summary field).
Frame geometry comes from the environment (PCNN_WIDTH, PCNN_HEIGHT), as the Verilog was built.
"""

import os
import random

import cocotb
import numpy as np
from cocotb.clock import Clock
from cocotb.triggers import ReadOnly, RisingEdge
from scenes import bad_framing_beats, edge_frames, random_frames

from golden import pcnn
from golden.params import DEFAULT
from hw.layouts import depth_in_layout, pcnn_out_layout, pcnn_summary_layout
from hw.vsim import pack, unpack, words_of
from sim.host import beats_of

PARAMS = DEFAULT.replace(width=int(os.environ.get("PCNN_WIDTH", DEFAULT.width)),
                         height=int(os.environ.get("PCNN_HEIGHT", DEFAULT.height)))
SMALL = PARAMS.pixels <= 4096


class Driver:
    """Offers beats on ``i``; between beats idles with probability ``gap`` per cycle."""

    def __init__(self, dut, gap, seed):
        self.dut = dut
        self.gap = gap
        self.rng = random.Random(seed)

    async def send(self, depth, first, last):
        dut = self.dut
        words = pack(depth_in_layout, depth=depth, first=first, last=last)
        for w in words:
            while self.gap and self.rng.random() < self.gap:
                dut.i__valid.value = 0
                await RisingEdge(dut.clk)
            dut.i__valid.value = 1
            dut.i__payload.value = int(w)
            while True:
                await ReadOnly()
                taken = int(dut.i__ready.value)
                await RisingEdge(dut.clk)
                if taken:
                    break
        dut.i__valid.value = 0


class Monitor:
    """Collects result pixels and summaries; deasserts ready with probability ``stall``."""

    def __init__(self, dut, stall, seed):
        self.dut = dut
        self.stall = stall
        self.rng = random.Random(seed)
        self.pixels = []
        self.summaries = []

    async def run(self, frames):
        dut = self.dut
        while len(self.summaries) < frames:
            o_ready = not (self.stall and self.rng.random() < self.stall)
            s_ready = not (self.stall and self.rng.random() < self.stall)
            dut.o__ready.value = int(o_ready)
            dut.summary__ready.value = int(s_ready)
            await ReadOnly()
            if o_ready and int(dut.o__valid.value):
                v = dut.o__payload.value
                assert v.is_resolvable, f"result pixel has X/Z bits: {v}"
                self.pixels.append(int(v))
            if s_ready and int(dut.summary__valid.value):
                v = dut.summary__payload.value
                assert v.is_resolvable, f"summary has X/Z bits: {v}"
                self.summaries.append(int(v))
            await RisingEdge(dut.clk)


async def stream(dut, depth, first, last, frames, in_gap, out_stall, seed):
    """Drive the beats (seeded gaps) while a monitor collects ``frames`` results (seeded
    backpressure); returns the monitor (``pixels``, ``summaries``)."""
    mon = Monitor(dut, out_stall, seed + 1)
    task = cocotb.start_soon(mon.run(frames))
    await Driver(dut, in_gap, seed).send(depth, first, last)
    await task
    return mon


def check(pixels, summaries, frames, flags=None):
    """Checker: every output against the model."""
    p = PARAMS
    out = unpack(pcnn_out_layout(p), np.array(pixels, dtype=np.uint64))
    sums = unpack(pcnn_summary_layout, words_of(pcnn_summary_layout, summaries))
    assert len(out["t"]) == len(frames) * p.pixels, "result pixel count"
    for k, d in enumerate(frames):
        sl = slice(k * p.pixels, (k + 1) * p.pixels)
        ref = pcnn.ref_pcnn(d, p)
        assert out["first"][sl][0] == 1 and out["first"][sl].sum() == 1, f"frame {k} first"
        assert out["last"][sl][-1] == 1 and out["last"][sl].sum() == 1, f"frame {k} last"
        assert np.array_equal(out["t"][sl].reshape(d.shape), ref.t), f"frame {k}: T differs"
        assert np.array_equal(out["seg"][sl].reshape(d.shape), ref.seg), f"frame {k}: seg"
        assert sums["sweeps"][k] == ref.sweeps, f"frame {k}: sweeps"
        assert sums["converged"][k] == int(ref.converged), f"frame {k}: converged"
        assert sums["cycles"][k] - sums["stalls"][k] == ref.cycles, f"frame {k}: cycles"
        want = flags[k] if flags is not None else (0, 0, 0)
        got = (sums["short"][k], sums["long"][k], sums["dropped"][k])
        assert tuple(int(x) for x in got) == tuple(int(x) for x in want), f"frame {k}: flags"


async def reset(dut):
    Clock(dut.clk, 10, unit="ns").start()
    dut.i__valid.value = 0
    dut.o__ready.value = 0
    dut.summary__ready.value = 0
    dut.rst.value = 1
    for _ in range(2):
        await RisingEdge(dut.clk)
    dut.rst.value = 0


def _frames(seed):
    p = PARAMS
    if not SMALL:
        rng = np.random.default_rng(seed)
        return random_frames(rng, 1, p.height, p.width)
    cases = list(edge_frames(p.height, p.width, p).values())
    return cases + random_frames(np.random.default_rng(seed), 3, p.height, p.width)


@cocotb.test(timeout_time=200, timeout_unit="ms")
@cocotb.parametrize(in_gap=[0.0, 0.3], out_stall=[0.0, 0.5])
async def frames_match_golden(dut, in_gap, out_stall):
    """Edge cases and random frames back to back, bit-exact, under gaps and backpressure."""
    await reset(dut)
    seed = int(in_gap * 10) * 7 + int(out_stall * 10)
    frames = _frames(seed)
    mon = await stream(dut, *beats_of(frames), len(frames), in_gap, out_stall, seed)
    check(mon.pixels, mon.summaries, frames)


@cocotb.test(skip=not SMALL, timeout_time=200, timeout_unit="ms")
async def bad_framing_is_flagged_and_recovered(dut):
    """Junk before `first`, `last` too early, `last` missing, a `first` inside a frame."""
    await reset(dut)
    p = PARAMS
    rng = np.random.default_rng(9)
    good = random_frames(rng, 4, p.height, p.width)
    d, f, l = bad_framing_beats(good, p.pixels)
    want = pcnn.split_stream(d, f, l, p)
    mon = await stream(dut, d, f, l, len(want), 0.2, 0.3, 1)
    check(mon.pixels, mon.summaries, [w.depth for w in want],
          flags=[(w.short, w.long, w.dropped) for w in want])
