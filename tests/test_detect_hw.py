"""The detection top (TempDiff -> PcnnEngine -> Select) against golden, bit for bit."""

import numpy as np
import pytest
from rtl import store_collisions
from scenes import framed_beats, mover_frames, random_frames, short_mover_frames

from golden.floor import NO_FLOOR
from golden.params import DEFAULT, DETECT_DEFAULT
from golden.select import detect_stream
from hw.detect import Detector, Select, TempDiff, flush_cycles
from hw.vsim import VerilatorSim
from sim.host import Host, beats_of, frame_mismatches, split_results
from sim.pysim import AmaranthSim

P24 = DEFAULT.replace(width=24, height=12)
DP = DETECT_DEFAULT.replace(min_area_cm2=0, max_area_cm2=0, thr=8, flat=8, max_segments=256,
                            floor=tuple([NO_FLOOR] * 9 + [2000] * 3))


def check(hw, want, params, dp):
    """Every pixel and summary field of the detection top against ``detect_stream``."""
    frames, refs, sels = want
    assert len(hw) == len(frames)
    for k, (h, f, r, s) in enumerate(zip(hw, frames, refs, sels)):
        mm = frame_mismatches(h, f, r, s, params)
        assert not any(mm.values()), f"frame {k}: {mm}"


def run_amaranth(params, dp, depth, first, last, n, **stalls):
    out, sums, _ = AmaranthSim("detect", params, dp=dp).run(depth, first, last, n, **stalls)
    return split_results(out, sums, params)


@pytest.mark.parametrize("stalls", [dict(), dict(in_gap=0.3, out_stall=0.4, sum_stall=0.5,
                                                  seed=4)])
def test_detector_matches_golden_amaranth(stalls):
    frames = mover_frames(12, 24, 5, 2) + random_frames(np.random.default_rng(1), 1, 12, 24)
    d, f, l = beats_of(frames)
    hw = run_amaranth(P24, DP, d, f, l, len(frames), **stalls)
    check(hw, detect_stream(d, f, l, P24, DP), P24, DP)
    assert hw[2]["person"].sum() > 0


@pytest.mark.parametrize("stalls", [dict(), dict(in_gap=0.3, out_stall=0.4, seed=5)])
def test_person_at_the_last_pixel_and_a_gate_on_row_0(stalls):
    """The person reaches the frame's last pixel, so the person count's last increment is still
    in flight as the frame ends (the summary must add it), and row 0 has a gate threshold of its
    own (its compare is made as the beat is registered), inside the wall's noise: pixel 0 of a
    frame is gated in some frames and not in others, where a stale row threshold (the last
    row's) would gate it in all. Both bit-exact with golden."""
    # the mover of a wider scene, cut to the frame's width: it ends against the right edge
    frames = [f[:, 7:] for f in mover_frames(12, 31, 14, 3, floor_rows=1, still_from=12,
                                             holes=0)]
    dp = DP.replace(floor=tuple([2990] + [NO_FLOOR] * 8 + [2000] * 3))
    d, f, l = beats_of(frames)
    want = detect_stream(d, f, l, P24, dp)
    assert sum(s.mask[-1, -1] for s in want[2]) >= 2
    ungated = detect_stream(d, f, l, P24, DP.replace(floor=(NO_FLOOR,) + dp.floor[1:]))
    assert any((a.seg != b.seg).any() for a, b in zip(want[1], ungated[1]))
    hw = run_amaranth(P24, dp, d, f, l, len(frames), **stalls)
    check(hw, want, P24, dp)


