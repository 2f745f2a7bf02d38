"""The body-part top (detection -> summed-area table -> feature bins -> leaf ROM) against
golden, bit for bit: every pixel's part and weight, the scale, the cycle count."""

import numpy as np
import pytest
from amaranth.sim import Simulator
from scenes import framed_beats, mover_frames, random_frames
from test_detect_hw import DP, P24
from test_parts_golden import random_model

from golden.features import nominal_focal
from golden.params import DEFAULT, DETECT_DEFAULT
from golden.select import detect_stream, gate
from golden.tree import Model, classify
from hw.parts import Parts, PartsTop, SatStore
from hw.vsim import VerilatorSim
from sim.host import Host, beats_of, frame_mismatches, split_results
from sim.pysim import AmaranthSim


def check(hw, depth, first, last, params, dp, tables):
    frames, refs, sels = detect_stream(depth, first, last, params, dp)
    assert len(hw) == len(frames)
    labelled = 0
    for k, (h, f, r, s) in enumerate(zip(hw, frames, refs, sels)):
        g = classify(gate(f.depth, dp), s.mask, tables, params)
        mm = frame_mismatches(h, f, r, s, params, g, tables.n_layers)
        assert not any(mm.values()), f"frame {k}: {mm}"
        labelled += int((h["part"] > 0).sum())
    return labelled


@pytest.mark.parametrize("layers,stalls", [
    (2, dict()),
    (3, dict(in_gap=0.3, out_stall=0.4, sum_stall=0.5, seed=4)),
])
def test_parts_top_matches_golden_amaranth(layers, stalls):
    """Both layer kinds, an empty first frame, random stalls on every stream."""
    model = random_model(layers, np.random.default_rng(layers))
    tables = model.tables(*nominal_focal(P24), P24)
    frames = mover_frames(12, 24, 5, 2) + random_frames(np.random.default_rng(1), 1, 12, 24)
    d, f, l = beats_of(frames)
    out, sums, _ = AmaranthSim("parts", P24, dp=DP, tables=tables).run(d, f, l, len(frames),
                                                                        **stalls)
    assert check(split_results(out, sums, P24), d, f, l, P24, DP, tables) > 100


def test_parts_top_verilator_many_frames_with_stalls():
    """Verilator, 30 frames of a mover that stops, a six-layer random tree, random stalls."""
    model = random_model(6, np.random.default_rng(9))
    tables = model.tables(*nominal_focal(P24), P24)
    frames = mover_frames(12, 24, 30, 11, still_from=6)
    d, f, l = beats_of(frames)
    sim = VerilatorSim("parts", P24, dp=DP, tables=tables, log=None)
    out, sums, _ = sim.run(d, f, l, len(frames), in_gap=0.25, out_stall=0.35, sum_stall=0.3,
                           seed=8)
    assert check(split_results(out, sums, P24), d, f, l, P24, DP, tables) > 500


def test_host_catches_a_wrong_model():
    """The comparison can fail: golden with other leaves than the hardware was built with."""
    model = random_model(2, np.random.default_rng(5))
    tables = model.tables(*nominal_focal(P24), P24)
    frames = mover_frames(12, 24, 4, 3)
    host = Host("verilator", P24, top="parts", dp=DP, tables=tables, log=None)
    rep = host.run(frames)
    assert rep.mismatches == 0 and rep.mismatches_by_stage["parts"] == 0
    other = Model(model.layers, np.roll(model.parts, 1), model.weights)
    host.tables = other.tables(*nominal_focal(P24), P24)
    rep = host.run(frames)
    assert rep.mismatches_by_stage["parts"] > 0 and rep.mismatches_by_stage["detect"] == 0


@pytest.mark.slow
def test_parts_top_full_size_demo_clip():
    """Full-size demo frames (a person walking through a cluttered room), the shipped model:
    bit-exact, and the cycle figures the README quotes come from this configuration."""
    from sim.cli import demo_clip
    from sim.dataset import load_clip
    from sim.evaluate import clip_detect_params
    clip = load_clip(demo_clip())
    dp = clip_detect_params(clip, DETECT_DEFAULT)
    tables = Model.load().tables(clip.intrinsics.fx, clip.intrinsics.fy)
    rep = Host("verilator", DEFAULT, top="parts", dp=dp, tables=tables, log=None).run(
        clip.depth[:6], in_gap=0.1, out_stall=0.2, seed=3)
    assert rep.mismatches == 0, rep.mismatches_by_stage
    assert sum(int((f.hw["part"] > 0).sum()) for f in rep.frames) > 5000


def test_sat_store_reads_what_was_written_on_both_ports():
    dut = SatStore(20, 300, bank_depth=64)
    rng = np.random.default_rng(2)
    words = rng.integers(0, 1 << 20, 300)
    order = rng.permutation(300)
    got = []

    async def bench(ctx):
        for a in range(300):
            ctx.set(dut.a_addr, a)
            ctx.set(dut.a_wdata, int(words[a]))
            ctx.set(dut.a_we, 1)
            await ctx.tick()
        ctx.set(dut.a_we, 0)
        pend = []
        for k in range(0, 300, 2):
            ctx.set(dut.a_addr, int(order[k]))
            ctx.set(dut.b_addr, int(order[k + 1]))
            pend.append((int(order[k]), int(order[k + 1])))
            await ctx.tick()
            if len(pend) >= SatStore.LATENCY:    # what was presented LATENCY cycles ago
                a, b = pend[-SatStore.LATENCY]
                got.append((a, b, ctx.get(dut.a_data), ctx.get(dut.b_data)))

    sim = Simulator(dut)
    sim.add_clock(1e-8)
    sim.add_testbench(bench)
    sim.run()
    assert len(got) > 100
    for a, b, da, db in got:
        assert (da, db) == (words[a], words[b])


def test_parts_checks_its_tables():
    with pytest.raises(TypeError):
        Parts("nope", P24)
    tables = random_model(1, np.random.default_rng(0)).tables(*nominal_focal(P24), P24)
    with pytest.raises(ValueError):
        PartsTop(tables, P24, DP.replace(floor=(1, 2)))
    p = Parts(tables, P24)
    p._MustUse__silence = True          # built only to read its step count
    assert p.steps == 6


def test_short_frame_does_not_overwrite_counts_in_use():
    """Short frames right behind full ones, the selection slowed by its second pass and output
    backpressure: the temporal difference pads a short frame without the engine, so it could
    finish two frames ahead of the selection and overwrite the counts the selection was still
    using (found by the soak run, ``pcnnpose soak``; fixed with ``release``)."""
    p = P24
    good = mover_frames(12, 24, 8, 4)
    n = p.pixels
    spec = []
    for k in range(8):
        spec += [(good[k], n, n - 1), (good[(k + 5) % 8], 3, None)]   # cut by a new `first`
    spec.append((good[0], n, n - 1))
    d, f, l = framed_beats(spec)
    tables = random_model(2, np.random.default_rng(2)).tables(*nominal_focal(p), p)
    want = detect_stream(d, f, l, p, DP)
    sim = VerilatorSim("parts", p, dp=DP, tables=tables, log=None)
    out, sums, _ = sim.run(d, f, l, len(want[0]), out_stall=0.6, seed=3)
    assert sum(s.n_near + s.n_far for s in want[2]) > 0
    assert check(split_results(out, sums, p), d, f, l, p, DP, tables) > 0
