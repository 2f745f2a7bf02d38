"""The PCNN engine's Verilog under Verilator with the C++ harness (the fast co-simulation that
``pcnnpose sim`` uses): many frames per call, full size included, against golden."""

import numpy as np
import pytest
from scenes import edge_frames, random_frames

from golden import pcnn
from golden.params import DEFAULT
from hw.vsim import VerilatorSim
from sim.host import Host, beats_of, split_results
from sim.standin import standin_clip


def _check(frames, hw, p):
    for k, (d, h) in enumerate(zip(frames, hw)):
        ref = pcnn.ref_pcnn(d, p)
        assert np.array_equal(h["t"], ref.t), f"frame {k}: T"
        assert np.array_equal(h["seg"], ref.seg), f"frame {k}: segments"
        assert (h["sweeps"], h["converged"]) == (ref.sweeps, int(ref.converged)), f"frame {k}"
        assert h["cycles"] - h["stalls"] == ref.cycles, f"frame {k}: cycles"


@pytest.mark.parametrize("stalls", [(0, 0, 0), (0.3, 0.4, 0.6)])
def test_many_small_frames(stalls):
    p = DEFAULT.replace(width=20, height=11)
    rng = np.random.default_rng(21)
    frames = random_frames(rng, 150, p.height, p.width) + list(
        edge_frames(p.height, p.width, p).values())
    vs = VerilatorSim("pcnn", p, log=None)
    d, f, l = beats_of(frames)
    out, sums, info = vs.run(d, f, l, len(frames), in_gap=stalls[0], out_stall=stalls[1],
                             sum_stall=stalls[2], seed=4)
    hw = split_results(out, sums, p)
    _check(frames, hw, p)
    if stalls == (0, 0, 0):
        assert all(h["stalls"] == 0 for h in hw)
    else:
        assert all(h["stalls"] > 0 for h in hw)


@pytest.mark.slow
def test_full_size_frames_under_stalls():
    p = DEFAULT
    rng = np.random.default_rng(7)
    frames = list(standin_clip(3, seed=5)) + random_frames(rng, 2, p.height, p.width) + [
        edge_frames(p.height, p.width, p)[k] for k in ("flat", "checkerboard", "spiral")]
    vs = VerilatorSim("pcnn", p, log=None)
    d, f, l = beats_of(frames)
    out, sums, _ = vs.run(d, f, l, len(frames), in_gap=0.1, out_stall=0.2, sum_stall=0.5,
                          seed=1)
    _check(frames, split_results(out, sums, p), p)


def test_full_size_stand_in_cycles_are_deterministic():
    """The host reports what the hardware counted; the busy cycles follow golden's model and
    do not depend on the stall pattern."""
    host = Host("verilator", DEFAULT, log=None)
    clip = standin_clip(2, seed=3)
    a = host.run(clip)
    b = host.run(clip, in_gap=0.2, out_stall=0.3, seed=9)
    assert a.mismatches == 0 and b.mismatches == 0
    assert [f.cycles["total"] for f in a.frames] == [f.cycles["total"] for f in b.frames]
    assert all(f.stalls > 0 for f in b.frames) and all(f.stalls == 0 for f in a.frames)


def test_host_counts_a_mismatch():
    """The host's diff is real: a golden model that disagrees produces mismatches."""
    p = DEFAULT.replace(width=20, height=11)
    host = Host("verilator", p, log=None)
    frames = random_frames(np.random.default_rng(1), 2, p.height, p.width)
    rep = host.run(frames)
    assert rep.mismatches == 0
    host.params = p.replace(tau=0)   # golden now disagrees with the built hardware
    assert host.run(frames).mismatches > 0
