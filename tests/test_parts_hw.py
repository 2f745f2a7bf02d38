"""The body-part top (detection -> summed-area table -> feature bins -> leaf ROM) against
golden, bit for bit: every pixel's part and weight, the scale, the cycle count."""

import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from amaranth.sim import Simulator
from rtl import store_collisions
from scenes import framed_beats, mover_frames, random_frames
from test_detect_hw import DP, P24
from test_parts_golden import random_model

from golden.features import nominal_focal
from golden.floor import NO_FLOOR
from golden.params import DEFAULT, DETECT_DEFAULT
from golden.select import detect_stream, gate
from golden.tree import (
    SCAN_QUEUE,
    Model,
    bbox_roi,
    classify,
    parts_cycles,
    scan_schedule,
    steps_per_pixel,
)
from hw.parts import Parts, PartsTop, SatStore
from hw.vsim import VerilatorSim
from sim.host import Host, beats_of, frame_mismatches, split_results
from sim.pysim import AmaranthSim


def golden_parts(depth, first, last, params, dp, tables):
    """Golden's detection of a stream of beats and the part stage's result of each frame."""
    frames, refs, sels = detect_stream(depth, first, last, params, dp)
    return frames, refs, sels, [classify(gate(f.depth, dp), s.mask, tables, params)
                                for f, s in zip(frames, sels)]


def check(hw, depth, first, last, params, dp, tables):
    frames, refs, sels, parts = golden_parts(depth, first, last, params, dp, tables)
    assert len(hw) == len(frames)
    labelled = 0
    for k, (h, f, r, s, g) in enumerate(zip(hw, frames, refs, sels, parts)):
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


def test_person_in_the_frame_corner_clamps_the_boxes():
    """A person reaching the frame's last row and last column: boxes around those pixels run
    off the frame and are clamped to the table's last row and column, which then differ from
    the row and column before them (elsewhere the masked map's edges are 0, so a clamp one row
    or column short would go unseen). Bit-exact with golden."""
    frames = [f[:, 7:] for f in mover_frames(12, 31, 16, 3, floor_rows=1, still_from=12,
                                             holes=0)]
    dp = DP.replace(floor=tuple([NO_FLOOR] * 12))
    d, f, l = beats_of(frames)
    sels = detect_stream(d, f, l, P24, dp)[2]
    assert sum(int(s.mask[-1].any() and s.mask[:, -1].any()) for s in sels) >= 3
    model = random_model(2, np.random.default_rng(2))
    tables = model.tables(*nominal_focal(P24), P24)
    out, sums, _ = AmaranthSim("parts", P24, dp=dp, tables=tables).run(d, f, l, len(frames),
                                                                        out_stall=0.2, seed=1)
    assert check(split_results(out, sums, P24), d, f, l, P24, dp, tables) > 100


@pytest.mark.parametrize("top", ["detect", "parts"])
def test_selection_emit_advance_copies_agree_every_cycle(top):
    """The selection's emit advance is built in copies (one per group of its registers and of
    the cell store's banks), each reading complement twins of some of its registers so that
    Yosys keeps them apart: at every cycle they must all be equal, and each bank group's
    enable must be "not emitting, or advance". One emit pass (the detection top) and two (the
    body-part top: the part stage's pass, then the output's), under backpressure on both.
    The twins must be their registers' complements at every cycle too (a twin left stale is
    harmless only while the readies it chooses between agree)."""
    model = random_model(2, np.random.default_rng(2))
    tables = model.tables(*nominal_focal(P24), P24)
    seen = {"cycles": 0, "stalled": 0, "adv": set()}

    def watch(dut):
        sel = dut._select if top == "detect" else dut._detect._select
        n = len(sel._cell_en)

        async def bench(ctx):
            twins = [v for pair in sel._twins for v in pair]
            async for _, _, *vals in ctx.tick().sample(*sel._eadvs, sel._cell_en, sel._emitting,
                                                       *twins):
                *copies, en, emitting = vals[:-len(twins)]
                tw = vals[-len(twins):]
                seen["cycles"] += 1
                assert all(r != n for r, n in zip(tw[::2], tw[1::2])), \
                    f"cycle {seen['cycles']}: twins {tw}"
                # at once: a wrong copy can stall the pipeline for good
                assert len(set(copies)) == 1, f"cycle {seen['cycles']}: copies {copies}"
                want = (1 - emitting) | copies[0]
                assert en == want * ((1 << n) - 1), f"cycle {seen['cycles']}: bank enables " \
                    f"{en:0{n}b}, advance {copies[0]}, emitting {emitting}"
                seen["stalled"] += emitting and not copies[0]
                seen["adv"].add(copies[0])
        return bench

    frames = mover_frames(12, 24, 4, 2) + random_frames(np.random.default_rng(1), 1, 12, 24)
    d, f, l = beats_of(frames)
    out, sums, _ = AmaranthSim(top, P24, dp=DP, tables=tables).run(
        d, f, l, len(frames), watch=watch, in_gap=0.2, out_stall=0.5, seed=3)
    if top == "parts":
        check(split_results(out, sums, P24), d, f, l, P24, DP, tables)
    assert seen["cycles"] > 1000 and seen["stalled"] > 100 and seen["adv"] == {0, 1}


