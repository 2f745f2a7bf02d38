"""The detection stage (DESIGN.md 3.1, 3.3; golden model: ``golden/tempdiff.py``,
``golden/select.py``): floor gate and temporal difference at the input, person selection after
the PCNN engine, and :class:`Detector`, the three joined.

Dataflow of :class:`Detector`::

    depth -> TempDiff --(gated depth)--> PcnnEngine --(t, seg)--> Select --> (t, seg, person)
               |  E(t), near, gone per pixel; counts                 ^           + summary
               +-----------------------------------------------------+

The previous frame (``Q(D(t-1))``, ``qbits`` per pixel) lives in :class:`TempDiff`, the previous
person mask and the per-segment tables in :class:`Select`; E is double-buffered by frame parity,
so the temporal difference of frame t+1 can be written while frame t is still being selected.
"""

from amaranth.hdl import Array, Cat, Const, Module, Mux, Signal, Value
from amaranth.lib import data, stream, wiring
from amaranth.lib.memory import Memory
from amaranth.lib.wiring import In, Out

from golden.params import DEFAULT, DETECT_DEFAULT, DetectParams
from golden.select import area_bounds

from .layouts import (
    depth_in_layout,
    detect_out_layout,
    detect_summary_layout,
    diff_count_layout,
    pcnn_out_layout,
    pcnn_summary_layout,
)
from .pcnn import BankedStore, DelayLine, PcnnEngine, check_params, unchecked_memory

__all__ = ["TempDiff", "Select", "Detector", "check_detect", "flush_cycles"]


def check_detect(component, params, dp):
    check_params(component, params)
    if not isinstance(dp, DetectParams):
        component._MustUse__silence = True
        raise TypeError(f"dp must be a DetectParams, not {dp!r}")
    if dp.rule != "pixel":
        component._MustUse__silence = True
        raise ValueError("the hardware implements rule 'pixel'; 'paper' is the golden baseline")
    if dp.floor and len(dp.floor) != params.height:
        component._MustUse__silence = True
        raise ValueError(f"floor table has {len(dp.floor)} rows, the frame {params.height}")
    if dp.tall and len(dp.tall) != params.height:
        component._MustUse__silence = True
        raise ValueError(f"tall table has {len(dp.tall)} rows, the frame {params.height}")
    if params.pixels + params.width + 8 >= 1 << 16:
        component._MustUse__silence = True
        raise ValueError("frame too large for the detection stage's 16-bit counters")
    return params, dp


def flush_cycles(params):
    """Advances :class:`TempDiff` runs after a frame's last pixel to finish its E map: the
    window's lag (a row and a pixel), the store's read latency and four pipeline stages."""
    return params.width + 1 + BankedStore.LATENCY + 4


def _quantise(depth, dp):
    """Amaranth expression of ``golden.tempdiff.quantise``."""
    q = depth >> dp.q
    return Mux(depth == 0, dp.qmax, Mux(q > dp.qmax - 1, dp.qmax - 1, q))


def _max3(a, b, c):
    """The largest of three, its three compares side by side (one compare deep, not two in a
    chain: the temporal difference's window extremes were among the chip's slowest paths)."""
    return Mux((a > b) & (a > c), a, Mux(b > c, b, c))


def _min3(a, b, c):
    """The smallest of three, the compares side by side."""
    return Mux((a < b) & (a < c), a, Mux(b < c, b, c))