def test_floor_gate_row_threshold_follows_the_row():
    """The floor gate's threshold for the next pixel's row is a register, moved on at each row
    from a lookup of the row below made a cycle ahead: at every cycle it must be the table's
    entry for the row of the next pixel. Every row a threshold of its own (a stale one is
    seen), frames cut short and too long (a new frame starts the rows over) and stalls; the
    masks bit-exact with golden."""
    p = P24
    dp = DP.replace(floor=tuple(2100 + 40 * v for v in range(p.height)))
    good = mover_frames(12, 24, 5, 7, floor_rows=2)
    n = p.pixels
    d, f, l = framed_beats([(good[0], n, n - 1), (good[1], 50, 49), (good[2], n, None),
                            (good[3], n, n - 1), (good[4], n, n - 1)])
    want = detect_stream(d, f, l, p, dp)
    seen = {"cycles": 0, "rows": set()}

    def watch(dut):
        row_thr, py = dut._diff._row_thr, dut._diff._py

        async def bench(ctx):
            async for _, _, thr, y in ctx.tick().sample(row_thr, py):
                seen["cycles"] += 1
                if y < p.height:
                    assert thr == dp.floor[y], f"cycle {seen['cycles']}: row {y}, threshold " \
                        f"{thr}, not {dp.floor[y]}"
                    seen["rows"].add(y)
        return bench

    out, sums, _ = AmaranthSim("detect", p, dp=dp).run(d, f, l, len(want[0]), watch=watch,
                                                      in_gap=0.3, out_stall=0.3, seed=6)
    check(split_results(out, sums, p), want, p, dp)
    assert seen["cycles"] > 1000 and seen["rows"] == set(range(p.height))


def test_temporal_difference_full_flag_follows_its_count():
    """The temporal difference publishes up to two frames' E maps ahead of the selection; that
    both are taken is a register (``full``) kept beside the count, and the advance is built
    from it: at every cycle it must equal ``inflight == 2``. A slow output keeps the selection
    behind, so the count reaches 2 and comes back (a flag stuck at either value is seen), and
    the results are golden's."""
    p = P24
    good = mover_frames(12, 24, 7, 5)
    d, f, l = beats_of(good)
    want = detect_stream(d, f, l, p, DP)
    seen = {"cycles": 0, "full": 0, "falls": 0}

    def watch(dut):
        inflight, full = dut._diff._inflight, dut._diff._full

        async def bench(ctx):
            last = 0
            async for _, _, n, fl in ctx.tick().sample(inflight, full):
                seen["cycles"] += 1
                assert fl == (n == 2), f"cycle {seen['cycles']}: inflight {n}, full {fl}"
                seen["full"] += fl
                seen["falls"] += last and not fl
                last = fl
        return bench

    out, sums, _ = AmaranthSim("detect", p, dp=DP).run(d, f, l, len(want[0]), watch=watch,
                                                       in_gap=0.05, out_stall=0.7, seed=3)
    check(split_results(out, sums, p), want, p, DP)
    assert seen["cycles"] > 1000 and seen["full"] > 100 and seen["falls"] >= 2


def test_stores_without_rw_check_never_use_a_read_at_a_landing_write(monkeypatch):
    """Every frame-sized store of the detection top, and the selection's segment table, is
    built without Yosys' read-before-write emulation (``rw_check=False``, ``unchecked_memory``:
    a read at the address whose write lands in that cycle is undefined in the block RAMs).
    The temporal difference's and the engine's stores never issue such a read; the
    selection's do (its stages read whatever address they hold while idle, and the reads of a
    cell or table entry written in the last cycles are overridden by its forwarding), and
    those words must never be used: here they come back inverted (``POISON_COLLISIONS``), and
    the results must still be golden's. Frames back to back, cut short and too long, every
    frame a reference one, stalls on every stream."""
    watch, counts = store_collisions(monkeypatch, poison=True)
    p, dp = P24, DP.replace(ref_every=1)
    good = mover_frames(12, 24, 6, 8)
    n = p.pixels
    d, f, l = framed_beats([(good[0], n, n - 1), (good[1], 20, 19), (good[2], n, None),
                            (good[3], n, n - 1), (good[4], 1, 0), (good[5], n, n - 1)])
    want = detect_stream(d, f, l, p, dp)
    seen = {}

    def watch_all(dut):
        seen["never"] = [dut._diff._store, dut._pcnn._store]
        seen["select"] = list(dut._select._stores)
        return watch(dut)

    out, sums, _ = AmaranthSim("detect", p, dp=dp).run(d, f, l, len(want[0]), watch=watch_all,
                                                      in_gap=0.2, out_stall=0.3, seed=7)
    check(split_results(out, sums, p), want, p, dp)
    stores = [s for s in counts if not isinstance(s, str)]
    assert len(stores) == 5 and not any(s._rw_check for s in stores)
    assert sorted(set(counts) - set(stores)) == ["table"]
    assert min(c for _, c in counts.values()) > 1000
    never = [counts[s][0] for s in seen["never"]]
    assert never == [0, 0], f"reads issued at a landing write: {never}"
    # the poison was served (else the comparison above shows nothing): in the stores, and in
    # the segment table (a pixel two behind one of its segment reads the entry being written)
    assert sum(counts[s][0] for s in seen["select"]) > 0
    assert counts["table"][0] > 100


