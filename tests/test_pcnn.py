"""PCNN stage: golden model properties, golden routines against each other, and the Amaranth
engine against golden under input gaps and output stalls."""

import numpy as np
import pytest
from rtl import beats_of, rtl_pcnn, rtl_pcnn_stream, store_collisions
from scenes import edge_frames, framed_beats, random_frames, spiral_frame

from golden import pcnn
from golden.params import DEFAULT, PcnnParams
from hw.pcnn import PcnnEngine
from sim.host import split_results
from sim.pysim import AmaranthSim

SMALL = PcnnParams(width=20, height=9)


# ---------------------------------------------------------------- golden: building blocks

def test_stimulus_mapping():
    p = DEFAULT
    d = np.array([[0, 1, p.near_mm, p.near_mm + 31, p.near_mm + 32, 60000]], dtype=np.uint16)
    assert pcnn.stimulus(d, p).tolist() == [[0, 255, 255, 255, 254, 1]]
    ramp = np.arange(1, 65536, 7, dtype=np.uint16).reshape(1, -1)
    s = pcnn.stimulus(ramp, p).astype(int)
    assert (np.diff(s) <= 0).all() and s.min() == 1, "nearness must fall with depth, never 0"


def test_first_times_match_the_ramp():
    p = DEFAULT.replace(delta=5, n_iter=40, beta=17)
    s = np.arange(256)
    t0, t1 = pcnn.first_times(s, p)
    for v in range(256):
        fires = [n for n in range(p.n_iter) if v > 0 and v >= p.theta(n)]
        links = [n for n in range(p.n_iter) if v > 0 and v + p.beta >= p.theta(n)]
        assert t0[v] == (fires[0] if fires else p.never)
        assert t1[v] == (links[0] if links else p.never)


def test_literal_hand_case():
    # A near pixel fires at n=0 and captures its similar neighbour (which alone would fire at
    # n=1) but not the dissimilar one; the far pixel fires on its own later.
    p = PcnnParams(width=3, height=3, theta0=255, delta=8, n_iter=32, beta=10, tau=3)
    s = np.array([[255, 252, 200],
                  [0, 0, 0],
                  [0, 0, 100]])
    t = pcnn.literal(s, p)
    assert t[0].tolist() == [0, 0, 7]
    assert t[2, 2] == 20 and (t[1] == p.never).all()
    seg = pcnn.segments(t, s, p)
    assert seg[0].tolist() == [0, 0, 2] and seg[2, 2] == 8 and (seg[1] == p.no_segment).all()


def test_segments_are_canonical():
    rng = np.random.default_rng(5)
    for d in random_frames(rng, 20, 20, 24):
        p = DEFAULT.replace(width=24, height=20)
        s = pcnn.stimulus(d, p)
        t = pcnn.literal(s, p)
        seg = pcnn.segments(t, s, p)
        flat = seg.ravel()
        fired = t.ravel() < p.never
        assert (flat[~fired] == p.no_segment).all()
        ids = np.unique(flat[fired])
        # Each id names a pixel of its own segment, and it is the smallest index there.
        assert (flat[ids] == ids).all()
        for i in ids[:50]:
            assert np.flatnonzero(flat == i).min() == i
        # Linked neighbours share the id; within a segment all fired together.
        for i in ids:
            assert len(np.unique(t.ravel()[flat == i])) == 1


def test_check_depth_rejects_bad_frames():
    p = SMALL
    good = np.zeros((p.height, p.width), dtype=np.uint16)
    assert pcnn.check_depth(good, p) is good
    assert pcnn.check_depth(good.astype(np.int32), p).dtype == np.uint16
    bad = {
        "shape": np.zeros((p.width, p.height), dtype=np.uint16),
        "NaN": np.full((p.height, p.width), np.nan),
        "dtype float": np.zeros((p.height, p.width), dtype=np.float32),
        "negative": np.full((p.height, p.width), -3, dtype=np.int32),
        "above 65535": np.full((p.height, p.width), 70000, dtype=np.int64),
        "numpy array": [[0] * p.width] * p.height,
    }
    for what, frame in bad.items():
        with pytest.raises(pcnn.FrameError, match=what):
            pcnn.check_depth(frame, p)