class TempDiff(wiring.Component):
    """Floor gate and temporal difference, on the way into the PCNN engine.

    Every input beat passes through unchanged except that floor pixels read 0 (the gate,
    ``dp.floor``); the engine cuts frames out of the stream by ``golden.pcnn.split_stream``'s
    rule and so does this component, for itself: a short frame is padded with invalid pixels, a
    long one cut. For each frame it computes ``E``/``near``/``gone`` per pixel through two 3x3
    windows (one over ``Q(D(t))``, one over the stored ``Q(D(t-1))``) and writes them to ``e_*``
    at address ``parity * pixels + index``; after a frame's last pixel it stalls its input for
    ``flush_cycles`` advances to finish the map (and one cycle more: the window pipeline runs a
    cycle behind the advance, whose enable is registered), then publishes the frame's
    ``counts[parity]`` and flips ``parity``. The first frame after reset has no previous
    frame: its E is empty. The store is rewritten only by the frames whose index since reset
    is a multiple of ``dp.ref_every``: it holds the reference frame.
    At most two published frames wait for the selection (one per parity): a third frame does
    not start until ``release`` says the oldest was used (a short frame is padded here without
    the engine, so without this it could overwrite a parity the selection still reads).

    Members
    -------
    i : In(stream.Signature(depth_in_layout))
    o : Out(stream.Signature(depth_in_layout))
        The gated beats, to the engine, one cycle behind ``i`` (a one-beat register slice, full
        rate; ``i.ready`` does not depend on ``i.valid``). Input is held while the component
        pads or flushes a frame.
    e_en, e_addr, e_near, e_gone : Out
        Writes of the E map (no backpressure: a memory's write port).
    counts : Out(ArrayLayout(diff_count_layout, 2))
        ``near``/``far`` E pixel counts of the last frame of each parity.
    release : In(1)
        A pulse from the selection: it is done with its oldest frame's E map and counts.
    """

    def __init__(self, params=DEFAULT, dp=DETECT_DEFAULT):
        self._params, self._dp = check_detect(self, params, dp)
        P = params.pixels
        super().__init__({
            "i": In(stream.Signature(depth_in_layout)),
            "o": Out(stream.Signature(depth_in_layout)),
            "e_en": Out(1), "e_addr": Out(range(2 * P)), "e_near": Out(1), "e_gone": Out(1),
            "counts": Out(data.ArrayLayout(diff_count_layout, 2)),
            "release": In(1),
        })

    def elaborate(self, platform):
        m = Module()
        p, dp = self._params, self._dp
        W, H, P = p.width, p.height, p.pixels
        FL = flush_cycles(p)
        qb = dp.qbits
        jmax = P + FL + 2

        # Q(D(t-1)): read three advances ahead of its use, written when used (registered
        # bank outputs keep the block RAMs' clock-to-output off the window's compare chain)
        # A pixel's reference word is read three advances before it is written, and a frame's
        # last writes land during the flush, whose reads are of pixel 0: no read meets a landing
        # write, so no read-before-write emulation (`tests/test_detect_hw.py` checks it)
        m.submodules.store = store = BankedStore(qb, P, rw_check=False)
        self._store = store                      # for tests

        # ---- framing (golden.pcnn.split_stream), the gate, and the advance source
        WAIT, IN, PAD, FLUSH, DRAIN, END, PEND = range(7)
        state = Signal(range(7))
        pos = Signal(range(jmax))        # index of the next pixel into the window pipeline
        px = Signal(range(W))
        py = Signal(range(H + 4))
        fl = Signal(range(FL + 1))
        pend = Signal()
        pend_depth = Signal(16)
        pend_last = Signal()
        parity = Signal()
        have_prev = Signal()
        # frames since reset modulo dp.ref_every: only frame 0 of each period rewrites the
        # store, which so holds the reference frame (golden.select.reference_frame)
        ref_phase = Signal(range(max(2, dp.ref_every)))
        n_near = Signal(16)
        n_far = Signal(16)

        inflight = Signal(range(3))      # frames published and not yet released
        # inflight == 2, kept in a register beside the count: the compare was the first of
        # seven LUTs from the count into the advance's clock enables, the chip's slowest path
        # in a routing of session 41 (docs/chip.md 6)
        full = Signal()
        with m.If((state == END) & ~self.release):
            m.d.sync += [inflight.eq(inflight + 1), full.eq(inflight == 1)]
        with m.Elif((state != END) & self.release):
            m.d.sync += [inflight.eq(inflight - 1), full.eq(0)]
        self._inflight, self._full = inflight, full          # for tests
        taking = ((state == WAIT) & ~full) | (state == IN)
        # The input beat waits in a register (a one-beat slice that keeps the full rate): the
        # pipeline advance then comes from registers only, never from the input handshake.
        r_valid = Signal()
        r_beat = Signal(depth_in_layout)
        pass_on = Signal()               # the held beat goes to the engine this cycle
        m.d.comb += [pass_on.eq(r_valid & self.o.ready & taking),
                     self.i.ready.eq(~r_valid | (self.o.ready & taking))]
        # Row 0's gate compare (a constant threshold) is made as the beat is registered.
        ge_row0 = Signal()
        with m.If(self.i.ready):
            m.d.sync += r_valid.eq(self.i.valid)
            with m.If(self.i.valid):
                m.d.sync += r_beat.eq(self.i.payload)
                if dp.floor:
                    m.d.sync += ge_row0.eq(depth_in_layout(self.i.payload).depth >= dp.floor[0])
        beat = r_beat
        gated = Signal(16)
        # The gate's threshold for the row of the next pixel, kept in a register (row 0's is a
        # constant): the table lookup stays off the input beat's path, and the choice between
        # row 0's compare and this row's comes after the compares, not before (the chip's
        # slowest path with it: r_beat -> threshold mux -> compare -> s_depth, docs/chip.md 6).
        row_thr = Signal(16, init=dp.floor[0] if dp.floor else 0)
        if dp.floor:
            on_floor = Mux((state == WAIT) | beat.first, ge_row0, beat.depth >= row_thr)
            m.d.comb += gated.eq(Mux(on_floor, 0, beat.depth))
        else:
            m.d.comb += gated.eq(beat.depth)
        acc = Signal()
        m.d.comb += [
            self.o.valid.eq(r_valid & taking),
            self.o.p.depth.eq(gated), self.o.p.first.eq(beat.first),
            self.o.p.last.eq(beat.last),
            acc.eq(pass_on),
        ]

        adv = Signal()                   # a pixel (real, pad or flush) enters the pipeline
        start = Signal()                 # ... and it is pixel 0 of a frame
        # Both as one gate after the engine's ready (the late input) of terms from registers
        # only: WAIT takes a first beat, IN a beat that is not one (a first one there closes
        # the frame, below); PAD and FLUSH advance, and PEND once a frame is released. Written
        # as the state machine's cases, the chain from the count and the state to the
        # clock enables of `pos`, `px`, `py` and `row_thr` was seven LUTs deep.
        s_wait, s_in, s_pend = (state == WAIT), (state == IN), (state == PEND)
        g_start = Signal()
        g_in = Signal()
        g_free = Signal()
        m.d.comb += [
            g_start.eq(s_wait & ~full & r_valid & beat.first),
            g_in.eq(s_in & r_valid & ~beat.first),
            g_free.eq((state == PAD) | (state == FLUSH) | (s_pend & ~full)),
            start.eq((self.o.ready & g_start) | (s_pend & ~full)),
            adv.eq((self.o.ready & (g_start | g_in)) | g_free),
        ]
        with m.Switch(state):
            with m.Case(WAIT):
                with m.If(acc & beat.first):
                    m.d.sync += state.eq(Mux(beat.last, PAD if P > 1 else FLUSH, IN))
            with m.Case(IN):
                with m.If(acc & beat.first):
                    m.d.sync += [pend.eq(1), pend_depth.eq(gated), pend_last.eq(beat.last),
                                 state.eq(PAD)]
                with m.Elif(acc):
                    with m.If(beat.last & (pos != P - 1)):
                        m.d.sync += state.eq(PAD)
                    with m.Elif(pos == P - 1):
                        m.d.sync += state.eq(FLUSH)
            with m.Case(PAD):
                with m.If(pos == P - 1):
                    m.d.sync += state.eq(FLUSH)
            with m.Case(FLUSH):
                m.d.sync += fl.eq(fl + 1)
                with m.If(fl == FL - 1):
                    m.d.sync += [fl.eq(0), state.eq(DRAIN)]
            with m.Case(DRAIN):
                # the window pipeline runs one cycle behind the advance (``s_adv``): its last
                # count lands now
                m.d.sync += state.eq(END)
            with m.Case(END):
                m.d.sync += [
                    parity.eq(~parity), have_prev.eq(1), n_near.eq(0), n_far.eq(0),
                    state.eq(Mux(pend, PEND, WAIT)),
                    ref_phase.eq(Mux(ref_phase == dp.ref_every - 1, 0, ref_phase + 1)),
                ]
                with m.Switch(parity):
                    for k in range(2):
                        with m.Case(k):
                            m.d.sync += [self.counts[k].near.eq(n_near),
                                         self.counts[k].far.eq(n_far)]
            with m.Case(PEND):
                with m.If(~full):
                    m.d.sync += [pend.eq(0),
                                 state.eq(Mux(pend_last, PAD if P > 1 else FLUSH, IN))]

        # The threshold of the row below the next pixel's, looked up from the registered row
        # every cycle (no handshake before the table): it is a cycle late after the row moves
        # on, and the next move is at least two advances later (width >= 3; a frame's start
        # puts the next pixel at (1, 0)). The table lookup with its row adder behind the
        # handshake was among the slowest paths into `row_thr` (docs/chip.md 6).
        if dp.floor:
            thr_below = Signal(16)
            below = Array([Const(v, 16) for v in dp.floor[1:]] + [Const(0, 16)] * 4)   # py <= H + 3
            m.d.sync += thr_below.eq(below[py])
            self._row_thr, self._py = row_thr, py        # for tests
        a_j = Mux(start, 0, pos)
        a_x = Mux(start, 0, px)
        a_y = Mux(start, 0, py)
        # The next position, computed from the registers in parallel with the handshake; the
        # handshake (``start``, ``adv``) only picks at the end (it is the slow input here).
        wrap = px == W - 1
        pos1, px1, py1 = pos + 1, Mux(wrap, 0, px + 1), Mux(wrap, py + 1, py)
        px_s, py_s = (0, 1) if W == 1 else (1, 0)       # after pixel 0
        with m.If(adv):
            m.d.sync += [pos.eq(Mux(start, 1, pos1)), px.eq(Mux(start, px_s, px1)),
                         py.eq(Mux(start, py_s, py1))]
            if dp.floor:
                m.d.sync += row_thr.eq(Mux(start, dp.floor[py_s],
                                           Mux(wrap, thr_below, row_thr)))
        # The window pipeline runs one cycle behind the advance: its clock enable (hundreds of
        # registers, the store, the line buffers) comes from a register, not from the handshake.
        s_adv = Signal()
        s_j = Signal(range(jmax))
        s_x = Signal(range(W))
        s_y = Signal(range(H + 4))
        s_depth = Signal(16)
        # The pixel's depth, from the state alone: it is used only when the pipeline advances
        # (``s_adv``), so the handshake (``acc``, ``beat.first``) need not pick it.
        pad_or_flush = (state == PAD) | (state == FLUSH)
        a_depth = Mux(state == PEND, pend_depth, Mux(pad_or_flush, 0, gated))
        m.d.sync += [s_adv.eq(adv), s_j.eq(a_j), s_x.eq(a_x), s_y.eq(a_y), s_depth.eq(a_depth)]
        # whether the pixel is a real one (not the flush's) and its store address, registered
        # beside s_j from the position's compare (made in parallel with the handshake): the
        # compare's carry chain into the store's 13 banks was the chip's slowest path in a
        # routing of session 39 (docs/chip.md 6)
        a_real, s_addr = Signal(), Signal(range(P))
        pos_real = pos < P
        m.d.sync += [a_real.eq(start | pos_real), s_addr.eq(Mux(start | ~pos_real, 0, pos))]

        # ---- stage B (three advances on): Q(D(t)) and the stored Q(D(t-1)) of the same pixel;
        # the depth is quantised between the first and the second register
        m.d.comb += [store.r_addr.eq(s_addr), store.en.eq(s_adv)]
        vals = dict(q=s_depth, j=s_j, x=s_x, y=s_y, real=a_real)
        widths = dict(q=16, j=range(jmax), x=range(W), y=range(H + 4), real=1)
        for k in range(BankedStore.LATENCY):
            if k == 1:
                vals["q"] = _quantise(vals["q"], dp)
                widths["q"] = qb
            nxt = {n: Signal(widths[n], name=f"b{k}_{n}") for n in vals}
            with m.If(s_adv):
                m.d.sync += [nxt[n].eq(vals[n]) for n in vals]
            vals = nxt
        b_q, b_j, b_x, b_y, b_real = (vals[n] for n in ("q", "j", "x", "y", "real"))
        b_qp = store.r_data
        m.d.comb += [store.w_addr.eq(b_j), store.w_data.eq(b_q),
                     store.w_en.eq(s_adv & b_real & (ref_phase == 0))]

        # ---- stage C: a column of each window (rows y-2, y-1, y at column x)
        def lines(value, name):
            l1 = DelayLine(qb, W)
            l2 = DelayLine(qb, W)
            m.submodules[name + "1"] = l1
            m.submodules[name + "2"] = l2
            m.d.comb += [l1.en.eq(s_adv), l1.i.eq(value), l2.en.eq(s_adv), l2.i.eq(l1.o)]
            return l2.o, l1.o, value

        def column(vals, name):
            hi = Signal(qb, name=name + "_hi")
            lo = Signal(qb, name=name + "_lo")
            mid = Signal(qb, name=name + "_mid")
            with m.If(s_adv):
                m.d.sync += [hi.eq(_max3(*vals)), lo.eq(_min3(*vals)), mid.eq(vals[1])]
            return hi, lo, mid

        ct = column(lines(b_q, "lt"), "ct")
        cp = column(lines(b_qp, "lp"), "cp")
        c_j = Signal(range(jmax))
        c_x = Signal(range(W))
        c_y = Signal(range(H + 4))
        with m.If(s_adv):
            m.d.sync += [c_j.eq(b_j), c_x.eq(b_x), c_y.eq(b_y)]

        # ---- stages D, E: the two columns before; the window is (E, D, C), its centre in D
        def shift(col, name):
            d = [Signal(qb, name=f"{name}_d{k}") for k in range(3)]
            e = [Signal(qb, name=f"{name}_e{k}") for k in range(3)]
            with m.If(s_adv):
                m.d.sync += [d[k].eq(col[k]) for k in range(3)]
                m.d.sync += [e[k].eq(d[k]) for k in range(3)]
            return d, e

        dt, et = shift(ct, "t")
        dpv, ep = shift(cp, "p")

        def window(c, d, e):
            return _max3(c[0], d[0], e[0]), _min3(c[1], d[1], e[1])

        # ---- stage F: the window's extremes and the centre
        names = ("hi_t", "lo_t", "hi_p", "lo_p", "qt", "qp")
        f = {n: Signal(qb, name=f"f_{n}") for n in names}
        f_inner = Signal()
        f_wr = Signal()
        f_c = Signal(range(P))
        (hi_t, lo_t), (hi_p, lo_p) = window(ct, dt, et), window(cp, dpv, ep)
        with m.If(s_adv):
            m.d.sync += [
                f["hi_t"].eq(hi_t), f["lo_t"].eq(lo_t), f["hi_p"].eq(hi_p), f["lo_p"].eq(lo_p),
                f["qt"].eq(dt[2]), f["qp"].eq(dpv[2]),
                f_inner.eq((c_x >= 2) & (c_x <= W - 1) & (c_y >= 2) & (c_y <= H - 1)),
                f_wr.eq((c_j >= W + 1) & (c_j <= P + W)),
                f_c.eq(c_j - (W + 1)),
            ]

        # ---- stage G: the tests as flags, written on the next advance
        g = {n: Signal(name=f"g_{n}") for n in ("flat_t", "flat_p", "big", "nearer", "inv_t",
                                                 "inv_p", "inner", "wr")}
        g_c = Signal(range(P))
        qt, qp = f["qt"], f["qp"]
        with m.If(s_adv):
            m.d.sync += [
                g["flat_t"].eq((f["hi_t"] - f["lo_t"]) <= dp.flat),
                g["flat_p"].eq((f["hi_p"] - f["lo_p"]) <= dp.flat),
                g["big"].eq(Mux(qt > qp, qt - qp, qp - qt) > dp.thr),
                g["nearer"].eq(qt < qp),
                g["inv_t"].eq(qt == dp.qmax), g["inv_p"].eq(qp == dp.qmax),
                g["inner"].eq(f_inner), g["wr"].eq(f_wr), g_c.eq(f_c),
            ]
        e = have_prev & g["big"]
        if dp.flat:
            e = e & g["inner"] & g["flat_t"]
            if dp.flat_prev:
                e = e & (g["flat_p"] | ~g["inv_p"])
        if not dp.invalid_far:
            e = e & ~g["inv_t"] & ~g["inv_p"]
        f_wr, f_c = g["wr"], g_c
        e_s = Signal()
        near = Signal()
        m.d.comb += [
            e_s.eq(e), near.eq(e & g["nearer"]),
            self.e_en.eq(s_adv & f_wr),
            self.e_addr.eq(Mux(parity, P, 0) + f_c),
            self.e_near.eq(near), self.e_gone.eq(e_s & ~near),
        ]
        with m.If(s_adv & f_wr & e_s):
            with m.If(near):
                m.d.sync += n_near.eq(n_near + 1)
            with m.Else():
                m.d.sync += n_far.eq(n_far + 1)
        return m


