"""The PCNN segmentation engine (DESIGN.md 3.2, golden model: ``golden/pcnn.py``).

The engine does not build a grid of neurons. It holds the frame in one block RAM and computes
the network's firing times through the equivalent circuit::

    T_i = min(t0_i, max(t1_i, min over similar neighbours j of T_j))

one neuron update per clock, in raster sweeps that alternate forward and backward and update in
place; the same sweeps relax segment labels to the smallest pixel index of each segment.
"""

from amaranth.hdl import Module, Mux, Signal
from amaranth.lib import stream, wiring
from amaranth.lib.memory import Memory
from amaranth.lib.wiring import In, Out

from golden.params import DEFAULT, PcnnParams
from golden.pcnn import first_times

from .layouts import (
    depth_in_layout,
    pcnn_out_layout,
    pcnn_summary_layout,
    pcnn_word_layout,
    ramp_layout,
)

__all__ = ["Neuron", "DelayLine", "PcnnEngine", "stimulus_of", "check_params"]


def check_params(component, params):
    """Validate a component's ``params`` before it builds its signature."""
    if not isinstance(params, PcnnParams):
        # The half-built component will never be elaborated; it must not warn about that.
        component._MustUse__silence = True
        raise TypeError(f"params must be a PcnnParams, not {params!r}")
    return params


def stimulus_of(depth, params):
    """Amaranth expression of the stimulus mapping (golden ``stimulus``)."""
    over = Mux(depth > params.near_mm, depth - params.near_mm, 0)
    v = over >> params.shift
    s = 255 - Mux(v > 255, 255, v)
    return Mux(depth == 0, 0, Mux(s < 1, 1, s))


class Neuron(wiring.Component):
    """The update datapath of one neuron: its new firing time and label from its neighbourhood.

    Purely combinational. The eight neighbours come in the order of ``golden.pcnn._DIRS``
    (row above left to right, left, right, row below left to right).

    Parameters
    ----------
    params : PcnnParams

    Members
    -------
    s, t, lab : In
        The centre's stimulus, current firing time and current label.
    t0, t1 : In
        The centre's spontaneous and linking firing times (from the threshold ramp).
    present : In(8)
        Which neighbours lie inside the frame.
    nb_s, nb_t, nb_lab : In(...).array(8)
        The neighbours' stimuli, firing times and labels.
    t_new, lab_new : Out
        ``min(t0, max(t1, min_j T_j))`` over similar neighbours ``j``, and the smallest label of
        the centre and its linked neighbours (similar and with the centre's firing time).
    """

    def __init__(self, params: PcnnParams = DEFAULT):
        self._params = check_params(self, params)
        tb, lb = params.t_bits, params.seg_bits
        super().__init__({
            "s": In(8), "t": In(tb), "lab": In(lb), "t0": In(tb), "t1": In(tb),
            "present": In(8),
            "nb_s": In(8).array(8), "nb_t": In(tb).array(8), "nb_lab": In(lb).array(8),
            "t_new": Out(tb), "lab_new": Out(lb),
        })

    @property
    def params(self):
        return self._params

    def elaborate(self, platform):
        m = Module()
        p = self._params
        sim = []
        for j in range(8):
            diff = Mux(self.s > self.nb_s[j], self.s - self.nb_s[j], self.nb_s[j] - self.s)
            sim.append(self.present[j] & (self.s != 0) & (self.nb_s[j] != 0) & (diff <= p.tau))
        # Balanced trees of minima keep the logic depth at log2(8) comparators.
        cand_t = [Mux(sim[j], self.nb_t[j], p.never) for j in range(8)]
        fired = self.t != p.never
        cand_l = [Mux(sim[j] & fired & (self.nb_t[j] == self.t), self.nb_lab[j],
                      (1 << p.seg_bits) - 1) for j in range(8)]
        cand_l.append(self.lab)
        m_t = _min_tree(m, cand_t, p.t_bits, "mt")
        m_l = _min_tree(m, cand_l, p.seg_bits, "ml")
        up = Mux(self.t1 > m_t, self.t1, m_t)
        m.d.comb += [
            self.t_new.eq(Mux(self.t0 < up, self.t0, up)),
            self.lab_new.eq(m_l),
        ]
        return m