# ---------------------------------------------------------------- golden: routines agree

def _param_variants(rng, n, base):
    for _ in range(n):
        delta = int(rng.integers(1, 12))
        yield base.replace(beta=int(rng.integers(0, 60)), tau=int(rng.integers(0, 8)),
                           delta=delta, n_iter=min(63, 254 // delta + 1))


@pytest.mark.parametrize("shape", [(3, 3), (9, 12), (16, 5)])
def test_literal_network_equals_relaxation(shape):
    """The sweep model's fixed point is the literal network's firing-time map, and its labels
    are the canonical segments, on random and structured frames with varied parameters."""
    h, w = shape
    rng = np.random.default_rng(h * 100 + w)
    base = DEFAULT.replace(width=w, height=h)
    frames = random_frames(rng, 40, h, w) + list(edge_frames(h, w, base).values())
    for d, p in zip(frames, _param_variants(rng, len(frames), base)):
        s = pcnn.stimulus(d, p)
        t = pcnn.literal(s, p)
        tr, lr, sweeps, converged = pcnn.relax(s, p)
        assert converged
        assert np.array_equal(t, tr)
        assert np.array_equal(pcnn.segments(t, s, p),
                              np.where(tr < p.never, lr, p.no_segment))


def _naive_relax(s, p):
    """Pixel-by-pixel transcription of the hardware's sweeps, for checking the vectorised
    model (which resolves the row's left-neighbour chain with prefix scans)."""
    h, w = s.shape
    t0, t1 = pcnn.first_times(s, p)
    t = t0.astype(int).tolist()
    lab = [[y * w + x for x in range(w)] for y in range(h)]
    labels_valid = True
    dirs = [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)]
    for k in range(1, p.max_sweeps + 1):
        if not labels_valid:
            lab = [[y * w + x for x in range(w)] for y in range(h)]
        order = [(y, x) for y in range(h) for x in range(w)]
        if k % 2 == 0:
            order.reverse()
        ch_t = ch_l = False
        for y, x in order:
            best_t = p.never
            best_l = lab[y][x]
            for dy, dx in dirs:
                yy, xx = y + dy, x + dx
                if not (0 <= yy < h and 0 <= xx < w):
                    continue
                a, b = int(s[y, x]), int(s[yy, xx])
                if a == 0 or b == 0 or abs(a - b) > p.tau:
                    continue
                best_t = min(best_t, t[yy][xx])
                if t[y][x] < p.never and t[yy][xx] == t[y][x]:
                    best_l = min(best_l, lab[yy][xx])
            nt = min(int(t0[y, x]), max(int(t1[y, x]), best_t))
            ch_t |= nt != t[y][x]
            ch_l |= best_l != lab[y][x]
            t[y][x], lab[y][x] = nt, best_l
        if labels_valid and not ch_t and not ch_l:
            return np.array(t), np.array(lab), k, True
        labels_valid = not ch_t
    return np.array(t), np.array(lab), p.max_sweeps, False


def test_sweep_model_matches_pixel_by_pixel_transcription():
    rng = np.random.default_rng(11)
    base = DEFAULT.replace(width=10, height=7)
    frames = random_frames(rng, 25, 7, 10) + list(edge_frames(7, 10, base).values())
    for i, (d, p) in enumerate(zip(frames, _param_variants(rng, len(frames), base))):
        # Some runs stop early, so the non-converged state is checked too.
        p = p.replace(max_sweeps=[2, 3, 64][i % 3])
        s = pcnn.stimulus(d, p)
        got = pcnn.relax(s, p)
        want = _naive_relax(s, p)
        assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
        assert got[2:] == want[2:]


def test_spiral_needs_many_sweeps():
    p = DEFAULT.replace(width=15, height=15)
    d = spiral_frame(15, 15, p)
    r = pcnn.ref_pcnn(d, p)
    assert r.converged and r.sweeps > 8
    path = d > 0
    assert len(np.unique(r.t[path])) == 1, "the whole corridor fires with its nearer end"
    assert (r.seg[path] == 0).all()
    short = pcnn.ref_pcnn(d, p.replace(max_sweeps=4))
    assert not short.converged and short.sweeps == 4


def test_frame_cycles():
    p = SMALL
    lag = p.width // 2 + 12
    assert pcnn.pipeline_lag(p) == lag
    ingest = p.pixels + lag + 1 + 2     # the one-group queue, then settle and decide
    sweep = p.pixels // 2 + lag + 2
    assert pcnn.frame_cycles(3, p) == ingest + 2 * sweep


# ---------------------------------------------------------------- golden: stream framing

def test_split_stream_rules():
    p = PcnnParams(width=3, height=3)
    good = np.arange(1, 10, dtype=np.uint16) * 100
    beats = []

    def put(depths, first_at=0, last_at=None):
        for k, v in enumerate(depths):
            beats.append((v, k == first_at, k == last_at))

    put([7, 7], first_at=None)               # junk before the first frame: dropped
    put(good, last_at=8)                      # good
    put(good[:4], last_at=3)                  # short: `last` too early
    put(good, last_at=None)                   # long: no `last` ...
    put([5, 5, 5], first_at=None)             # ... and its tail is dropped
    put(good[:2], last_at=None)               # short: a new `first` arrives
    put(good, last_at=8)                      # good
    put(good[:5], last_at=None)               # open at the end: not a frame yet
    d, f, l = (np.array(x) for x in zip(*beats))
    frames = pcnn.split_stream(d, f, l, p)
    assert [(fr.short, fr.long, fr.dropped) for fr in frames] == [
        (False, False, 2), (True, False, 0), (False, True, 0), (True, False, 3),
        (False, False, 0)]
    assert frames[1].depth.ravel().tolist() == [100, 200, 300, 400, 0, 0, 0, 0, 0]
    assert frames[3].depth.ravel()[:3].tolist() == [100, 200, 0]
    assert np.array_equal(frames[4].depth.ravel(), good)


# ---------------------------------------------------------------- hardware against golden

STALLS = {
    "none": {},
    "gaps": {"in_gap": 0.4},
    "backpressure": {"out_stall": 0.4},
    "both": {"in_gap": 0.3, "out_stall": 0.5, "sum_stall": 0.7},
}


def _stalls(name, seed):
    return dict(STALLS[name], seed=seed)


def _check(out, frames, p, stalls_name):
    for got, d in zip(out, frames):
        ref = pcnn.ref_pcnn(d, p)
        assert np.array_equal(got["t"], ref.t)
        assert np.array_equal(got["seg"], ref.seg)
        assert (got["sweeps"], got["converged"]) == (ref.sweeps, int(ref.converged))
        assert got["cycles"] - got["stalls"] == ref.cycles
        if stalls_name == "none":
            assert got["stalls"] == 0
        assert (got["short"], got["long"], got["dropped"]) == (0, 0, 0)


@pytest.mark.parametrize("stalls", list(STALLS))
@pytest.mark.parametrize("case", list(edge_frames(SMALL.height, SMALL.width, SMALL)))
def test_engine_edge_cases(case, stalls):
    p = SMALL
    d = edge_frames(p.height, p.width, p)[case]
    out = rtl_pcnn(p, [d], **_stalls(stalls, 17))
    _check(out, [d], p, stalls)


@pytest.mark.parametrize("stalls", list(STALLS))
def test_engine_random_frames_back_to_back(stalls):
    p = SMALL
    rng = np.random.default_rng(3)
    frames = random_frames(rng, 4, p.height, p.width)
    out = rtl_pcnn(p, frames, **_stalls(stalls, 5))
    _check(out, frames, p, stalls)


@pytest.mark.parametrize("shape", [(3, 20), (4, 22), (5, 20)])
def test_engine_minimum_frames(shape):
    h, w = shape
    p = PcnnParams(width=w, height=h)
    rng = np.random.default_rng(h * w)
    frames = random_frames(rng, 3, h, w) + [edge_frames(h, w, p)["checkerboard"]]
    out = rtl_pcnn(p, frames, **_stalls("both", 9))
    _check(out, frames, p, "both")


@pytest.mark.parametrize("lanes, width", [(1, 10), (4, 44)])
def test_engine_other_lane_counts(lanes, width):
    """One and four pixels per clock: the same results, their own cycle counts."""
    p = PcnnParams(width=width, height=7, lanes=lanes)
    rng = np.random.default_rng(lanes)
    frames = random_frames(rng, 2, p.height, p.width) + [
        edge_frames(p.height, p.width, p)[k] for k in ("spiral", "checkerboard_similar")]
    out = rtl_pcnn(p, frames, **_stalls("both", 6))
    _check(out, frames, p, "both")


def test_engine_lane_clamps_are_ordered():
    """The lane stages compare each clamp's two bounds side by side, which is right only if
    every clamp has lo <= hi: the neurons' own (t1 <= h) and their composites. Four lanes (two
    composition levels), frames with similar and dissimilar neighbours and invalid pixels, and
    depth ramps where a pixel's similar neighbours fire before its own t1 (where h = t1 binds);
    every clamp at every cycle."""
    p = PcnnParams(width=44, height=7, lanes=4)
    seen = {"cycles": 0, "bounds": set()}

    def watch(dut):
        flat = [v for pair in dut._clamps for v in pair]
        seen["clamps"] = len(dut._clamps)

        async def bench(ctx):
            async for _, _, *vals in ctx.tick().sample(*flat):
                seen["cycles"] += 1
                for lo, hi in zip(vals[::2], vals[1::2]):
                    assert lo <= hi, f"cycle {seen['cycles']}: a clamp [{lo}, {hi}]"
                    seen["bounds"].add(lo < hi)
        return bench

    rng = np.random.default_rng(3)
    yy, xx = np.mgrid[0:p.height, 0:p.width]
    # a gradient of tau a pixel: similar neighbours that fired before a pixel's own t1
    ramp = (1000 + p.tau * (1 << p.shift) * xx + 10 * yy).astype(np.uint16)
    frames = random_frames(rng, 2, p.height, p.width) + [ramp, ramp[:, ::-1].copy()] + [
        edge_frames(p.height, p.width, p)[k] for k in ("spiral", "checkerboard_similar")]
    out, sums, _ = AmaranthSim("pcnn", p).run(*beats_of(frames), len(frames), watch=watch,
                                              **_stalls("both", 5))
    _check(split_results(out, sums, p), frames, p, "both")
    assert seen["cycles"] > 1000 and seen["bounds"] == {False, True}
    assert seen["clamps"] == 4 * 4              # the neurons', two levels', the last stage's


def test_engine_advance_copies_agree_every_cycle():
    """The pipeline advance is built in copies, one per region of the engine, each reading
    complement twins of some of its registers so that Yosys keeps them apart: at every cycle
    they must all be equal. Frames back to back under heavy output backpressure, so that the
    ingest waits for the output pass (``hold``) as well as for input."""
    p = SMALL
    seen = {"cycles": 0, "differ": 0, "hold": 0, "adv": set()}

    def watch(dut):
        advs, hold = dut._advances, dut._hold

        async def bench(ctx):
            async for _, _, *vals in ctx.tick().sample(*advs, hold):
                *copies, h = vals
                seen["cycles"] += 1
                seen["differ"] += len(set(copies)) > 1
                seen["hold"] += h
                seen["adv"].add(copies[0])
        return bench

    rng = np.random.default_rng(8)
    frames = random_frames(rng, 4, p.height, p.width)
    out, sums, _ = AmaranthSim("pcnn", p).run(*beats_of(frames), len(frames), watch=watch,
                                              **_stalls("both", 2))
    _check(split_results(out, sums, p), frames, p, "both")
    assert seen["cycles"] > 1000 and seen["hold"] > 0 and seen["adv"] == {0, 1}
    assert seen["differ"] == 0, f"the advance's copies differed in {seen['differ']} cycles"


def test_output_pass_occupancy_counts_the_fifo_and_reads_in_flight():
    """The output pass issues a read while its output FIFO has room for it and the reads in
    flight; that occupancy is a register (a thermometer code moved by issues and pops), which
    must equal the FIFO's level plus the reads in flight at every cycle. One that counted one
    short would overflow the FIFO, one too many would leave a gap in the output. Heavy output
    backpressure, so that the FIFO is full for long stretches; two lanes and four."""
    seen = {"cycles": 0, "full": 0, "levels": set()}

    def watch(dut):
        occ, fifo, ov = dut._occ, dut._out_fifo, dut._out_ov

        async def bench(ctx):
            async for _, _, th, level, fly in ctx.tick().sample(occ, fifo.level, ov):
                seen["cycles"] += 1
                n = bin(th).count("1")
                # a thermometer code: the ones at the bottom
                assert th == (1 << n) - 1, f"cycle {seen['cycles']}: occupancy {th:08b}"
                assert n == level + bin(fly).count("1"), \
                    f"cycle {seen['cycles']}: occupancy {n}, level {level}, in flight {fly:b}"
                seen["full"] += n == 8
                seen["levels"].add(n)
        return bench

    for p in (SMALL, PcnnParams(width=44, height=7, lanes=4)):
        rng = np.random.default_rng(p.lanes)
        frames = random_frames(rng, 3, p.height, p.width)
        out, sums, _ = AmaranthSim("pcnn", p).run(*beats_of(frames), len(frames), watch=watch,
                                                  **_stalls("both", 7))
        _check(split_results(out, sums, p), frames, p, "both")
    assert seen["cycles"] > 1000 and seen["full"] > 100 and seen["levels"] == set(range(9))


@pytest.mark.parametrize("rw_check", [True, False])
def test_banked_store_read_at_a_landing_write(monkeypatch, rw_check):
    """A read issued in the cycle its address's write lands (``w_en`` the cycle before) reads
    the old word, in the simulators. With ``rw_check=False`` the block RAMs' word is undefined
    then, and with ``POISON_COLLISIONS`` (the tests' model of it) it comes back inverted; a
    read a cycle later sees the new word, and reads elsewhere are untouched. Two banks."""
    from amaranth.sim import Simulator

    import hw.pcnn
    monkeypatch.setattr(hw.pcnn, "POISON_COLLISIONS", True)
    dut = hw.pcnn.BankedStore(8, 16, bank_depth=8, rw_check=rw_check)
    got = []

    async def bench(ctx):
        ctx.set(dut.en, 1)
        for a in range(16):                     # fill: word a at address a
            ctx.set(dut.w_addr, a)
            ctx.set(dut.w_data, a)
            ctx.set(dut.w_en, 1)
            await ctx.tick()
        # the write of 0x55 at 11 is registered in this cycle and lands in the next, when
        # address 11 is read; then 11 again, then 3 (the other bank)
        ctx.set(dut.w_addr, 11)
        ctx.set(dut.w_data, 0x55)
        await ctx.tick()
        ctx.set(dut.w_en, 0)
        for a in (11, 11, 3, 3, 3, 3):
            ctx.set(dut.r_addr, a)
            await ctx.tick()
            got.append(ctx.get(dut.r_data))

    sim = Simulator(dut)
    sim.add_clock(1e-6)
    sim.add_testbench(bench)
    sim.run()
    # read latency 3: a read set before tick k is in r_data after tick k + 2
    assert got[2:5] == [11 if rw_check else 11 ^ 0xFF, 0x55, 3]


def test_unchecked_memory_read_at_a_write(monkeypatch):
    """``unchecked_memory``: a read issued in the cycle its address is written reads the old
    word in the simulators, and with ``POISON_COLLISIONS`` (the block RAMs' undefined word)
    that word inverted; a read a cycle later sees the new word, reads elsewhere and reads
    while the read port is disabled are untouched. The memory carries ``no_rw_check``."""
    from amaranth.hdl import Module
    from amaranth.sim import Simulator

    import hw.pcnn
    monkeypatch.setattr(hw.pcnn, "POISON_COLLISIONS", True)
    m = Module()
    rd, wr, data = hw.pcnn.unchecked_memory(m, "mem", 8, 16)
    assert m.submodules.mem.attrs["no_rw_check"] == 1
    got = []

    async def bench(ctx):
        for a in range(16):                     # fill: word a at address a
            ctx.set(wr.addr, a)
            ctx.set(wr.data, a)
            ctx.set(wr.en, 1)
            await ctx.tick()
        # read 5 while 5 is written, then 5 again; 9 while 5 is written; 5 with the read
        # port disabled while 5 is written (the word read before stays)
        for ra, wa, wen, ren in ((5, 5, 1, 1), (5, 0, 0, 1), (9, 5, 1, 1), (5, 5, 1, 0)):
            ctx.set(rd.addr, ra)
            ctx.set(rd.en, ren)
            ctx.set(wr.addr, wa)
            ctx.set(wr.data, 0x40 + wa)
            ctx.set(wr.en, wen)
            await ctx.tick()
            got.append(ctx.get(data))

    sim = Simulator(m)
    sim.add_clock(1e-6)
    sim.add_testbench(bench)
    sim.run()
    assert got == [5 ^ 0xFF, 0x45, 9, 9]


@pytest.mark.parametrize("lanes", [1, 2, 4])
def test_frame_store_reads_never_meet_a_landing_write(monkeypatch, lanes):
    """The frame store is built without Yosys' read-before-write emulation (``rw_check=False``:
    a read at the address of the write landing in that cycle is undefined in the block RAMs),
    so no read may ever be issued there: every cycle of sweeps, turns, the output pass beside
    the next frame's ingest, frames cut short and too long, under stalls on every stream."""
    watch, counts = store_collisions(monkeypatch)
    p = PcnnParams(width=44, height=7, lanes=lanes)
    rng = np.random.default_rng(lanes + 10)
    good = random_frames(rng, 4, p.height, p.width) + [spiral_frame(p.height, p.width)]
    n = p.pixels
    d, f, l = framed_beats([(good[0], n, n - 1), (good[1], 30, 29), (good[2], n, None),
                            (good[3], n, n - 1), (good[4], n, n - 1)])
    out, sums, _ = AmaranthSim("pcnn", p).run(d, f, l, 5, watch=watch, **_stalls("both", 9))
    assert len(split_results(out, sums, p)) == 5
    (store, (hits, cycles)), = counts.items()
    assert not store._rw_check and cycles > 1000
    assert hits == 0, f"{hits} reads issued at the address of a landing write"


def test_engine_capture_waits_for_the_linking_threshold():
    """A gradient of tau per pixel: far pixels are captured by a similar neighbour that fired
    earlier, but not before their own linking threshold t1 (T = min(t0, max(t1, T_j)))."""
    p = SMALL
    yy, xx = np.mgrid[0:p.height, 0:p.width]
    d = (1000 + p.tau * (1 << p.shift) * xx + 10 * yy).astype(np.uint16)
    ref = pcnn.ref_pcnn(d, p)
    _, t1 = pcnn.first_times(pcnn.stimulus(d, p), p)
    left = np.full_like(ref.t, p.never)
    left[:, 1:] = ref.t[:, :-1]
    assert ((ref.t == t1) & (left < t1)).sum() > p.height, "t1 must bind somewhere"
    out = rtl_pcnn(p, [d], **_stalls("both", 4))
    _check(out, [d], p, "both")


def test_engine_max_sweeps_flag():
    p = DEFAULT.replace(width=20, height=9, max_sweeps=3)
    d = spiral_frame(9, 20, p)
    ref = pcnn.ref_pcnn(d, p)
    assert not ref.converged
    out = rtl_pcnn(p, [d])
    _check(out, [d], p, "none")


def test_engine_parameters_reach_the_hardware():
    # Different ramp, linking and similarity settings change the answer; the engine follows.
    rng = np.random.default_rng(8)
    frames = random_frames(rng, 2, SMALL.height, SMALL.width)
    for p in (SMALL.replace(delta=3, beta=40, tau=6), SMALL.replace(near_mm=1500, shift=3,
                                                                   beta=0, tau=0)):
        out = rtl_pcnn(p, frames)
        _check(out, frames, p, "none")


def test_engine_recovers_from_bad_framing():
    """Short, long, and interrupted frames are flagged as golden's split_stream says, and the
    frames after them come out right."""
    p = PcnnParams(width=20, height=3)
    rng = np.random.default_rng(2)
    good = random_frames(rng, 5, p.height, p.width)
    d0, f0, l0 = beats_of(good)
    n = p.pixels
    pieces = [
        (np.array([900, 900]), np.array([0, 0]), np.array([0, 0])),              # junk
        (d0[:n], f0[:n], l0[:n]),                                                 # good
        (d0[n:n + 6], f0[n:n + 6], np.eye(1, 6, 5)[0]),                           # last early
        (d0[2 * n:3 * n], f0[2 * n:3 * n], np.zeros(n)),                          # no last
        (np.array([800, 800, 800]), np.zeros(3), np.zeros(3)),                    # its tail
        (d0[3 * n:3 * n + 4], f0[3 * n:3 * n + 4], np.zeros(4)),                  # cut by first
        (d0[4 * n:], f0[4 * n:], l0[4 * n:]),                                     # good
    ]
    d = np.concatenate([x[0] for x in pieces]).astype(np.uint16)
    f = np.concatenate([x[1] for x in pieces]).astype(bool)
    l = np.concatenate([x[2] for x in pieces]).astype(bool)
    want = pcnn.split_stream(d, f, l, p)
    assert [(w.short, w.long, w.dropped) for w in want] == [
        (False, False, 2), (True, False, 0), (False, True, 0), (True, False, 3),
        (False, False, 0)]
    out = rtl_pcnn_stream(p, d, f, l, len(want), **_stalls("both", 4))
    for got, w in zip(out, want):
        ref = pcnn.ref_pcnn(w.depth, p)
        assert np.array_equal(got["t"], ref.t) and np.array_equal(got["seg"], ref.seg)
        assert (got["short"], got["long"], got["dropped"]) == (w.short, w.long, w.dropped)


def test_engine_rejects_bad_parameters():
    with pytest.raises(TypeError):
        PcnnEngine({"width": 5})
    with pytest.raises(ValueError, match="multiple of 2 and at least 20"):
        PcnnEngine(PcnnParams(width=18, height=3))
    with pytest.raises(ValueError, match="multiple of 4"):
        PcnnEngine(PcnnParams(width=42, height=3, lanes=4))
    with pytest.raises(ValueError, match="lanes must be"):
        PcnnParams(lanes=3)
    with pytest.raises(ValueError, match="threshold ramp"):
        PcnnParams(theta0=100, delta=8, n_iter=32)
    with pytest.raises(TypeError, match="unknown"):
        DEFAULT.replace(widht=3)


def test_stimulus_in_hardware_equals_golden():
    """Every depth bucket edge goes through the engine's conversion (via the firing times of an
    isolated pixel) as golden's ``stimulus`` says."""
    p = PcnnParams(width=20, height=3, delta=1, n_iter=63, theta0=255, beta=0, tau=0)
    depths = [0, 1, p.near_mm, p.near_mm + 31, p.near_mm + 32, 2047, 2048, 9000, 65535]
    frames = []
    for v in depths:
        d = np.zeros((3, 20), dtype=np.uint16)
        d[1, 1] = v
        frames.append(d)
    out = rtl_pcnn(p, frames)
    for got, d in zip(out, frames):
        s = int(pcnn.stimulus(d, p)[1, 1])
        want = p.never if s == 0 or s < p.theta(p.n_iter - 1) else max(0, p.theta0 - s)
        assert got["t"][1, 1] == want