class Select(wiring.Component):
    """Person selection after the PCNN engine.

    *Collect* (one pixel per cycle, never stalls the engine): each segment gets a number in
    raster order of its first pixel (the canonical id is that pixel's index, so the first pixel
    of a segment is the one with ``seg == index``). A frame-sized buffer keeps each pixel's
    (number, firing time); the first pixel's cell doubles as the map from canonical id to number
    (later pixels of the segment read it there). A table indexed by number accumulates
    ``size``, ``kept`` (pixels in the previous frame's person mask), ``hit`` and ``gone`` (from
    the E map of the frame's parity), with a transparent read port so back-to-back updates of
    one segment need no forwarding.

    *Emit* (one pixel per cycle under full backpressure, a 6-stage pipeline): the buffer is read
    back, each pixel's
    segment decided from its table entry and its firing time's area bounds (golden
    ``select``), the person bit written to the mask for the next frame, and ``(t, seg, person)``
    sent; then the summary.

    Members
    -------
    i : In(stream.Signature(pcnn_out_layout(params)))
    pcnn_summary : In(stream.Signature(pcnn_summary_layout))
    e_en, e_addr, e_near, e_gone, counts : In
        From :class:`TempDiff`.
    release : Out(1)
        To :class:`TempDiff`: a pulse when a frame's E map and counts have been used.
    o : Out(stream.Signature(detect_out_layout(params)))
    summary : Out(stream.Signature(detect_summary_layout(dp)))
    """

    #: The emit advance's copies (``eadv``): the pipeline's control, its stages E4 and E5, the
    #: output register, the table and root reads, and three groups of the cell store's banks.
    EADV_CONTROL, EADV_E4, EADV_E5, EADV_OUT, EADV_TABLE, EADV_CELLS = 0, 1, 2, 3, 4, 5
    EADV_COPIES = 8

    def __init__(self, params=DEFAULT, dp=DETECT_DEFAULT, passes=1):
        self._params, self._dp = check_detect(self, params, dp)
        if passes not in (1, 2):
            self._MustUse__silence = True
            raise ValueError(f"passes must be 1 or 2, not {passes!r}")
        self._passes = passes
        P = params.pixels
        ports = {
            "i": In(stream.Signature(pcnn_out_layout(params))),
            "pcnn_summary": In(stream.Signature(pcnn_summary_layout)),
            "e_en": In(1), "e_addr": In(range(2 * P)), "e_near": In(1), "e_gone": In(1),
            "counts": In(data.ArrayLayout(diff_count_layout, 2)),
            "release": Out(1),
            "o": Out(stream.Signature(detect_out_layout(params))),
            "summary": Out(stream.Signature(detect_summary_layout(dp))),
        }
        if passes == 2:
            ports["tap"] = Out(stream.Signature(detect_out_layout(params)))
        super().__init__(ports)

    def elaborate(self, platform):
        m = Module()
        p, dp = self._params, self._dp
        P = p.pixels
        ib = dp.id_bits
        NONE = dp.max_segments - 1
        # A cell's code: the segment's number (0 .. NONE - 1), or NONE + T for a pixel without
        # one (T its firing time: never for a pixel that did not fire, the segment's for one past
        # the numbers); a numbered segment's firing time is in its table entry, so the cell needs
        # no firing time of its own (18 bits at the defaults: two block RAMs a bank, not three)
        cw = dp.code_bits(p.never)
        cb = max(1, P.bit_length())
        cm = dp.cmax
        efields = {"size": cb, "kept": cb, "hit": dp.cbits, "gone": dp.cbits}
        if dp.tall:
            efields["tall"] = 1       # a pixel of the segment is tall_mm above the floor
        efields["t"] = p.t_bits       # the segment's firing time (every pixel of it has the same)
        entry = data.StructLayout(efields)
        cell = data.StructLayout({"cid": cw, "s": 8})
        lo_tab, hi_tab = area_bounds(p, dp)

        # E map and person mask: banked with registered bank outputs (a plain memory's block-RAM
        # output through the bank multiplexer was the detection top's slowest path), banks as
        # deep as one block RAM holds at these widths. None of the three stores needs Yosys'
        # read-before-write emulation (`rw_check=False`): a read that meets a landing write is
        # one whose word is not used, made by a stage that holds no pixel (the E map's and the
        # mask's while emitting, the cells' while collecting), or a root's cell written in the
        # last four cycles, which `hist` forwards (`tests/test_detect_hw.py` serves such words
        # inverted and compares with golden)
        m.submodules.ebuf = ebuf = BankedStore(2, 2 * P, bank_depth=8192, rw_check=False)
        m.submodules.mask = mask = BankedStore(1, P, bank_depth=16384, rw_check=False)
        ncell = self.EADV_COPIES - self.EADV_CELLS
        m.submodules.cells = cells = BankedStore(cell, P, en_copies=ncell, rw_check=False)
        self._stores = (ebuf, mask, cells)       # for tests
        # without Yosys' read-before-write emulation: a read at the entry written in that
        # cycle (the pixel two ahead's) is overridden by S5's forwarding (`f2`), and the emit
        # passes read while nothing writes
        t_rd, t_wr, t_data = unchecked_memory(m, "table", entry, dp.max_segments)
        m.submodules.roots = roots = Memory(shape=p.seg_bits, depth=dp.max_segments, init=[])
        r_wr = roots.write_port()
        r_rd = roots.read_port()

        m.d.comb += [ebuf.w_addr.eq(self.e_addr), ebuf.w_data.eq(Cat(self.e_near, self.e_gone)),
                     ebuf.w_en.eq(self.e_en), ebuf.en.eq(1), mask.en.eq(1)]

        COLLECT, WAITSUM, EMIT, SUM = range(4)
        state = Signal(range(4))
        emit_f, n_emit_f = Signal(), Signal(init=1)          # the state is EMIT
        parity = Signal()
        have_prev = Signal()
        next_id = Signal(range(dp.max_segments + 1))
        NUM0 = dp.max_segments > 1           # next_id = 0 is a number (0 < NONE)
        numbered = Signal(init=NUM0)         # next_id < NONE, a register beside next_id
        overflow = Signal()
        person_n = Signal(16)
        cycles = Signal(32)
        stalls = Signal(32)
        busy = Signal()                  # the frame has started (first pixel collected)
        psum = Signal(pcnn_summary_layout)
        sum_valid = Signal()
        sum_data = Signal(detect_summary_layout(dp))

        # ---- collect: S0 (input) .. S3 (number known) .. S4 (table update)
        inp = pcnn_out_layout(p)(self.i.payload)
        m.d.comb += self.i.ready.eq(state == COLLECT)
        v0 = self.i.valid & self.i.ready
        i0 = Signal(range(P))
        x0 = Signal(range(p.width))
        y0 = Signal(range(p.height))
        with m.If(v0):
            m.d.sync += i0.eq(Mux(inp.last, 0, i0 + 1))
            with m.If(inp.last):
                m.d.sync += [x0.eq(0), y0.eq(0)]
            with m.Elif(x0 == p.width - 1):
                m.d.sync += [x0.eq(0), y0.eq(y0 + 1)]
            with m.Else():
                m.d.sync += x0.eq(x0 + 1)
        # S0 is a register: the input beat straight from the engine's output lane multiplexer,
        # with the cell address it needs already clipped (the address fans out to every bank).
        stage = []
        prev = dict(v=v0, i=i0, y=y0, seg=inp.seg, t=inp.t, s=inp.s, last=inp.last)
        s0_addr = Signal(range(P))
        m.d.sync += s0_addr.eq(Mux(inp.seg < P, inp.seg, 0))
        for k in range(0, 4):
            cur = {
                "v": Signal(name=f"s{k}_v"), "i": Signal(range(P), name=f"s{k}_i"),
                "y": Signal(range(p.height), name=f"s{k}_y"),
                "seg": Signal(p.seg_bits, name=f"s{k}_seg"), "t": Signal(p.t_bits, name=f"s{k}_t"),
                "s": Signal(8, name=f"s{k}_s"),
                "last": Signal(name=f"s{k}_last"),
            }
            m.d.sync += [cur[n].eq(prev[n]) for n in cur]
            stage.append(cur)
            prev = cur
        s3 = stage[3]
        collecting = state == COLLECT

        # The number of a segment is in the cell of its first pixel (the pixel whose index is the
        # canonical id): read it at S0; the E map and mask too; all with data at S3.
        # (Stage k's signals are named s{k}: s0 .. s3.)
        m.d.comb += [ebuf.r_addr.eq(Mux(parity, P, 0) + stage[0]["i"]),
                     mask.r_addr.eq(stage[0]["i"])]
        # Roots numbered in the last four cycles: their cell writes are not visible to the reads
        # of the pixels just behind them. S3's comparisons (is it a root, which of those roots is
        # its segment's) are made at S2 and registered: the number goes from registers through
        # one multiplexer to the table's read address.
        hist = [(Signal(name=f"h{k}_v"), Signal(p.seg_bits, name=f"h{k}_idx"),
                 Signal(cw, name=f"h{k}_cid"), Signal(name=f"h{k}_num")) for k in range(4)]
        s2 = stage[2]
        root3, none3 = Signal(), Signal()
        hit3 = [Signal(name=f"h{k}_hit") for k in range(4)]
        m.d.sync += [root3.eq(s2["seg"] == s2["i"]), none3.eq(s2["seg"] == p.no_segment),
                     hit3[0].eq(s3["v"] & root3 & (s3["i"] == s2["seg"]))]
        m.d.sync += [hit3[k].eq(hist[k - 1][0] & (hist[k - 1][1] == s2["seg"]))
                     for k in range(1, 4)]
        # the code of a pixel without a number, added up at S2 (S3's stage registers follow S2's
        # every cycle); whether S3's number is one (`cid3 < NONE`) from flags kept beside the
        # numbers, not a compare after their multiplexers: the adder, the compare on
        # `next_id` and the one on `cid3` were one path into `upd4` (docs/chip.md 6)
        code_t = Signal(cw, init=NONE)
        m.d.sync += code_t.eq(NONE + s2["t"])
        new_id = Mux(numbered, next_id, code_t)
        looked = Signal(cw)
        looked_num = Signal()
        m.d.comb += [looked.eq(cell(cells.r_data).cid),
                     looked_num.eq(cell(cells.r_data).cid < NONE)]
        for hit, (_, _, hcid, hnum) in reversed(list(zip(hit3, hist))):   # the newest wins
            with m.If(hit):
                m.d.comb += [looked.eq(hcid), looked_num.eq(hnum)]
        cid3 = Signal(cw)
        m.d.comb += cid3.eq(Mux(root3, new_id, looked))
        m.d.sync += [hist[0][0].eq(s3["v"] & root3), hist[0][1].eq(s3["i"]),
                     hist[0][2].eq(new_id), hist[0][3].eq(numbered)]
        m.d.sync += [hist[k][n].eq(hist[k - 1][n]) for k in range(1, 4) for n in range(4)]
        upd3 = Signal()
        m.d.comb += upd3.eq(s3["v"] & ~none3 & Mux(root3, numbered, looked_num))
        self._code_t, self._cid3, self._numbered = code_t, cid3, numbered      # for tests
        self._next_id, self._s3, self._none3, self._upd3 = next_id, s3, none3, upd3
        m.d.comb += [
            cells.w_addr.eq(s3["i"]),
            cells.w_data.eq(Cat(Mux(none3, code_t, cid3), s3["s"])),
            cells.w_en.eq(s3["v"]),
            r_wr.addr.eq(new_id), r_wr.data.eq(s3["i"]),
            r_wr.en.eq(s3["v"] & root3 & numbered),
        ]
        with m.If(s3["v"] & root3 & (next_id != dp.max_segments)):
            m.d.sync += [next_id.eq(next_id + 1), numbered.eq(next_id < NONE - 1)]
        with m.If(s3["v"] & root3 & (next_id >= NONE)):
            m.d.sync += overflow.eq(1)

        # S4: read-modify-write of the table entry
        v4 = Signal()
        upd4 = Signal()
        root4 = Signal()
        cid4 = Signal(ib)
        near4 = Signal()
        gone4 = Signal()
        pm4 = Signal()
        en3 = ebuf.r_data
        t4 = Signal(p.t_bits)
        t5 = Signal(p.t_bits)
        m.d.sync += [t4.eq(s3["t"]), t5.eq(t4)]
        m.d.sync += [v4.eq(s3["v"]), upd4.eq(upd3), root4.eq(root3), cid4.eq(cid3),
                     near4.eq(en3[0]), gone4.eq(en3[1]), pm4.eq(mask.r_data & have_prev)]
        tall4 = Signal()
        if dp.tall:
            # the pixel is in its row's stimulus range of pixels tall_mm above the floor
            lo_row = Array([Const(r[0], 8) for r in dp.tall])[s3["y"]]
            hi_row = Array([Const(r[1], 8) for r in dp.tall])[s3["y"]]
            s3s = s3["s"]
            m.d.sync += tall4.eq((s3s != 0) & (s3s >= lo_row) & (s3s <= hi_row))
        # S5: the entry registered out of the block RAM (its clock-to-output stays off the
        # adders), then read-modify-write. The read is two cycles old by then: the writes of
        # the two pixels ahead are forwarded (matches found one stage early, at S4).
        v5, upd5, root5, near5, gone5, pm5 = (Signal(name=f"{n}5") for n in
                                              ("v", "upd", "root", "near", "gone", "pm"))
        cid5 = Signal(ib)
        old5 = Signal(entry)
        new = Signal(entry)
        w1_v, w2_v = Signal(), Signal()
        w1_a = Signal(ib)
        w1_d, w2_d = Signal(entry), Signal(entry)
        f1, f2 = Signal(), Signal()          # S5's entry is the one written 1 / 2 cycles ago
        tall5 = Signal()
        m.d.sync += tall5.eq(tall4)
        m.d.sync += [v5.eq(v4), upd5.eq(upd4), root5.eq(root4), cid5.eq(cid4),
                     near5.eq(near4), gone5.eq(gone4), pm5.eq(pm4), old5.eq(t_data),
                     f1.eq(upd5 & (cid5 == cid4)), f2.eq(w1_v & (w1_a == cid4)),
                     w1_v.eq(upd5), w1_a.eq(cid5), w1_d.eq(new), w2_v.eq(w1_v), w2_d.eq(w1_d)]
        old = entry(Mux(f1, w1_d, Mux(f2, w2_d, old5)))

        def sat(a, b):
            return Mux(a == cm, cm, a + b)

        with m.If(root5):
            m.d.comb += [new.size.eq(1), new.kept.eq(pm5), new.hit.eq(near5),
                         new.gone.eq(gone5), new.t.eq(t5)]
            if dp.tall:
                m.d.comb += new.tall.eq(tall5)
        with m.Else():
            m.d.comb += [new.size.eq(old.size + 1), new.kept.eq(old.kept + pm5),
                         new.hit.eq(sat(old.hit, near5)), new.gone.eq(sat(old.gone, gone5)),
                         new.t.eq(old.t)]
            if dp.tall:
                m.d.comb += new.tall.eq(old.tall | tall5)
        m.d.comb += [t_wr.addr.eq(cid5), t_wr.data.eq(new), t_wr.en.eq(upd5)]

        # ---- emit: E0 (cell read) .. E3 (cell) .. E4 (entry, root read) .. E5 (registered,
        # decided) .. output register
        out_valid, n_out_valid = Signal(), Signal(init=1)
        out = Signal(detect_out_layout(p))
        ei = Signal(range(P + 1))
        # ei < P, kept in a register beside ei: the compare's carry chain stays off the path
        # into the cells' read enables (the chip's slowest path with it, docs/chip.md 6)
        e_more = Signal(init=1)
        ev = Signal(BankedStore.LATENCY)         # cell reads in flight, one bit per stage
        ej = [Signal(range(P), name=f"ej{k}") for k in range(BankedStore.LATENCY)]
        emitting = state == EMIT
        epass, n_epass = Signal(), Signal(init=1)   # 1: the second of two emit passes
        out_ready = Signal()

        def ready_of(ep):
            return Mux(ep, self.o.ready, self.tap.ready) if self._passes == 2 else self.o.ready

        if self._passes == 2:
            m.d.comb += [self.tap.valid.eq(out_valid & ~epass), self.tap.payload.eq(out),
                         self.o.valid.eq(out_valid & epass)]
        else:
            m.d.comb += self.o.valid.eq(out_valid)
        m.d.comb += out_ready.eq(ready_of(epass))
        final = epass if self._passes == 2 else Const(1)
        # The emit advance, in copies: one net reached the cell store's 26 block RAMs and 250
        # bank-output flip-flops, the pipeline's 130 and the output's 40 (the chip's slowest path
        # in a routing of session 38, docs/chip.md 6), so each group gets a copy of its own
        # (EADV_*). Copy c reads, for each bit b of c, the complement twin of one of three
        # registers instead of the register, so that Yosys does not merge the copies back
        # (as in the PCNN engine's advance). With one pass `epass` is not read: four copies.
        eadvs = [Signal(name=f"eadv_c{c}") for c in range(self.EADV_COPIES)]
        twins = [(emit_f, n_emit_f), (out_valid, n_out_valid), (epass, n_epass)]
        for c, a in enumerate(eadvs):
            em, ov, ep = (~n if c >> b & 1 else r for b, (r, n) in enumerate(twins))
            m.d.comb += a.eq(em & (~ov | ready_of(ep)))
        self._eadvs, self._twins = eadvs, twins  # for tests: the copies are all equal
        eadv = eadvs[self.EADV_CONTROL]

        def set_out_valid(v):            # out_valid and its twin
            return [out_valid.eq(v), n_out_valid.eq(~v if isinstance(v, Value) else 1 - v)]

        issue = eadv & e_more
        with m.If(eadv):
            m.d.sync += [ev.eq(Cat(issue, ev[:-1])), ej[0].eq(ei)]
            m.d.sync += [ej[k].eq(ej[k - 1]) for k in range(1, len(ej))]
            with m.If(issue):
                m.d.sync += [ei.eq(ei + 1), e_more.eq(ei != P - 1)]
        c3 = cell(cells.r_data)
        e4_v = Signal()
        e4_i = Signal(range(P))
        e4_t = Signal(p.t_bits)
        e4_s = Signal(8)
        e4_none = Signal()
        with m.If(eadvs[self.EADV_E4]):
            m.d.sync += [e4_v.eq(ev[-1]), e4_i.eq(ej[-1]), e4_t.eq(c3.cid - NONE),
                         e4_s.eq(c3.s), e4_none.eq(c3.cid >= NONE)]
        # E5: the entry and the canonical id registered (the block RAMs' clock-to-output stays
        # off the decision's compare chains)
        e5_v = Signal()
        e5_i = Signal(range(P))
        e5_t = Signal(p.t_bits)
        e5_s = Signal(8)
        e5_none = Signal()
        e5_root = Signal(p.seg_bits)
        got = Signal(entry)
        with m.If(eadvs[self.EADV_E5]):
            m.d.sync += [e5_v.eq(e4_v), e5_i.eq(e4_i), e5_t.eq(e4_t), e5_s.eq(e4_s),
                         e5_none.eq(e4_none),
                         e5_root.eq(r_rd.data), got.eq(t_data)]
        # a numbered segment's firing time from its entry (the tables matter only for those)
        lo = Array([Const(v, cb + 1) for v in lo_tab])[got.t]
        hi = Array([Const(v, 17) for v in hi_tab])[got.t]
        seed = (got.hit >= dp.min_overlap) & (got.size >= lo) & (got.size <= hi)
        if dp.seed_net:
            seed = seed & (got.hit > got.gone)
        prev_any = Signal()              # the previous frame's mask has a pixel
        if dp.tall:
            seed = seed & ((got.kept != 0) | got.tall | ~prev_any)
        person = seed
        if dp.carry:
            if dp.carry_frac:
                few_gone = (got.gone << dp.carry_frac) <= got.size
            else:
                few_gone = got.gone <= dp.carry_gone
            carry = ((got.kept << dp.carry_shift) >= got.size) & few_gone & (got.size <= hi)
            person = person | carry
        person5 = Signal()
        m.d.comb += person5.eq(~e5_none & person)
        e_out = eadvs[self.EADV_OUT]
        with m.If(e_out):
            m.d.sync += set_out_valid(e5_v)
            m.d.sync += [
                out.t.eq(Mux(e5_none, e5_t, got.t)),
                out.seg.eq(Mux(e5_none, p.no_segment, e5_root)),
                out.person.eq(person5), out.s.eq(e5_s),
                out.first.eq(e5_i == 0), out.last.eq(e5_i == P - 1),
            ]
        # The person pixel count takes its increment a cycle late, from a register (`pinc`): the
        # decision's compare chains end at one flip-flop, not at the counter's 16 clock enables
        # (the chip's second slowest path with them, docs/chip.md 6). The summary adds the
        # increment still in flight.
        pinc = Signal()
        m.d.sync += pinc.eq(e_out & e5_v & person5 & final)
        with m.If(pinc):
            m.d.sync += person_n.eq(person_n + 1)
        person_total = person_n + pinc
        m.d.comb += [
            mask.w_addr.eq(e5_i), mask.w_data.eq(person5), mask.w_en.eq(e_out & e5_v),
            self.o.payload.eq(out),
            cells.r_addr.eq(Mux(emitting, Mux(e_more, ei, 0), s0_addr)),
            r_rd.addr.eq(c3.cid), r_rd.en.eq(eadvs[self.EADV_TABLE]),
        ]
        # while collecting, the cells read every cycle (each group's copy of "not emitting" is
        # the complement of its copy's EMIT flag)
        for k in range(ncell):
            c = self.EADV_CELLS + k
            em = ~n_emit_f if c & 1 else emit_f
            m.d.comb += cells.en[k].eq(~em | eadvs[c])
        self._cell_en, self._emitting = cells.en, emitting      # for tests
        # The table's one read port: S3's number while collecting, E3's while emitting.
        m.d.comb += [t_rd.addr.eq(Mux(emitting, c3.cid, cid3)),
                     t_rd.en.eq(Mux(emitting, eadvs[self.EADV_TABLE], 1))]

        # ---- control
        m.d.comb += self.pcnn_summary.ready.eq(state == WAITSUM)
        # A stall is counted a cycle after it happens (the handshakes' ready and valid come
        # from the neighbouring stages' logic; the counter's adder stays off that path), and
        # the summary adds the last one.
        stall_d = Signal()
        m.d.sync += stall_d.eq(busy & ((collecting & ~self.i.valid) |
                                       (emitting & out_valid & ~out_ready)))
        with m.If(stall_d):
            m.d.sync += stalls.eq(stalls + 1)
        with m.If(busy):
            m.d.sync += cycles.eq(cycles + 1)
        with m.Switch(state):
            with m.Case(COLLECT):
                with m.If(v0 & ~busy):
                    m.d.sync += [busy.eq(1), cycles.eq(1), stalls.eq(0)]
                with m.If(v0 & inp.last):
                    m.d.sync += state.eq(WAITSUM)
            with m.Case(WAITSUM):
                drained = ~v4 & ~v5
                for st in stage:
                    drained = drained & ~st["v"]
                with m.If(self.pcnn_summary.valid & drained):
                    m.d.sync += [psum.eq(self.pcnn_summary.payload), state.eq(EMIT),
                                 emit_f.eq(1), n_emit_f.eq(0),
                                 ei.eq(0), e_more.eq(1), ev.eq(0), person_n.eq(0)]
                    m.d.sync += set_out_valid(0)
                m.d.comb += self.pcnn_summary.ready.eq(drained)
            with m.Case(EMIT):
                with m.If(out_valid & out_ready & out.last & ~final):
                    m.d.sync += [epass.eq(1), n_epass.eq(0), ei.eq(0), e_more.eq(1), ev.eq(0)]
                    m.d.sync += set_out_valid(0)
                with m.If(out_valid & out_ready & out.last & final):
                    m.d.comb += self.release.eq(1)
                    m.d.sync += [state.eq(SUM), emit_f.eq(0), n_emit_f.eq(1), busy.eq(0),
                                 sum_valid.eq(1), epass.eq(0), n_epass.eq(1),
                                 prev_any.eq(person_total != 0)]
                    m.d.sync += set_out_valid(0)
                    cnt = self.counts[parity]
                    fields = {name: psum[name] for name, _ in pcnn_summary_layout}
                    fields.update({
                        "fg_current": cnt.near >= cnt.far, "n_near": cnt.near,
                        "n_far": cnt.far,
                        "person_pixels": person_total,
                        "segments": next_id, "overflow": overflow,
                        "d_cycles": cycles + 1, "d_stalls": stalls + stall_d,
                    })
                    m.d.sync += [sum_data[name].eq(v) for name, v in fields.items()]
            with m.Case(SUM):
                with m.If(self.summary.valid & self.summary.ready):
                    m.d.sync += [sum_valid.eq(0), state.eq(COLLECT), parity.eq(~parity),
                                 have_prev.eq(1), next_id.eq(0), numbered.eq(NUM0),
                                 overflow.eq(0)]
        m.d.comb += [self.summary.valid.eq(sum_valid), self.summary.payload.eq(sum_data)]
        return m