def _min_tree(m, values, width, name):
    level = 0
    while len(values) > 1:
        nxt = []
        for k in range(0, len(values) - 1, 2):
            a, b = values[k], values[k + 1]
            s = Signal(width, name=f"{name}{level}_{k}")
            m.d.comb += s.eq(Mux(a < b, a, b))
            nxt.append(s)
        if len(values) % 2:
            nxt.append(values[-1])
        values = nxt
        level += 1
    return values[0]


class DelayLine(wiring.Component):
    """A fixed delay of ``length`` advances, with a clock enable.

    ``o`` equals the ``i`` of ``length`` enabled cycles ago. Lengths up to 2 are registers; longer
    ones are a ``length - 1`` deep memory (read-before-write, one cycle read latency).

    Members
    -------
    en : In(1)
    i : In(shape)
    o : Out(shape)
    """

    def __init__(self, shape, length):
        if not isinstance(length, int) or length < 0:
            raise ValueError(f"length must be a non-negative int, not {length!r}")
        self._shape = shape
        self._length = length
        super().__init__({"en": In(1), "i": In(shape), "o": Out(shape)})

    def elaborate(self, platform):
        m = Module()
        n = self._length
        if n == 0:
            m.d.comb += self.o.eq(self.i)
        elif n <= 2:
            prev = self.i
            for k in range(n):
                r = Signal.like(self.i, name=f"r{k}")
                with m.If(self.en):
                    m.d.sync += r.eq(prev)
                prev = r
            m.d.comb += self.o.eq(prev)
        else:
            m.submodules.mem = mem = Memory(shape=self._shape, depth=n - 1, init=[])
            wr = mem.write_port()
            rd = mem.read_port()
            ptr = Signal(range(n - 1))
            m.d.comb += [
                wr.addr.eq(ptr), wr.data.eq(self.i), wr.en.eq(self.en),
                rd.addr.eq(ptr), rd.en.eq(self.en),
                self.o.eq(rd.data),
            ]
            with m.If(self.en):
                m.d.sync += ptr.eq(Mux(ptr == n - 2, 0, ptr + 1))
        return m