def test_bad_framing_is_followed():
    """Junk before `first`, `last` too early, `last` missing, `first` inside a frame: the
    temporal difference cuts the same frames as the engine and golden."""
    p = P24
    good = mover_frames(12, 24, 5, 7)
    n = p.pixels
    d, f, l = framed_beats([(700, 2), (good[0], n, n - 1), (good[1], 5, 4), (good[2], n, None),
                            (900, 3), (good[3], 30, None), (good[4], n, n - 1), (good[0], 1, 0),
                            (good[1], n, n - 1)])
    want = detect_stream(d, f, l, p, DP)
    assert [w.short for w in want[0]] == [False, True, False, True, False, True, False]
    hw = run_amaranth(p, DP, d, f, l, len(want[0]), in_gap=0.2, out_stall=0.3, seed=2)
    check(hw, want, p, DP)


def test_reference_frame_every_few_frames():
    """``ref_every = 3``: only every third frame since reset rewrites the store, padded short
    frames included; golden differs from the consecutive-frame rule on these beats, so a store
    rewritten every frame would fail."""
    p, dp = P24, DP.replace(ref_every=3)
    good = mover_frames(12, 24, 9, 6, step=1)
    n = p.pixels
    d, f, l = framed_beats([(good[0], n, n - 1), (good[1], n, n - 1), (good[2], 40, 39),
                            *[(g, n, n - 1) for g in good[3:]]])
    want = detect_stream(d, f, l, p, dp)
    other = detect_stream(d, f, l, p, DP.replace(ref_every=1))
    assert any(a.n_near != b.n_near for a, b in zip(want[2], other[2]))
    hw = run_amaranth(p, dp, d, f, l, len(want[0]), in_gap=0.2, out_stall=0.3, seed=3)
    check(hw, want, p, dp)


def test_tall_test_for_new_seeds():
    """Once the person (the tall block) is found, a short mover near the floor is not a seed;
    with nothing tall at all the first seed still starts a person (nobody found yet), and the
    person stays found (its kept pixels). Golden says so; the hardware follows."""
    p = DEFAULT.replace(width=32, height=12)
    frames = short_mover_frames(12, 32, 7, 2)
    d, f, l = beats_of(frames)
    short = np.zeros((12, 32), bool)
    short[:, 22:] = True
    nothing = [(255, 0)] * 12
    runs = {
        "top": DP.replace(tall=tuple([(200, 240)] * 4 + nothing[4:])),
        # the short block's top row (stimulus about 202) alone: its first pixels are tall
        "row6": DP.replace(tall=tuple(nothing[:6] + [(190, 215)] + nothing[7:])),
        # nothing tall and no carry: the person stays a seed by its kept pixels
        "none": DP.replace(tall=tuple(nothing), carry=False),
        "all": DP.replace(tall=tuple([(1, 255)] * 12)),
    }
    masks = {}
    for name, dp in runs.items():
        want = detect_stream(d, f, l, p, dp)
        masks[name] = [s.mask for s in want[2]]
        hw = run_amaranth(p, dp, d, f, l, len(frames), in_gap=0.2, out_stall=0.3, seed=7)
        check(hw, want, p, dp)
    assert not any((m & short).any() for m in masks["top"] + masks["none"])
    assert any((m & short).any() for m in masks["all"])
    assert any((m & short).any() for m in masks["row6"])
    assert all(m.sum() >= 30 for m in masks["none"][1:])
    with pytest.raises(ValueError, match="tall table"):
        Select(p, DP.replace(tall=((1, 255),)))


def test_segment_overflow_is_flagged():
    """More segments than numbers: the rest are reported as no segment and never the person."""
    p = DEFAULT.replace(width=32, height=20)
    dp = DP.replace(floor=())
    rng = np.random.default_rng(5)
    # isolated pixels at distinct depths: hundreds of one-pixel segments
    frames = []
    for _ in range(2):
        d = np.zeros((20, 32), np.uint16)
        d[::2, ::2] = rng.integers(800, 4000, (10, 16))
        d[1::2, 1::2] = rng.integers(800, 4000, (10, 16))
        frames.append(d)
    b = beats_of(frames)
    want = detect_stream(*b, p, dp)
    assert want[2][0].overflow
    check(run_amaranth(p, dp, *b, len(frames)), want, p, dp)