class Detector(wiring.Component):
    """The detection top: depth stream in, per pixel ``(t, seg, person, s)`` and per frame the
    PCNN and detection summary out (:class:`TempDiff` -> ``PcnnEngine`` -> :class:`Select`).
    With ``passes=2`` the selection emits each frame twice, first on ``tap`` (for the part
    stage, ``hw/parts.py``), then on ``o``.

    Members
    -------
    i : In(stream.Signature(depth_in_layout))
    o : Out(stream.Signature(detect_out_layout(params)))
    summary : Out(stream.Signature(detect_summary_layout(dp)))
    tap : Out(stream.Signature(detect_out_layout(params)))
        Only with ``passes=2``.
    """

    def __init__(self, params=DEFAULT, dp=DETECT_DEFAULT, passes=1):
        self._params, self._dp = check_detect(self, params, dp)
        self._passes = passes
        ports = {
            "i": In(stream.Signature(depth_in_layout)),
            "o": Out(stream.Signature(detect_out_layout(params))),
            "summary": Out(stream.Signature(detect_summary_layout(dp))),
        }
        if passes == 2:
            ports["tap"] = Out(stream.Signature(detect_out_layout(params)))
        super().__init__(ports)

    def elaborate(self, platform):
        m = Module()
        p, dp = self._params, self._dp
        m.submodules.diff = diff = TempDiff(p, dp)
        m.submodules.pcnn = eng = PcnnEngine(p)
        m.submodules.select = sel = Select(p, dp, passes=self._passes)
        self._select, self._diff, self._pcnn = sel, diff, eng    # for tests that look inside
        wiring.connect(m, wiring.flipped(self.i), diff.i)
        wiring.connect(m, diff.o, eng.i)
        wiring.connect(m, eng.o, sel.i)
        wiring.connect(m, eng.summary, sel.pcnn_summary)
        wiring.connect(m, sel.o, wiring.flipped(self.o))
        wiring.connect(m, sel.summary, wiring.flipped(self.summary))
        if self._passes == 2:
            wiring.connect(m, sel.tap, wiring.flipped(self.tap))
        m.d.comb += [sel.e_en.eq(diff.e_en), sel.e_addr.eq(diff.e_addr),
                     sel.e_near.eq(diff.e_near), sel.e_gone.eq(diff.e_gone),
                     sel.counts.eq(diff.counts), diff.release.eq(sel.release)]
        return m
