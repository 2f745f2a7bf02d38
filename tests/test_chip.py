"""The whole chip (``hw/top.py``) against ``golden.chip``: every stage bit for bit, the frame
counter and the error flags, on good and malformed streams, under stalls."""

import numpy as np
import pytest
from scenes import framed_beats, mover_frames
from test_detect_hw import DP, P24
from test_parts_golden import random_model

from golden.chip import FLAGS, ChipConfig, frame_flags, run_chip
from golden.features import nominal_focal
from sim.host import STAGES, Host, beats_of, frame_mismatches, split_results
from sim.pysim import AmaranthSim


def _tables(layers=3, seed=3):
    return random_model(layers, np.random.default_rng(seed)).tables(*nominal_focal(P24), P24)


def _malformed(p):
    good = mover_frames(12, 24, 5, 7)
    n = p.pixels
    # junk before `first`; a good frame; `last` too early; `last` missing (+ its dropped tail);
    # a new `first` inside a frame; good frames
    return framed_beats([(700, 2), (good[0], n, n - 1), (good[1], 5, 4), (good[2], n, None),
                         (900, 3), (good[3], 30, None), (good[4], n, n - 1), (good[0], n, n - 1),
                         (good[1], n, n - 1)])


def test_flags_follow_the_framing_rules():
    """The golden flag byte of each malformed frame (the rule the hardware is judged by)."""
    d, f, l = _malformed(P24)
    chip = run_chip(d, f, l, ChipConfig(P24, DP, _tables()))
    bit = {name: 1 << k for k, name in enumerate(FLAGS)}
    got = [c.flags & (bit["short"] | bit["long"] | bit["dropped"]) for c in chip]
    assert got == [bit["dropped"], bit["short"], bit["long"], bit["short"] | bit["dropped"],
                   0, 0, 0]
    assert [c.index for c in chip] == list(range(7))


def test_unconverged_and_overflow_flags():
    """The two flags that do not come from framing, from their golden sources."""
    d, f, l = framed_beats([(mover_frames(12, 24, 1, 2)[0], P24.pixels, P24.pixels - 1)])
    c = run_chip(d, f, l, ChipConfig(P24.replace(max_sweeps=2), DP, _tables()))[0]
    assert not c.pcnn.converged and c.flags & (1 << FLAGS.index("unconverged"))
    assert not c.flags & (1 << FLAGS.index("overflow"))
    # isolated pixels at distinct depths: more one-pixel segments than the table's 256
    p = P24.replace(width=32, height=20)
    rng = np.random.default_rng(5)
    dots = np.zeros((20, 32), np.uint16)
    dots[::2, ::2] = rng.integers(800, 4000, (10, 16))
    dots[1::2, 1::2] = rng.integers(800, 4000, (10, 16))
    d, f, l = framed_beats([(dots, p.pixels, p.pixels - 1)])
    tables = random_model(2, np.random.default_rng(1)).tables(*nominal_focal(p), p)
    c = run_chip(d, f, l, ChipConfig(p, DP.replace(floor=()), tables))[0]
    assert c.sel.overflow and c.flags == 1 << FLAGS.index("overflow")
    assert frame_flags(c.frame, c.pcnn, c.sel, p) == c.flags


@pytest.mark.parametrize("stalls", [dict(), dict(in_gap=0.3, out_stall=0.4, sum_stall=0.5,
                                                  seed=5)])
def test_chip_matches_golden_on_malformed_streams(stalls):
    """Amaranth's simulator: every stage, the counter and the flags, bit for bit."""
    tables = _tables()
    d, f, l = _malformed(P24)
    want = run_chip(d, f, l, ChipConfig(P24, DP, tables))
    out, sums, _ = AmaranthSim("top", P24, dp=DP, tables=tables).run(d, f, l, len(want),
                                                                      **stalls)
    hw = split_results(out, sums, P24)
    assert len(hw) == len(want)
    for k, (h, c) in enumerate(zip(hw, want)):
        mm = frame_mismatches(h, c.frame, c.pcnn, c.sel, P24, c.parts, tables.n_layers, k)
        assert not any(mm.values()), f"frame {k}: {mm}"
    assert [h["flags"] for h in hw] == [c.flags for c in want]
    assert [h["frame"] for h in hw] == list(range(len(want)))


def test_host_reports_the_chip_stage():
    """Verilator through the host: the chip stage is reported, and it can fail (a golden
    counter that starts elsewhere shows as a chip-stage mismatch only)."""
    tables = _tables(2, 6)
    frames = mover_frames(12, 24, 4, 3)
    host = Host("verilator", P24, top="top", dp=DP, tables=tables, log=None)
    rep = host.run(frames, in_gap=0.2, out_stall=0.2, seed=1)
    assert rep.stages == STAGES["top"] and rep.mismatches == 0
    assert "chip" in rep.mismatches_by_stage
    h, (r, s, prt) = rep.frames[2].hw, rep.frames[2].ref
    f = run_chip(*beats_of(frames), ChipConfig(P24, DP, tables))[2].frame
    mm = frame_mismatches(h, f, r, s, P24, prt, tables.n_layers, index=3)
    assert mm["frame"] == 1 and mm["flags"] == 0 and mm["part"] == 0
    # the harness's summary times: one per frame, in order, the first after frame 0 went
    # through the PCNN engine, the last before the run ended
    at = rep.summary_at
    assert len(at) == len(frames) and all(b > a for a, b in zip(at, at[1:]))
    assert at[0] >= rep.frames[0].cycles["pcnn"] and at[-1] < rep.sim_cycles
    assert rep.steady_interval_cycles == (at[-1] - at[0]) / (len(at) - 1)
    assert rep.to_json()["fps_at_fmax"] is None   # no Fmax recorded at 24x12


def test_steady_interval_leaves_out_fill_and_drain():
    from golden.params import DEFAULT
    from sim.host import FrameReport, Report
    fr = [FrameReport(k, dict.fromkeys(STAGES["top"], 0), {"total": 100}, 1, True, 0, {}, None)
          for k in range(3)]
    rep = Report("verilator", DEFAULT, fr, 1.0, 1.0, 0.0, sim_cycles=900, top="top",
                 summary_at=[500, 580, 700])
    assert rep.steady_interval_cycles == 100 and rep.interval_cycles == 300
    assert rep.throughput_cycles == 100 and rep.slowest_interval_cycles == 120
    assert rep.to_json()["steady_interval_cycles_per_pixel"] == round(100 / DEFAULT.pixels, 3)
    rep.summary_at = None   # Icarus and Amaranth backends: the whole-run figure
    assert rep.steady_interval_cycles is None and rep.throughput_cycles == 300
    assert rep.slowest_interval_cycles is None


def test_chip_config_resolves_the_shipped_model():
    cfg = ChipConfig(P24).resolved()
    assert cfg.tables is not None and cfg.tables.n_layers >= 1