def test_selection_number_flags_follow_their_values():
    """The selection keeps, beside the next segment number, whether it is one (``numbered``:
    ``next_id < NONE``, false once the numbers run out), and adds up a numberless pixel's code
    (``NONE + T``) a stage early, and decides a pixel's table update from such flags: at every
    cycle each must equal what it stands for (the update: a valid pixel of a segment whose
    code is a number). A frame with more segments than numbers (the flag falls), one with a
    few (it comes back), and another with too many; the results golden's."""
    p = DEFAULT.replace(width=32, height=20)
    dp = DP.replace(floor=(), max_segments=64)
    none = dp.max_segments - 1
    rng = np.random.default_rng(8)
    frames = []
    for k in range(3):
        d = np.zeros((20, 32), np.uint16)
        if k == 1:
            d[:] = 2000
            d[5:12, 8:20] = 1500
        else:
            d[::2, ::2] = rng.integers(800, 4000, (10, 16))
            d[1::2, 1::2] = rng.integers(800, 4000, (10, 16))
        frames.append(d)
    b = beats_of(frames)
    want = detect_stream(*b, p, dp)
    assert [w.overflow for w in want[2]] == [True, False, True]
    seen = {"cycles": 0, "off": 0, "back": 0, "upd": 0}

    def watch(dut):
        sel = dut._select

        async def bench(ctx):
            was_off = False
            async for _, _, nid, num, code, t3, v3, none3, cid3, upd3 in ctx.tick().sample(
                    sel._next_id, sel._numbered, sel._code_t, sel._s3["t"], sel._s3["v"],
                    sel._none3, sel._cid3, sel._upd3):
                seen["cycles"] += 1
                c = seen["cycles"]
                assert num == (nid < none), f"cycle {c}: next_id {nid}, flag {num}"
                assert code == none + t3, f"cycle {c}: code {code}, T {t3}"
                assert upd3 == (v3 and not none3 and cid3 < none), f"cycle {c}: update {upd3}"
                seen["upd"] += upd3
                seen["off"] += not num
                seen["back"] += was_off and num
                was_off = not num
        return bench

    out, sums, _ = AmaranthSim("detect", p, dp=dp).run(*b, len(frames), watch=watch,
                                                       in_gap=0.1, out_stall=0.2, seed=5)
    check(split_results(out, sums, p), want, p, dp)
    assert seen["cycles"] > 1000 and seen["off"] > 100 and seen["back"] >= 1
    assert seen["upd"] > 100


def test_components_check_their_parameters():
    with pytest.raises(TypeError):
        TempDiff(P24, "nope")
    with pytest.raises(ValueError):
        Select(P24, DP.replace(rule="paper"))
    with pytest.raises(ValueError):
        Detector(P24, DP.replace(floor=(1, 2, 3)))
    assert flush_cycles(P24) == 24 + 1 + 3 + 4


def test_detector_verilator_many_frames_with_stalls():
    """Verilator, 40 frames of a mover that stops, random stalls: bit-exact throughout."""
    frames = mover_frames(12, 24, 40, 11, still_from=6)
    d, f, l = beats_of(frames)
    sim = VerilatorSim("detect", P24, dp=DP, log=None)
    out, sums, _ = sim.run(d, f, l, len(frames), in_gap=0.25, out_stall=0.35, sum_stall=0.3,
                           seed=8)
    check(split_results(out, sums, P24), detect_stream(d, f, l, P24, DP), P24, DP)


def test_host_reports_a_mismatch_when_golden_disagrees():
    """The comparison can fail: golden with another threshold than the built hardware."""
    frames = mover_frames(12, 24, 4, 3)
    host = Host("verilator", P24, top="detect", dp=DP, log=None)
    rep = host.run(frames)
    assert rep.mismatches == 0 and rep.mismatches_by_stage == {"pcnn": 0, "detect": 0}
    host.dp = DP.replace(min_overlap=200)   # no segment of these frames has 200 arrivals
    rep = host.run(frames)
    assert rep.mismatches_by_stage["detect"] > 0 and rep.mismatches_by_stage["pcnn"] == 0