class PcnnEngine(wiring.Component):
    """PCNN segmentation of depth frames, streaming in and out.

    Takes a depth pixel stream (raster order, ``first``/``last`` markers) and, for each frame,
    streams out per pixel the firing time ``t`` and the canonical segment id ``seg`` (the
    smallest raster index in the segment, ``params.no_segment`` where the neuron never fired),
    then one summary.

    How a frame is processed:

    1. *Ingest + sweep 1.* Pixels are converted to stimuli and written to the frame store while a
       forward relaxation sweep runs ``width + 2`` pixels behind the input.
    2. *Sweeps.* Backward and forward sweeps alternate. Each updates every pixel's firing time and
       label in place from its 3x3 window (new values behind, old values ahead), so a sweep costs
       ``width*height + width + 2`` cycles. Labels only count after a sweep left every firing time
       unchanged (until then each sweep restarts them from the pixel index). The engine stops
       after a sweep that changed nothing, or after ``params.max_sweeps`` (``converged`` = 0).
    3. *Output.* One pixel per cycle from the frame store, then the summary.

    Bad framing (see ``golden.pcnn.split_stream``): beats before a ``first`` are dropped and
    counted; ``last`` before the final pixel, or a ``first`` inside a frame, ends the frame as
    ``short`` (the rest is invalid depth, the new ``first`` beat is kept for the next frame); a
    final pixel without ``last`` sets ``long`` and the rest of that frame is dropped.

    Parameters
    ----------
    params : PcnnParams

    Members
    -------
    i : In(stream.Signature(depth_in_layout))
        Depth pixels. ``ready`` may depend on ``valid`` and the payload (a ``first`` inside a
        frame is held back until the frame is closed).
    o : Out(stream.Signature(pcnn_out_layout(params)))
        Results, raster order, with ``first``/``last``. Full backpressure.
    summary : Out(stream.Signature(pcnn_summary_layout))
        One per frame, valid after its last result pixel. The engine takes the next frame while a
        summary waits, and stalls only when a second summary would overwrite it.

    Latency: a frame's first result appears ``sweeps * (width*height + width + 3) + 1`` busy
    cycles after its first pixel was accepted (see ``golden.pcnn.frame_cycles``).
    """

    def __init__(self, params: PcnnParams = DEFAULT):
        self._params = check_params(self, params)
        super().__init__({
            "i": In(stream.Signature(depth_in_layout)),
            "o": Out(stream.Signature(pcnn_out_layout(params))),
            "summary": Out(stream.Signature(pcnn_summary_layout)),
        })

    @property
    def params(self):
        return self._params

    def elaborate(self, platform):
        m = Module()
        p = self._params
        W, P = p.width, p.pixels
        word = pcnn_word_layout(p)
        never = p.never

        # Frame store, and the threshold-ramp table S -> (t0, t1) with one port for the input
        # conversion and one for the window centre.
        m.submodules.store = store = Memory(shape=word, depth=P, init=[])
        rd = store.read_port()
        wr = store.write_port()
        t0s, t1s = first_times(list(range(256)), p)
        m.submodules.ramp = ramp_mem = Memory(
            shape=ramp_layout(p), depth=256,
            init=[{"t0": int(a), "t1": int(b)} for a, b in zip(t0s, t1s)])
        ramp_in = ramp_mem.read_port()
        ramp_c = ramp_mem.read_port()

        # ---- control state
        fwd = Signal(init=1)           # direction of the current sweep
        labels_valid = Signal(init=1)
        ch_t = Signal()
        ch_l = Signal()
        sweeps = Signal(8)
        step = Signal(range(P + W + 3))  # sweep step: fetch pixel = step, centre = step - W - 2
        fa = Signal(range(P))            # real address of the fetched pixel
        ca = Signal(range(P))            # real address of the centre pixel
        cx = Signal(range(W))
        cy = Signal(range(p.height))
        # ingest framing
        started = Signal()
        ended = Signal()
        short = Signal()
        long_ = Signal()
        dropped = Signal(16)
        cycles = Signal(32)
        stalls = Signal(32)
        # output pass
        oa = Signal(range(P + 1))
        ob = Signal(range(P))
        ov = Signal()
        # summary
        sum_valid = Signal()
        sum_data = Signal(pcnn_summary_layout)
        conv = Signal()

        adv = Signal()                 # the sweep pipeline takes a step this cycle
        ingest = Signal()              # the current sweep is sweep 1 (source = input)
        in_frame = Signal()            # counting cycles for this frame
        stalled = Signal()

        # ---- the source of the window: the pixel fetched in the previous step
        in_s = Signal(8)
        src_addr = Signal(range(P))
        src = Signal(word)
        m.d.comb += src.s.eq(Mux(ingest, in_s, rd.data.s))
        m.d.comb += src.t.eq(Mux(ingest, ramp_in.data.t0, rd.data.t))
        m.d.comb += src.lab.eq(Mux(ingest | ~labels_valid, src_addr, rd.data.lab))

        # ---- window taps: o_k holds the old word of pixel centre+k, n_k the new word of
        # centre-k (pixels already updated in this sweep).
        o_w = Signal(word)      # centre + W
        o_wm1 = Signal(word)    # centre + W - 1
        o_0 = Signal(word)      # centre
        r1 = Signal(word)       # centre - 1 (new)
        n_wm1 = Signal(word)    # centre - W + 1 (new)
        n_w = Signal(word)      # centre - W (new)
        n_wp1 = Signal(word)    # centre - W - 1 (new)
        with m.If(adv):
            m.d.sync += [o_w.eq(src), o_wm1.eq(o_w)]
        m.submodules.old_line = old_line = DelayLine(word, W - 2)
        m.d.comb += [old_line.en.eq(adv), old_line.i.eq(o_wm1)]
        o_1 = old_line.o        # centre + 1
        with m.If(adv):
            m.d.sync += o_0.eq(o_1)
        m.submodules.new_line = new_line = DelayLine(word, W - 2)
        m.d.comb += [new_line.en.eq(adv), new_line.i.eq(r1)]
        m.d.comb += n_wm1.eq(new_line.o)
        with m.If(adv):
            m.d.sync += [n_w.eq(n_wm1), n_wp1.eq(n_w)]
        m.d.comb += [ramp_c.addr.eq(o_1.s), ramp_c.en.eq(adv)]

        # ---- the neuron update
        m.submodules.neuron = nrn = Neuron(p)
        nbs = [n_wp1, n_w, n_wm1, r1, o_1, o_wm1, o_w, src]
        left, right = cx != 0, cx != W - 1
        top, bottom = cy != 0, cy != p.height - 1
        present = [top & left, top, top & right, left, right, bottom & left, bottom,
                   bottom & right]
        m.d.comb += [
            nrn.s.eq(o_0.s), nrn.t.eq(o_0.t), nrn.lab.eq(o_0.lab),
            nrn.t0.eq(ramp_c.data.t0), nrn.t1.eq(ramp_c.data.t1),
        ]
        for j in range(8):
            m.d.comb += [
                nrn.present[j].eq(present[j]),
                nrn.nb_s[j].eq(nbs[j].s), nrn.nb_t[j].eq(nbs[j].t), nrn.nb_lab[j].eq(nbs[j].lab),
            ]
        centre_on = step >= W + 2
        new_word = Signal(word)
        m.d.comb += [new_word.s.eq(o_0.s), new_word.t.eq(nrn.t_new),
                     new_word.lab.eq(nrn.lab_new)]
        with m.If(adv):
            m.d.sync += r1.eq(new_word)
        m.d.comb += [
            wr.addr.eq(ca), wr.data.eq(new_word), wr.en.eq(adv & centre_on),
        ]

        # ---- fetch
        fetch_on = step < P
        beat_ok = Signal()  # the input beat (if any) this fetch needs is here
        take = Signal()     # consume the input beat this cycle
        drop = Signal()     # consume and discard it
        fill = ended | (started & self.i.valid & self.i.p.first)
        in_depth = Mux(fill, 0, self.i.p.depth)
        m.d.comb += [ramp_in.addr.eq(stimulus_of(in_depth, p)), ramp_in.en.eq(adv)]

        # Real addresses run up in forward sweeps and down in backward ones.
        def step_addr(a):
            return Mux(fwd, Mux(a == P - 1, 0, a + 1), Mux(a == 0, P - 1, a - 1))

        out_rd_addr = Signal(range(P))
        m.d.comb += [rd.addr.eq(Mux(adv, fa, out_rd_addr)), rd.en.eq(1)]

        # ---- output stream and summary
        out_adv = ~ov | self.o.ready
        m.d.comb += [
            self.o.valid.eq(ov),
            self.o.p.t.eq(rd.data.t),
            self.o.p.seg.eq(Mux(rd.data.t == never, p.no_segment, rd.data.lab)),
            self.o.p.first.eq(ob == 0),
            self.o.p.last.eq(ob == P - 1),
            self.summary.valid.eq(sum_valid),
            self.summary.p.eq(sum_data),
        ]
        with m.If(self.summary.valid & self.summary.ready):
            m.d.sync += sum_valid.eq(0)

        with m.If(in_frame):
            m.d.sync += cycles.eq(cycles + 1)
            with m.If(stalled):
                m.d.sync += stalls.eq(stalls + 1)

        def start_sweep(forward):
            first_addr = Mux(forward, 0, P - 1)
            m.d.sync += [step.eq(0), fwd.eq(forward), fa.eq(first_addr), ca.eq(first_addr),
                         cx.eq(0), cy.eq(0)]

        with m.FSM(init="INGEST"):
            with m.State("INGEST"):
                # Sweep 1: the fetch takes pixels from the input stream.
                m.d.comb += ingest.eq(1)
                with m.If(~started):
                    # Waiting for a frame: drop beats until one carries `first`.
                    m.d.comb += [
                        drop.eq(self.i.valid & ~self.i.p.first),
                        take.eq(self.i.valid & self.i.p.first),
                        beat_ok.eq(self.i.valid & self.i.p.first),
                    ]
                    with m.If(drop & (dropped != 0xFFFF)):
                        m.d.sync += dropped.eq(dropped + 1)
                with m.Elif(fetch_on & ~fill):
                    m.d.comb += [take.eq(self.i.valid), beat_ok.eq(self.i.valid)]
                with m.Else():
                    m.d.comb += beat_ok.eq(1)
                m.d.comb += [
                    self.i.ready.eq(take | drop),
                    adv.eq(beat_ok),
                    in_frame.eq(started | take),
                    stalled.eq(started & ~beat_ok),
                ]
                with m.If(take):
                    m.d.sync += started.eq(1)
                    with m.If(self.i.p.last):
                        m.d.sync += ended.eq(1)
                        with m.If(step != P - 1):
                            m.d.sync += short.eq(1)
                    with m.Elif(step == P - 1):
                        m.d.sync += long_.eq(1)
                with m.If(started & fetch_on & ~ended & self.i.valid & self.i.p.first):
                    # A new frame begins inside this one: close it as short.
                    m.d.sync += [ended.eq(1), short.eq(1)]
                with m.If(adv & fetch_on):
                    m.d.sync += [in_s.eq(stimulus_of(in_depth, p)), src_addr.eq(fa),
                                 fa.eq(step_addr(fa))]
                with m.If(adv):
                    m.d.sync += step.eq(step + 1)
                    with m.If(step == P + W + 1):
                        m.next = "TURN"
            with m.State("SWEEP"):
                m.d.comb += [adv.eq(1), in_frame.eq(1)]
                with m.If(fetch_on):
                    m.d.sync += [src_addr.eq(fa), fa.eq(step_addr(fa))]
                m.d.sync += step.eq(step + 1)
                with m.If(step == P + W + 1):
                    m.next = "TURN"
            with m.State("TURN"):
                m.d.comb += in_frame.eq(1)
                done = (labels_valid & ~ch_t & ~ch_l) | (sweeps + 1 == p.max_sweeps)
                m.d.sync += [sweeps.eq(sweeps + 1), ch_t.eq(0), ch_l.eq(0)]
                with m.If(done):
                    m.d.sync += [oa.eq(0), ov.eq(0), conv.eq(labels_valid & ~ch_t & ~ch_l)]
                    m.next = "OUTPUT"
                with m.Else():
                    m.d.sync += labels_valid.eq(~ch_t)
                    start_sweep(~fwd)
                    m.next = "SWEEP"
            with m.State("OUTPUT"):
                # Waiting for the previous summary to be taken counts as a stall too.
                m.d.comb += [in_frame.eq(1),
                             stalled.eq((ov & ~self.o.ready) | ((oa == P) & ~ov & sum_valid))]
                m.d.comb += out_rd_addr.eq(Mux(out_adv, oa, ob))
                with m.If(out_adv):
                    m.d.sync += [ov.eq(oa != P), ob.eq(Mux(oa == P, ob, oa))]
                    with m.If(oa != P):
                        m.d.sync += oa.eq(oa + 1)
                    with m.Elif(~sum_valid):
                        m.next = "FINISH"
            with m.State("FINISH"):
                # The last result has been sent; publish the summary and reset for the next frame.
                m.d.sync += [
                    sum_valid.eq(1),
                    sum_data.sweeps.eq(sweeps),
                    sum_data.converged.eq(conv),
                    sum_data.short.eq(short),
                    sum_data.long.eq(long_),
                    sum_data.dropped.eq(dropped),
                    sum_data.cycles.eq(cycles),
                    sum_data.stalls.eq(stalls),
                    started.eq(0), ended.eq(0), short.eq(0), long_.eq(0), dropped.eq(0),
                    cycles.eq(0), stalls.eq(0), sweeps.eq(0), labels_valid.eq(1),
                    ch_t.eq(0), ch_l.eq(0),
                ]
                start_sweep(1)
                m.next = "INGEST"

        with m.If(adv & centre_on):
            m.d.sync += [
                ch_t.eq(ch_t | (nrn.t_new != o_0.t)),
                ch_l.eq(ch_l | (nrn.lab_new != o_0.lab)),
                ca.eq(step_addr(ca)),
                cx.eq(Mux(cx == W - 1, 0, cx + 1)),
            ]
            with m.If(cx == W - 1):
                m.d.sync += cy.eq(cy + 1)
        return m

