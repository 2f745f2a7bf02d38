"""The PCNN segmentation engine (DESIGN.md 3.2, golden model: ``golden/pcnn.py``).

The engine does not build a grid of neurons. It holds the frame in one block RAM and computes
the network's firing times through the equivalent circuit::

    T_i = min(t0_i, max(t1_i, min over similar neighbours j of T_j))

one neuron update per clock, in raster sweeps that alternate forward and backward and update in
place; the same sweeps relax segment labels to the smallest pixel index of each segment.
"""

from amaranth.hdl import Cat, Module, Mux, Signal
from amaranth.lib import stream, wiring
from amaranth.lib.fifo import SyncFIFOBuffered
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

__all__ = ["Neuron", "DelayLine", "BankedStore", "PcnnEngine", "stimulus_of", "check_params"]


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
    """The update datapath of one neuron, pipelined: new firing time and label from the 3x3
    window, one centre per enabled cycle.

    For the centre presented at stage 1 the results appear at ``out`` five enabled cycles later
    (stage 6), computed as ``golden.pcnn`` does::

        T = min(t0, max(t1, min over similar neighbours j of T_j))
        L = min(L, min over linked neighbours j of L_j)     (linked: similar, same T, fired)

    The left neighbour is the previous centre, whose new values only exist one cycle before; so
    stages 1-5 reduce the other seven neighbours to ``H = min(t0, max(t1, m7))`` and a label
    minimum (at most two comparator levels a stage), and stage 6 only applies the left
    neighbour: ``T = min(H, max(t1, T_left))`` (when similar) and one label comparison. That loop
    is the engine's only feedback path.

    Parameters
    ----------
    params : PcnnParams

    Members
    -------
    en : In(1)
        Clock enable of the whole pipeline.
    valid : In(1)
        Stage 1 holds a real centre (else a bubble: nothing is written, nothing counts).
    centre : In(pcnn_word_layout(params))
        The centre's old word (stage 1).
    nb : In(pcnn_word_layout(params)).array(8)
        The neighbours (order of ``golden.pcnn._DIRS``: row above left to right, left, right, row
        below left to right) as the sweep sees them: new values behind, old ones ahead. Only the
        stimulus of the left one (index 3) is used; its new values come from ``prev``.
    present : In(8)
        Which neighbours lie inside the frame.
    out_valid : Out(1)
        Stage 6 holds a real centre.
    out : Out(pcnn_word_layout(params))
        Stage 6: the centre's stimulus with its new firing time and label.
    changed_t, changed_l : Out(1)
        Stage 6: the new firing time / label differ from the old ones.
    prev : Out(pcnn_word_layout(params))
        The previous stage-6 result (registered): the left neighbour of the current one, and the
        source of the engine's row-above line buffer.
    """

    STAGES = 6

    def __init__(self, params: PcnnParams = DEFAULT):
        self._params = check_params(self, params)
        word = pcnn_word_layout(params)
        super().__init__({
            "en": In(1), "valid": In(1), "centre": In(word), "nb": In(word).array(8),
            "present": In(8),
            "out_valid": Out(1), "out": Out(word), "changed_t": Out(1), "changed_l": Out(1),
            "prev": Out(word),
        })

    @property
    def params(self):
        return self._params

    def elaborate(self, platform):
        m = Module()
        p = self._params
        tb, lb = p.t_bits, p.seg_bits
        never, lmax = p.never, (1 << lb) - 1
        word = pcnn_word_layout(p)
        t0s, t1s = first_times(list(range(256)), p)
        m.submodules.ramp = ramp = Memory(
            shape=ramp_layout(p), depth=256,
            init=[{"t0": int(a), "t1": int(b)} for a, b in zip(t0s, t1s)])
        ramp_rd = ramp.read_port()

        def stage(name, shape, value):
            r = Signal(shape, name=name)
            with m.If(self.en):
                m.d.sync += r.eq(value)
            return r

        # Stage 1: similarity and link tests, masked candidates for the seven neighbours.
        c = self.centre
        fired = c.t != never
        sim = []
        for j in range(8):
            s_j = self.nb[j].s
            diff = Mux(c.s > s_j, c.s - s_j, s_j - c.s)
            sim.append(self.present[j] & (c.s != 0) & (s_j != 0) & (diff <= p.tau))
        m.d.comb += [ramp_rd.addr.eq(c.s), ramp_rd.en.eq(self.en)]
        ct, cl = [], []
        for j in (0, 1, 2, 4, 5, 6, 7):
            nbj = self.nb[j]
            ct.append(stage(f"ct{j}", tb, Mux(sim[j], nbj.t, never)))
            cl.append(stage(f"cl{j}", lb,
                            Mux(sim[j] & fired & (nbj.t == c.t), nbj.lab, lmax)))
        v2 = stage("v2", 1, self.valid)
        c2 = stage("c2", word, c)
        sim_left2 = stage("sim_left2", 1, sim[3])

        # Stages 2-5: the minima over the seven neighbours as trees of at most two comparator
        # levels a stage, then H = min(t0, max(t1, m7)).
        def carry(name, shape, value, n):
            for k in range(n):
                value = stage(f"{name}_{k}", shape, value)
            return value

        def halve(values, width, name):
            out = []
            for k in range(0, len(values) - 1, 2):
                a, b = values[k], values[k + 1]
                out.append(stage(f"{name}{k}", width, Mux(a < b, a, b)))
            if len(values) % 2:
                out.append(stage(f"{name}{len(values) - 1}", width, values[-1]))
            return out

        ramp2 = stage("ramp2", ramp_layout(p), ramp_rd.data)
        ct, cl = halve(ct, tb, "t2_"), halve(cl + [c2.lab], lb, "l2_")       # stage 2
        ct, cl = halve(ct, tb, "t3_"), halve(cl, lb, "l3_")                  # stage 3
        (m7,), (b4,) = halve(ct, tb, "t4_"), halve(cl, lb, "l4_")            # stage 4
        ramp4 = carry("ramp", ramp_layout(p), ramp2, 2)
        t0, t1 = ramp4.t0, ramp4.t1
        up = Mux(t1 > m7, t1, m7)
        h4 = stage("h5", tb, Mux(t0 < up, t0, up))                           # stage 5
        lo4 = stage("lo5", tb, t1)
        b4 = stage("b5", lb, b4)
        v4 = carry("v", 1, v2, 4)
        c4 = carry("c", word, c2, 4)
        sim_left4 = carry("sim_left", 1, sim_left2, 4)

        # Stage 6: the left neighbour (the previous result), a clamp and one comparison.
        prev = Signal(word)
        t_new = Signal(tb)
        lab_new = Signal(lb)
        # (Selecting h4 outright when the left neighbour is not similar also keeps a 4-state
        # simulator from seeing an unknown ``prev`` through the comparisons.)
        clamp_lo = Mux(lo4 > prev.t, lo4, prev.t)
        m.d.comb += t_new.eq(Mux(sim_left4 & (clamp_lo < h4), clamp_lo, h4))
        link_left = sim_left4 & (c4.t != never) & (prev.t == c4.t)
        m.d.comb += lab_new.eq(Mux(link_left & (prev.lab < b4), prev.lab, b4))
        m.d.comb += [
            self.out_valid.eq(v4),
            self.out.s.eq(c4.s), self.out.t.eq(t_new), self.out.lab.eq(lab_new),
            self.changed_t.eq(t_new != c4.t),
            self.changed_l.eq(lab_new != c4.lab),
            self.prev.eq(prev),
        ]
        with m.If(self.en & v4):
            m.d.sync += prev.eq(self.out)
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

    ``o`` equals the ``i`` of ``length`` enabled cycles ago. Lengths up to 3 are registers;
    longer ones are a ``length - 2`` deep memory (read-before-write, one cycle read latency)
    followed by a register, so a block RAM's slow clock-to-output ends at a flip-flop.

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
        if n <= 3:
            prev = self.i
            for k in range(n):
                r = Signal.like(self.i, name=f"r{k}")
                with m.If(self.en):
                    m.d.sync += r.eq(prev)
                prev = r
            m.d.comb += self.o.eq(prev)
        else:
            m.submodules.mem = mem = Memory(shape=self._shape, depth=n - 2, init=[])
            wr = mem.write_port()
            rd = mem.read_port()
            ptr = Signal(range(n - 2))
            out = Signal.like(self.i)
            m.d.comb += [
                wr.addr.eq(ptr), wr.data.eq(self.i), wr.en.eq(self.en),
                rd.addr.eq(ptr), rd.en.eq(self.en),
                self.o.eq(out),
            ]
            with m.If(self.en):
                m.d.sync += [ptr.eq(Mux(ptr == n - 3, 0, ptr + 1)), out.eq(rd.data)]
        return m


