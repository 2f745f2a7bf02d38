"""Running the hardware in Amaranth's simulator, frame in, NumPy out (the ``rtl_*`` side of the
``ref_*`` / ``rtl_*`` pairs)."""

import numpy as np
from amaranth.sim import Simulator

from hw.layouts import pcnn_summary_layout

__all__ = ["stall_pattern", "beats_of", "rtl_pcnn_stream", "rtl_pcnn"]


def stall_pattern(seed, prob, n=4096):
    """A seeded on/off pattern (True = stall this cycle), ``None`` for never."""
    if seed is None or prob == 0:
        return None
    return np.random.default_rng(seed).random(n) < prob


def beats_of(frames):
    """Well-formed beats (depth, first, last) for a list of (H, W) frames."""
    depth = np.concatenate([f.ravel() for f in frames]).astype(np.uint16)
    first = np.zeros(depth.size, dtype=bool)
    last = np.zeros(depth.size, dtype=bool)
    pos = 0
    for f in frames:
        first[pos] = True
        pos += f.size
        last[pos - 1] = True
    return depth, first, last


def rtl_pcnn_stream(engine, depth, first, last, n_frames, *, in_gaps=None, out_stalls=None,
                    sum_stalls=None, max_cycles=2_000_000):
    """Stream beats into a PcnnEngine and collect ``n_frames`` frames of output.

    Returns a list of dicts: ``t`` and ``seg`` (H, W) arrays and the summary fields. Raises
    ``TimeoutError`` if the outputs do not arrive within ``max_cycles``.
    """
    p = engine.params
    results = []
    pixels = []

    async def producer(ctx):
        k = 0
        for i in range(depth.size):
            while in_gaps is not None and in_gaps[k % in_gaps.size]:
                k += 1
                await ctx.tick()
            k += 1
            ctx.set(engine.i.valid, 1)
            ctx.set(engine.i.p, {"depth": int(depth[i]), "first": int(first[i]),
                                 "last": int(last[i])})
            await ctx.tick().until(engine.i.ready)
            ctx.set(engine.i.valid, 0)

    async def consumer(ctx):
        k = 0
        while len(results) < n_frames:
            if k >= max_cycles:
                raise TimeoutError(
                    f"only {len(results)} of {n_frames} summaries in {max_cycles} cycles")
            stall = out_stalls is not None and out_stalls[k % out_stalls.size]
            k += 1
            ctx.set(engine.o.ready, 0 if stall else 1)
            sstall = sum_stalls is not None and sum_stalls[k % sum_stalls.size]
            ctx.set(engine.summary.ready, 0 if sstall else 1)
            *_, ov, pl, sv, s = await ctx.tick().sample(
                engine.o.valid, engine.o.p, engine.summary.valid, engine.summary.p)
            if not stall and ov:
                pixels.append((pl.t, pl.seg, pl.first, pl.last))
            if not sstall and sv:
                results.append({name: int(getattr(s, name)) for name, _ in pcnn_summary_layout})

    sim = Simulator(engine)
    sim.add_clock(1e-8)
    sim.add_testbench(producer, background=True)
    sim.add_testbench(consumer)
    sim.run()
    arr = np.array(pixels, dtype=np.int64).reshape(-1, 4)
    out = []
    for k, s in enumerate(results):
        block = arr[k * p.pixels:(k + 1) * p.pixels]
        assert block.shape[0] == p.pixels, "fewer result pixels than a frame"
        assert block[0, 2] == 1 and block[:, 2].sum() == 1, "first marker misplaced"
        assert block[-1, 3] == 1 and block[:, 3].sum() == 1, "last marker misplaced"
        s = dict(s)
        s["t"] = block[:, 0].reshape(p.height, p.width)
        s["seg"] = block[:, 1].reshape(p.height, p.width)
        out.append(s)
    return out


def rtl_pcnn(engine, frames, **kw):
    depth, first, last = beats_of(frames)
    return rtl_pcnn_stream(engine, depth, first, last, len(frames), **kw)