def test_scan_move_copies_and_flags_agree_every_cycle(monkeypatch):
    """The part stage's scan decides from registers: ``in_scan`` (state is SCAN), ``q_any``
    and ``q_room`` (the queue's count is not 0, not full) and ``last_step`` (stepping, and
    ``j`` is the last step) are kept beside what they stand for, and its move is built in
    copies that read complement twins. At every cycle each flag must equal what it stands
    for, the twins their registers' complements, and the copies each other. A 3-entry label
    FIFO and a stalled output make the scan wait (frozen) often, and a six-layer tree keeps
    the queue full at times."""
    import hw.parts
    monkeypatch.setattr(hw.parts, "FIFO_DEPTH", 3)
    model = random_model(6, np.random.default_rng(4))
    tables = model.tables(*nominal_focal(P24), P24)
    seen = {"cycles": 0, "moved": set(), "full": 0, "last": 0}

    def watch(dut):
        sc = dut._parts._scan
        steps = dut._parts.steps
        names = ["in_scan", "state", "last_step", "stepping", "j", "q_cnt", "q_any", "q_room"]
        twins = [v for pair in sc["twins"] for v in pair]

        async def bench(ctx):
            async for _, _, *vals in ctx.tick().sample(*sc["moves"], *twins,
                                                       *(sc[n] for n in names)):
                seen["cycles"] += 1
                c = seen["cycles"]
                copies = vals[:len(sc["moves"])]
                tw = vals[len(copies):len(copies) + len(twins)]
                v = dict(zip(names, vals[len(copies) + len(twins):]))
                # at once: a wrong flag can stop the scan for good
                assert all(r != n for r, n in zip(tw[::2], tw[1::2])), f"cycle {c}: twins {tw}"
                assert len(set(copies)) == 1, f"cycle {c}: move copies {copies}"
                assert v["in_scan"] == (v["state"] == sc["SCAN"]), f"cycle {c}: {v}"
                assert v["q_any"] == (v["q_cnt"] != 0), f"cycle {c}: {v}"
                assert v["q_room"] == (v["q_cnt"] != hw.parts.SCAN_QUEUE), f"cycle {c}: {v}"
                assert v["last_step"] == (v["stepping"] and v["j"] == steps - 1), \
                    f"cycle {c}: {v}"
                seen["moved"].add(copies[0])
                seen["full"] += not v["q_room"]
                seen["last"] += v["last_step"]
        return bench

    frames = mover_frames(12, 24, 6, 5) + random_frames(np.random.default_rng(7), 1, 12, 24)
    d, f, l = beats_of(frames)
    out, sums, _ = AmaranthSim("parts", P24, dp=DP, tables=tables).run(
        d, f, l, len(frames), watch=watch, in_gap=0.2, out_stall=0.5, seed=5)
    check(split_results(out, sums, P24), d, f, l, P24, DP, tables)
    assert seen["cycles"] > 1000 and seen["moved"] == {0, 1}
    assert seen["full"] > 10 and seen["last"] > 10, seen


def test_parts_top_with_reads_at_landing_writes_poisoned(monkeypatch):
    """The body-part top (the selection's two emit passes, the part stage behind the first)
    with every read that meets a landing write in a store or memory built without Yosys'
    read-before-write emulation (the selection's segment table, the part stage's ROI map)
    served inverted (``POISON_COLLISIONS``): the results must
    still be golden's, and such reads must have been served."""
    watch, counts = store_collisions(monkeypatch, poison=True)
    model = random_model(3, np.random.default_rng(5))
    tables = model.tables(*nominal_focal(P24), P24)
    frames = mover_frames(12, 24, 6, 9) + random_frames(np.random.default_rng(3), 1, 12, 24)
    d, f, l = beats_of(frames)
    out, sums, _ = AmaranthSim("parts", P24, dp=DP, tables=tables).run(
        d, f, l, len(frames), watch=watch, in_gap=0.2, out_stall=0.4, seed=4)
    check(split_results(out, sums, P24), d, f, l, P24, DP, tables)
    stores = [s for s in counts if not isinstance(s, str)]
    assert stores and not any(s._rw_check for s in stores)
    assert sorted(set(counts) - set(stores)) == ["roi", "table"]
    assert sum(h for h, _ in counts.values()) > 0
    # the ROI map: the build writes it where the scan's idle read address points
    assert counts["roi"][0] > 0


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