class BankedStore(wiring.Component):
    """A frame-sized 1R1W memory built from banks of ``bank_depth`` words, with registered bank
    outputs so that the block RAMs' slow clock-to-output never meets the bank multiplexer in one
    cycle.

    Read latency: ``r_data`` holds the word at the ``r_addr`` given three enabled cycles before
    (``en`` gates all three stages). Writes take effect one cycle after ``w_en`` (the write
    address and data are registered); a read issued after that sees the new word.

    Members
    -------
    en : In(1)
    r_addr : In(range(depth))
    r_data : Out(shape)
    w_addr : In(range(depth))
    w_data : In(shape)
    w_en : In(1)
    """

    LATENCY = 3

    def __init__(self, shape, depth, bank_depth=2048):
        if depth < 1:
            raise ValueError(f"depth must be >= 1, not {depth}")
        self._shape = shape
        self._depth = depth
        self._bank_depth = min(bank_depth, depth)
        super().__init__({
            "en": In(1), "r_addr": In(range(depth)), "r_data": Out(shape),
            "w_addr": In(range(depth)), "w_data": In(shape), "w_en": In(1),
        })

    def elaborate(self, platform):
        m = Module()
        bd = self._bank_depth
        nbanks = (self._depth + bd - 1) // bd
        abits = (bd - 1).bit_length()
        wa = Signal(range(self._depth))
        wd = Signal.like(self.w_data)
        we = Signal()
        m.d.sync += [wa.eq(self.w_addr), wd.eq(self.w_data), we.eq(self.w_en)]
        sel1 = Signal(range(nbanks))
        sel2 = Signal(range(nbanks))
        with m.If(self.en):
            m.d.sync += [sel1.eq(self.r_addr >> abits), sel2.eq(sel1)]
        outs = []
        for k in range(nbanks):
            depth_k = min(bd, self._depth - k * bd)
            mem = Memory(shape=self._shape, depth=depth_k, init=[])
            m.submodules[f"bank{k}"] = mem
            rd = mem.read_port()
            wr = mem.write_port()
            m.d.comb += [
                rd.addr.eq(self.r_addr[:abits] if nbanks > 1 else self.r_addr),
                rd.en.eq(self.en),
                wr.addr.eq(wa[:abits] if nbanks > 1 else wa),
                wr.data.eq(wd),
                wr.en.eq(we & ((wa >> abits) == k)),
            ]
            q = Signal.like(self.r_data, name=f"q{k}")
            with m.If(self.en):
                m.d.sync += q.eq(rd.data)
            outs.append(q)
        out = Signal.like(self.r_data)
        with m.If(self.en):
            with m.Switch(sel2):
                for k, q in enumerate(outs):
                    with m.Case(k):
                        m.d.sync += out.eq(q)
        m.d.comb += self.r_data.eq(out)
        return m