def test_parts_top_full_label_fifo_amaranth(monkeypatch):
    """The label FIFO full: at 12x24 a frame's ROI never fills the 1024-entry FIFO, so here it
    holds 3 labels and the chip's output stalls often. The scan must wait for room: a pixel
    started into a full FIFO loses its label and the frame never ends (a TimeoutError within
    ``max_cycles``; a good run takes about 6900 cycles), and the wait must count as a stall
    (``check`` compares the busy cycles with golden's). The totals are those of a 1024-entry
    FIFO (the output's pace sets them), so only the bound and the comparison see the FIFO."""
    import hw.parts
    monkeypatch.setattr(hw.parts, "FIFO_DEPTH", 3)
    model = random_model(2, np.random.default_rng(6))
    tables = model.tables(*nominal_focal(P24), P24)
    frames = mover_frames(12, 24, 4, 5)
    d, f, l = beats_of(frames)
    out, sums, info = AmaranthSim("parts", P24, dp=DP, tables=tables).run(
        d, f, l, len(frames), out_stall=0.7, seed=2, max_cycles=20000)
    assert check(split_results(out, sums, P24), d, f, l, P24, DP, tables) > 100
    assert int(np.sum(sums["p_stalls"])) > 50


def test_parts_cycles_long_tail_amaranth():
    """A long arm held out (12 x 48 frames, a one-layer tree): the scan goes on well past the
    last ROI pixel, so the frame's end waits for the scan to leave the bounding box, not for
    the last pixel's results."""
    p48 = P24.replace(width=48)
    model = random_model(1, np.random.default_rng(3))
    tables = model.tables(*nominal_focal(p48), p48)
    frames = mover_frames(12, 48, 3, 3, arm=40)
    d, f, l = beats_of(frames)
    out, sums, _ = AmaranthSim("parts", p48, dp=DP, tables=tables).run(d, f, l, len(frames))
    check(split_results(out, sums, p48), d, f, l, p48, DP, tables)
    ends = [scan_schedule(bbox_roi(g), steps_per_pixel(1))
            for g in golden_parts(d, f, l, p48, DP, tables)[3] if g.roi_pixels]
    assert ends and all(scan_end > results_end for scan_end, results_end in ends)


def test_parts_scan_queue_amaranth(monkeypatch):
    """The scan ahead of the stepper: a one-layer tree (3 steps a pixel) and an arm held out,
    so that the queue of found ROI pixels fills and empties, with stalls on every stream.
    Golden's cycles for a queue one shorter or one longer differ on these frames, so the
    comparison sees the queue's depth and when the scan waits for it."""
    import golden.tree
    model = random_model(1, np.random.default_rng(4))
    tables = model.tables(*nominal_focal(P24), P24)
    frames = mover_frames(12, 24, 4, 3, arm=19)
    d, f, l = beats_of(frames)
    res = golden_parts(d, f, l, P24, DP, tables)[3]
    base = [parts_cycles(g, 1, P24) for g in res]
    for qd in (SCAN_QUEUE - 1, SCAN_QUEUE + 1):
        monkeypatch.setattr(golden.tree, "SCAN_QUEUE", qd)
        assert [parts_cycles(g, 1, P24) for g in res] != base, qd
    monkeypatch.undo()
    out, sums, _ = AmaranthSim("parts", P24, dp=DP, tables=tables).run(
        d, f, l, len(frames), in_gap=0.2, out_stall=0.3, sum_stall=0.3, seed=5)
    assert check(split_results(out, sums, P24), d, f, l, P24, DP, tables) > 100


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


def _sat_program(rng, depth, width, n=600):
    """Random cycles for :class:`SatStore`: runs of writes (port B reading meanwhile, as the
    table's build reads the row above) and runs of reads on all four ports."""
    prog = []
    while len(prog) < n:
        write = rng.random() < 0.4
        for _ in range(int(rng.integers(1, 30))):
            a, b, c, d = (int(v) for v in rng.integers(0, depth, 4))
            prog.append((a, int(rng.integers(0, 1 << width)) if write else 0, int(write),
                         b, c, d))
    return prog[:n]


def _sat_check(prog, outs, depth):
    """Each read presented in cycle k comes out LATENCY cycles later with every write
    presented before k (port C is not defined after a writing cycle). Returns reads checked."""
    mem = [0] * depth
    checked = 0
    for k, (a, wd, we, b, c, d) in enumerate(prog):
        if k + SatStore.LATENCY < len(outs):
            got = outs[k + SatStore.LATENCY]
            want = {"a": None if we else mem[a], "b": mem[b], "c": None if we else mem[c],
                    "d": mem[d]}
            for n, v in want.items():
                if v is not None:
                    assert got[n] == v, f"cycle {k}, port {n}: {got[n]} != {v}"
                    checked += 1
        if we:
            mem[a] = wd
    return checked


@pytest.mark.parametrize("depth, bank_depth", [(300, 64), (2048 + 700, 2048)])
def test_sat_store_four_ports_behavioural(depth, bank_depth):
    dut = SatStore(20, depth, bank_depth=bank_depth)
    prog = _sat_program(np.random.default_rng(2), depth, 20)
    outs = []

    async def bench(ctx):
        for a, wd, we, b, c, d in prog:
            for sig, v in ((dut.a_addr, a), (dut.a_wdata, wd), (dut.a_we, we), (dut.b_addr, b),
                           (dut.c_addr, c), (dut.d_addr, d)):
                ctx.set(sig, v)
            outs.append({n: ctx.get(getattr(dut, f"{n}_data")) for n in "abcd"})
            await ctx.tick()

    sim = Simulator(dut)
    sim.add_clock(1e-8)
    sim.add_testbench(bench)
    sim.run()
    assert _sat_check(prog, outs, depth) > 1000


@pytest.mark.skipif(shutil.which("iverilog") is None, reason="needs Icarus Verilog")
@pytest.mark.parametrize("depth, bank_depth, width", [(2048 + 700, 2048, 23), (1500, 1024, 20)])
def test_sat_store_four_ports_ecp5_primitives(tmp_path, depth, bank_depth, width):
    """The ECP5 build's table (DP16KD primitives, x9 and x18 banks) in Icarus with a
    behavioural DP16KD model (tests/models/dp16kd.v), against the same rule."""
    from amaranth.back import verilog

    from hw.synth import ECP5
    dut = SatStore(width, depth, bank_depth=bank_depth)
    v = verilog.convert(dut, name="sat", platform=ECP5, emit_src=False)
    assert "DP16KD" in v
    (tmp_path / "sat.v").write_text(v)
    prog = _sat_program(np.random.default_rng(3), depth, width)
    (tmp_path / "prog.hex").write_text("".join(
        f"{a:05x}{wd:08x}{we:01x}{b:05x}{c:05x}{d:05x}\n" for a, wd, we, b, c, d in prog))
    n = len(prog)
    ab = (depth - 1).bit_length()
    (tmp_path / "tb.v").write_text(f"""
module tb;
  reg clk = 0, rst = 0;
  reg [115:0] prog [0:{n - 1}];
  integer k = 0, f;
  wire [115:0] p = prog[k];
  wire [{width - 1}:0] qa, qb, qc, qd;
  sat dut(.clk(clk), .rst(rst), .a_addr(p[{96 + ab - 1}:96]), .a_wdata(p[{64 + width - 1}:64]),
          .a_we(p[60]), .b_addr(p[{40 + ab - 1}:40]), .c_addr(p[{20 + ab - 1}:20]),
          .d_addr(p[{ab - 1}:0]), .a_data(qa), .b_data(qb), .c_data(qc), .d_data(qd));
  initial begin
    $readmemh("prog.hex", prog);
    f = $fopen("out.txt", "w");
    // a reset pulse before the first clock: an event on every combinational block's input
    // (Icarus evaluates a block from Yosys' Verilog only when an input changes)
    rst = 1;
    #1 rst = 0;
    for (k = 0; k < {n}; k = k + 1) begin
      #1 $fwrite(f, "%0d %0d %0d %0d\\n", qa, qb, qc, qd);
      #4 clk = 1;
      #5 clk = 0;
    end
    $fclose(f);
    $finish;
  end
endmodule
""")
    model = Path(__file__).parent / "models" / "dp16kd.v"
    subprocess.run(["iverilog", "-g2012", "-o", "sim.vvp", "tb.v", "sat.v", str(model)],
                   cwd=tmp_path, check=True, capture_output=True)
    subprocess.run(["vvp", "-n", "sim.vvp"], cwd=tmp_path, check=True, capture_output=True)
    outs = [dict(zip("abcd", map(int, line.split())))
            for line in (tmp_path / "out.txt").read_text().splitlines()]
    assert len(outs) == n
    assert _sat_check(prog, outs, depth) > 1000


def test_parts_checks_its_tables():
    with pytest.raises(TypeError):
        Parts("nope", P24)
    tables = random_model(1, np.random.default_rng(0)).tables(*nominal_focal(P24), P24)
    with pytest.raises(ValueError):
        PartsTop(tables, P24, DP.replace(floor=(1, 2)))
    p = Parts(tables, P24)
    p._MustUse__silence = True          # built only to read its step count
    assert p.steps == 3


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