class PcnnEngine(wiring.Component):
    """PCNN segmentation of depth frames, streaming in and out.

    Takes a depth pixel stream (raster order, ``first``/``last`` markers) and, for each frame,
    streams out per pixel the firing time ``t`` and the canonical segment id ``seg`` (the
    smallest raster index in the segment, ``params.no_segment`` where the neuron never fired),
    then one summary.

    How a frame is processed:

    1. *Ingest + sweep 1.* Pixels are converted to stimuli and written to the frame store while a
       forward relaxation sweep runs ``width + 9`` pixels behind the input.
    2. *Sweeps.* Backward and forward sweeps alternate. Each updates every pixel's firing time and
       label in place from its 3x3 window (new values behind, old values ahead; see
       :class:`Neuron`), one pixel per cycle. Labels only count after a sweep left every firing
       time unchanged (until then each sweep restarts them from the pixel index). The engine
       stops after a sweep that changed nothing, or after ``params.max_sweeps`` (``converged``
       = 0).
    3. *Output.* One pixel per cycle from the frame store through an output FIFO, then the
       summary.

    Cycle counts are those of ``golden.pcnn.frame_cycles`` plus the stall cycles.

    Bad framing (see ``golden.pcnn.split_stream``): beats before a ``first`` are dropped and
    counted; ``last`` before the final pixel, or a ``first`` inside a frame, ends the frame as
    ``short`` (the rest is invalid depth; the new ``first`` beat starts the next frame); a final
    pixel without ``last`` sets ``long`` and the rest of that frame is dropped.

    Parameters
    ----------
    params : PcnnParams
        The engine needs ``width >= 7`` (the row above must be final before the window
        reaches it).

    Members
    -------
    i : In(stream.Signature(depth_in_layout))
        Depth pixels, through a 4-entry input FIFO (``ready`` does not depend on ``valid``).
    o : Out(stream.Signature(pcnn_out_layout(params)))
        Results, raster order, with ``first``/``last``, from an 8-entry FIFO. Full backpressure.
    summary : Out(stream.Signature(pcnn_summary_layout))
        One per frame, valid once its last result pixel has been taken. The engine takes the next
        frame while a summary waits, and stalls only when a second one would overwrite it.
    """

    def __init__(self, params: PcnnParams = DEFAULT):
        self._params = check_params(self, params)
        if params.width < Neuron.STAGES + 1:
            self._MustUse__silence = True
            raise ValueError(f"the engine needs a frame width of at least {Neuron.STAGES + 1}, "
                             f"not {params.width}")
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
        W, H, P = p.width, p.height, p.pixels
        word = pcnn_word_layout(p)
        out_layout = pcnn_out_layout(p)
        never = p.never
        LF = BankedStore.LATENCY
        K = Neuron.STAGES - 1
        a_start = W + 1 + LF                 # step at which the stage-1 centre is pixel 0
        last_step = P - 1 + a_start + K      # step at which the last stage holds pixel P-1

        m.submodules.store = store = BankedStore(word, P)
        m.submodules.fin = fin = SyncFIFOBuffered(width=depth_in_layout.size, depth=4)
        m.submodules.fout = fout = SyncFIFOBuffered(width=out_layout.size, depth=8)
        m.submodules.neuron = nrn = Neuron(p)
        t0s, _ = first_times(list(range(256)), p)
        m.submodules.ramp_in = ramp_mem = Memory(shape=p.t_bits, depth=256,
                                                 init=[int(a) for a in t0s])
        ramp_in = ramp_mem.read_port()

        # ---- control state
        fwd = Signal(init=1)
        labels_valid = Signal(init=1)
        ch_t = Signal()
        ch_l = Signal()
        sweeps = Signal(8)
        conv = Signal()
        step = Signal(range(last_step + 2))
        fa = Signal(range(P))            # real address of the pixel fetched this step
        fa1 = Signal(range(P))
        fa2 = Signal(range(P))
        fa3 = Signal(range(P))           # ... of the pixel in `src`
        ax = Signal(range(W))            # virtual coordinates of the stage-1 centre
        ay = Signal(range(H + 1))
        ca = Signal(range(P))            # real address of the last stage's centre
        started = Signal()
        ended = Signal()
        short = Signal()
        long_ = Signal()
        dropped = Signal(16)
        cycles = Signal(32)
        stalls = Signal(32)
        sum_valid = Signal()
        sum_data = Signal(pcnn_summary_layout)
        oa = Signal(range(P + 1))        # next address to read in the output pass
        more = Signal()                  # oa != P
        ov = Signal(LF)                  # output reads in flight, one bit per pipeline stage
        oaddr = [Signal(range(P), name=f"oaddr{k}") for k in range(LF)]

        adv = Signal()
        ingest = Signal()
        in_frame = Signal()
        stalled = Signal()

        head = depth_in_layout(fin.r_data)
        m.d.comb += [
            fin.w_data.eq(self.i.payload), fin.w_en.eq(self.i.valid),
            self.i.ready.eq(fin.w_rdy),
            self.o.valid.eq(fout.r_rdy), self.o.payload.eq(fout.r_data),
            fout.r_en.eq(self.o.ready),
            self.summary.valid.eq(sum_valid), self.summary.payload.eq(sum_data),
        ]
        with m.If(self.summary.valid & self.summary.ready):
            m.d.sync += sum_valid.eq(0)

        # ---- ingest conversion: three stages, like the frame store's read latency
        # Control flags are registers, set one step ahead from the counters, so no counter
        # comparison sits in front of the pipeline's enable.
        fetch_on = Signal(init=1)        # step < P
        final_fetch = Signal()           # step == P - 1
        a_on = Signal()                  # the stage-1 centre is a pixel: a_start <= step < +P
        at_last = Signal()               # step == last_step
        with m.If(adv):
            m.d.sync += [final_fetch.eq(step == P - 2), at_last.eq(step == last_step - 1)]
            with m.If(step == P - 1):
                m.d.sync += fetch_on.eq(0)
            with m.If(step == a_start - 1):
                m.d.sync += a_on.eq(1)
            with m.If(step == a_start + P - 1):
                m.d.sync += a_on.eq(0)
        fill = ended | (started & fin.r_rdy & head.first)
        in_depth = Mux(fill, 0, head.depth)
        in_s1 = Signal(8)
        in_s2 = Signal(8)
        in_t2 = Signal(p.t_bits)
        in3 = Signal(word)
        m.d.comb += [ramp_in.addr.eq(stimulus_of(in_depth, p)), ramp_in.en.eq(adv)]
        with m.If(adv):
            m.d.sync += [
                in_s1.eq(stimulus_of(in_depth, p)),
                in_s2.eq(in_s1), in_t2.eq(ramp_in.data),
                in3.s.eq(in_s2), in3.t.eq(in_t2),
                fa1.eq(fa), fa2.eq(fa1), fa3.eq(fa2),
            ]

        # ---- the window source: the word of pixel (step - 3), with labels restarted from the
        # pixel index when the previous sweep changed a firing time
        src = Signal(word)
        m.d.comb += [
            src.s.eq(Mux(ingest, in3.s, store.r_data.s)),
            src.t.eq(Mux(ingest, in3.t, store.r_data.t)),
            src.lab.eq(Mux(ingest | ~labels_valid, fa3, store.r_data.lab)),
        ]

        # ---- window taps for the stage-1 centre a: old words of a+W+1 .. a-1, new words of
        # a-W-1 .. a-W+1 (from the neuron's results)
        def reg(value, name):
            r = Signal(word, name=name)
            with m.If(adv):
                m.d.sync += r.eq(value)
            return r

        def delay(value, n, name):
            dl = DelayLine(word, n)
            m.submodules[name] = dl
            m.d.comb += [dl.en.eq(adv), dl.i.eq(value)]
            return dl.o

        o_wp1 = src                                  # a + W + 1
        o_w = reg(o_wp1, "o_w")                      # a + W
        o_wm1 = reg(o_w, "o_wm1")                    # a + W - 1
        o_p1 = delay(o_wm1, W - 2, "old_line")       # a + 1
        o_0 = reg(o_p1, "o_0")                       # a
        o_m1 = reg(o_0, "o_m1")                      # a - 1 (its stimulus only)
        n_wm1 = delay(nrn.prev, W - K - 2, "new_line")   # a - W + 1
        n_w = reg(n_wm1, "n_w")                      # a - W
        n_wp1 = reg(n_w, "n_wp1")                    # a - W - 1

        left, right = Signal(), Signal(init=1)
        top, bottom = Signal(), Signal(init=1)
        present = [top & left, top, top & right, left, right, bottom & left, bottom,
                   bottom & right]
        m.d.comb += [nrn.en.eq(adv), nrn.valid.eq(a_on), nrn.centre.eq(o_0)]
        for j, tap in enumerate([n_wp1, n_w, n_wm1, o_m1, o_p1, o_wm1, o_w, o_wp1]):
            m.d.comb += [nrn.nb[j].eq(tap), nrn.present[j].eq(present[j])]
        m.d.comb += [
            store.w_addr.eq(ca), store.w_data.eq(nrn.out), store.w_en.eq(adv & nrn.out_valid),
        ]
        with m.If(adv & a_on):
            with m.If(ax == W - 1):
                m.d.sync += [ax.eq(0), ay.eq(ay + 1), left.eq(0), right.eq(1), top.eq(1),
                             bottom.eq(ay + 1 != H - 1)]
            with m.Else():
                m.d.sync += [ax.eq(ax + 1), left.eq(1), right.eq(ax + 1 != W - 1)]

        def step_addr(a):
            return Mux(fwd, Mux(a == P - 1, 0, a + 1), Mux(a == 0, P - 1, a - 1))

        with m.If(adv & nrn.out_valid):
            m.d.sync += [
                ch_t.eq(ch_t | nrn.changed_t),
                ch_l.eq(ch_l | nrn.changed_l),
                ca.eq(step_addr(ca)),
            ]

        with m.If(in_frame):
            m.d.sync += cycles.eq(cycles + 1)
            with m.If(stalled):
                m.d.sync += stalls.eq(stalls + 1)

        def start_sweep(forward):
            first_addr = Mux(forward, 0, P - 1)
            m.d.sync += [step.eq(0), fwd.eq(forward), fa.eq(first_addr), ca.eq(first_addr),
                         ax.eq(0), ay.eq(0), left.eq(0), right.eq(1), top.eq(0), bottom.eq(1),
                         fetch_on.eq(1), final_fetch.eq(0), a_on.eq(0), at_last.eq(0)]

        # Default: the frame store's read pipeline follows the sweep.
        m.d.comb += [store.r_addr.eq(fa), store.en.eq(adv)]

        with m.FSM(init="INGEST"):
            with m.State("INGEST"):
                m.d.comb += ingest.eq(1)
                take = Signal()
                drop = Signal()
                need = Signal()
                with m.If(~started):
                    # Waiting for a frame: drop beats until one carries `first`.
                    m.d.comb += [drop.eq(fin.r_rdy & ~head.first),
                                 take.eq(fin.r_rdy & head.first),
                                 adv.eq(fin.r_rdy & head.first)]
                    with m.If(drop & (dropped != 0xFFFF)):
                        m.d.sync += dropped.eq(dropped + 1)
                with m.Elif(fetch_on & ~fill):
                    m.d.comb += [take.eq(fin.r_rdy), adv.eq(fin.r_rdy), need.eq(1)]
                with m.Else():
                    m.d.comb += adv.eq(1)
                m.d.comb += [
                    fin.r_en.eq(take | drop),
                    in_frame.eq(started | take),
                    stalled.eq(need & ~fin.r_rdy),
                ]
                with m.If(take):
                    m.d.sync += started.eq(1)
                    with m.If(head.last):
                        m.d.sync += ended.eq(1)
                        with m.If(~final_fetch):
                            m.d.sync += short.eq(1)
                    with m.Elif(final_fetch):
                        m.d.sync += long_.eq(1)
                with m.If(started & fetch_on & ~ended & fin.r_rdy & head.first):
                    # A new frame begins inside this one: close this one as short.
                    m.d.sync += [ended.eq(1), short.eq(1)]
                with m.If(adv):
                    m.d.sync += step.eq(step + 1)
                    with m.If(fetch_on):
                        m.d.sync += fa.eq(step_addr(fa))
                    with m.If(at_last):
                        m.next = "TURN"
            with m.State("SWEEP"):
                m.d.comb += [adv.eq(1), in_frame.eq(1)]
                m.d.sync += step.eq(step + 1)
                with m.If(fetch_on):
                    m.d.sync += fa.eq(step_addr(fa))
                with m.If(at_last):
                    m.next = "TURN"
            with m.State("TURN"):
                m.d.comb += in_frame.eq(1)
                done = labels_valid & ~ch_t & ~ch_l
                m.d.sync += [sweeps.eq(sweeps + 1), ch_t.eq(0), ch_l.eq(0)]
                with m.If(done | (sweeps + 1 == p.max_sweeps)):
                    m.d.sync += [oa.eq(0), more.eq(1), ov.eq(0), conv.eq(done)]
                    m.next = "OUTPUT"
                with m.Else():
                    m.d.sync += labels_valid.eq(~ch_t)
                    start_sweep(~fwd)
                    m.next = "SWEEP"
            with m.State("OUTPUT"):
                # Reads flow through the store's pipeline into the output FIFO; a read is only
                # issued when the FIFO has room for it and for those in flight, so the FIFO
                # never overflows and, once full, never runs dry while reads are pending.
                inflight = ov[0] + ov[1] + ov[2]
                issue = more & (fout.level + inflight < 8)
                m.d.comb += [store.r_addr.eq(oa), store.en.eq(1), in_frame.eq(1)]
                m.d.sync += [ov.eq(Cat(issue, ov[:-1])), oaddr[0].eq(oa)]
                m.d.sync += [oaddr[k].eq(oaddr[k - 1]) for k in range(1, LF)]
                with m.If(issue):
                    m.d.sync += [oa.eq(oa + 1), more.eq(oa != P - 1)]
                r = store.r_data
                res = Signal(out_layout)
                m.d.comb += [
                    res.t.eq(r.t),
                    res.seg.eq(Mux(r.t == never, p.no_segment, r.lab)),
                    res.first.eq(oaddr[LF - 1] == 0),
                    res.last.eq(oaddr[LF - 1] == P - 1),
                    fout.w_en.eq(ov[LF - 1]),
                    fout.w_data.eq(res),
                ]
                drained = ~more & (inflight == 0) & (fout.level == 0)
                m.d.comb += stalled.eq((self.o.valid & ~self.o.ready) | (drained & sum_valid))
                with m.If(drained & ~sum_valid):
                    m.next = "FINISH"
            with m.State("FINISH"):
                # The last result has been taken; publish the summary, reset for the next frame.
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
        return m
