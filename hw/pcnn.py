"""The PCNN segmentation engine (DESIGN.md 3.2, golden model: ``golden/pcnn.py``).

The engine does not build a grid of neurons. It holds the frame in one block RAM and computes
the network's firing times through the equivalent circuit::

    T_i = min(t0_i, max(t1_i, min over similar neighbours j of T_j))

two neuron updates per clock, in raster sweeps that alternate forward and backward and update in
place; the same sweeps relax segment labels to the smallest pixel index of each segment.
"""

from amaranth.hdl import Cat, Const, Module, Mux, Signal
from amaranth.lib import data, stream, wiring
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
    """One neuron's update datapath up to its left neighbour, pipelined (5 stages).

    From a centre's 3x3 window it reduces everything but the left neighbour, as ``golden.pcnn``
    defines the update::

        T = min(t0, max(t1, min over similar neighbours j of T_j))
        L = min(L, min over linked neighbours j of L_j)     (linked: similar, same T, fired)

    to ``h = min(t0, max(t1, m7))`` (``m7``: the minimum over the seven other neighbours) and
    ``b`` (the label minimum of the centre and the seven), in trees of at most two comparator
    levels a stage; ``t0``/``t1`` come from a table of the threshold ramp. The left neighbour's new
    value only exists one cycle before the result is due, so :class:`PcnnEngine` applies it in its
    last stage: ``T = min(h, max(t1, T_left))`` and one label comparison when similar.

    Parameters
    ----------
    params : PcnnParams

    Members
    -------
    en : In(1)
        Clock enable of the whole pipeline.
    valid : In(1)
        Stage 1 holds a real centre.
    centre : In(pcnn_word_layout(params))
        The centre's old word.
    nb : In(pcnn_word_layout(params)).array(8)
        The neighbours in the order of ``golden.pcnn._DIRS`` (row above left to right, left,
        right, row below left to right), as the sweep sees them: new values behind, old ones
        ahead. Only the stimulus of the left one (index 3) is used.
    present : In(8)
        Which neighbours lie inside the frame.
    out_valid, out_centre, h, t1, b, sim_left : Out
        Five enabled cycles later: the centre's valid bit and old word, ``h``, ``t1``, ``b`` and
        whether the left neighbour is similar.
    """

    LATENCY = 5

    def __init__(self, params: PcnnParams = DEFAULT):
        self._params = check_params(self, params)
        word = pcnn_word_layout(params)
        tb, lb = params.t_bits, params.seg_bits
        super().__init__({
            "en": In(1), "valid": In(1), "centre": In(word), "nb": In(word).array(8),
            "present": In(8),
            "out_valid": Out(1), "out_centre": Out(word), "h": Out(tb), "t1": Out(tb),
            "b": Out(lb), "sim_left": Out(1),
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
            cl.append(stage(f"cl{j}", lb, Mux(sim[j] & fired & (nbj.t == c.t), nbj.lab, lmax)))
        c2 = stage("c2", word, c)

        # Stages 2-4: the minima; stage 5: h.
        ramp2 = stage("ramp2", ramp_layout(p), ramp_rd.data)
        ct, cl = halve(ct, tb, "t2_"), halve(cl + [c2.lab], lb, "l2_")
        ct, cl = halve(ct, tb, "t3_"), halve(cl, lb, "l3_")
        (m7,), (b4,) = halve(ct, tb, "t4_"), halve(cl, lb, "l4_")
        ramp4 = carry("ramp", ramp_layout(p), ramp2, 2)
        up = Mux(ramp4.t1 > m7, ramp4.t1, m7)
        m.d.comb += [
            self.h.eq(stage("h5", tb, Mux(ramp4.t0 < up, ramp4.t0, up))),
            self.t1.eq(stage("t1_5", tb, ramp4.t1)),
            self.b.eq(stage("b5", lb, b4)),
            self.out_valid.eq(carry("v", 1, self.valid, 5)),
            self.out_centre.eq(carry("c", word, c2, 4)),
            self.sim_left.eq(carry("sim_left", 1, sim[3], 5)),
        ]
        return m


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

    The frame store holds pixel pairs, and the sweeps update one pair per clock: two
    :class:`Neuron` datapaths, the second pixel's left neighbour being the first one's new value
    of the same cycle. The order of the updates is the raster order of ``golden.pcnn.relax``, so
    pairs change the speed, not the result.

    How a frame is processed:

    1. *Ingest + sweep 1.* Pixels (one per cycle) are converted to stimuli and written to the
       frame store while a forward relaxation sweep runs ``width/2 + 10`` pairs behind the
       input.
    2. *Sweeps.* Backward and forward sweeps alternate (a backward sweep is a forward one on the
       frame turned by 180 degrees: pairs in reverse order, the two pixels of a pair swapped).
       Each updates every pixel's firing time and label in place from its 3x3 window (new values
       behind, old values ahead). Labels only count after a sweep left every firing time
       unchanged (until then each sweep restarts them from the pixel index). The engine stops
       after a sweep that changed nothing, or after ``params.max_sweeps`` (``converged`` = 0).
    3. *Output.* One pixel per cycle from the frame store through an output FIFO, then the
       summary.

    Busy cycles per frame are ``golden.pcnn.frame_cycles(sweeps)``; the summary's ``cycles``
    adds the stall cycles, which ``stalls`` counts.

    Bad framing (see ``golden.pcnn.split_stream``): beats before a ``first`` are dropped and
    counted; ``last`` before the final pixel, or a ``first`` inside a frame, ends the frame as
    ``short`` (the rest is invalid depth; the new ``first`` beat starts the next frame); a final
    pixel without ``last`` sets ``long`` and the rest of that frame is dropped.

    Parameters
    ----------
    params : PcnnParams
        The engine needs an even ``width`` of at least 16 (the row above must be final before
        the window reaches it).

    Members
    -------
    i : In(stream.Signature(depth_in_layout))
        Depth pixels, through a 4-entry input FIFO (``ready`` does not depend on ``valid``).
    o : Out(stream.Signature(pcnn_out_layout(params)))
        Results, raster order, with ``first``/``last``, from an 8-pair FIFO. Full backpressure.
    summary : Out(stream.Signature(pcnn_summary_layout))
        One per frame, valid once its last result pixel has been taken. The engine takes the next
        frame while a summary waits, and stalls only when a second one would overwrite it.
    """

    def __init__(self, params: PcnnParams = DEFAULT):
        self._params = check_params(self, params)
        need = 2 * (Neuron.LATENCY + 3)
        if params.width % 2 or params.width < need:
            self._MustUse__silence = True
            raise ValueError(f"the engine needs an even frame width of at least {need}, not "
                             f"{params.width}")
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
        Wp, Pp = W // 2, P // 2
        word = pcnn_word_layout(p)
        pair = data.ArrayLayout(word, 2)
        res_layout = data.StructLayout({"t": p.t_bits, "seg": p.seg_bits})
        res_pair = data.ArrayLayout(res_layout, 2)
        never = p.never
        LF = BankedStore.LATENCY
        K = Neuron.LATENCY + 1               # the neuron fronts, then the pair stage
        a_start = Wp + 1 + LF                # step at which the stage-1 centre is pair 0
        last_step = Pp - 1 + a_start + K     # step at which the last stage holds the last pair

        m.submodules.store = store = BankedStore(pair, Pp)
        m.submodules.fin = fin = SyncFIFOBuffered(width=depth_in_layout.size, depth=4)
        m.submodules.fout = fout = SyncFIFOBuffered(width=res_pair.size, depth=8)
        m.submodules.nrn0 = nrn0 = Neuron(p)
        m.submodules.nrn1 = nrn1 = Neuron(p)
        t0s, _ = first_times(list(range(256)), p)
        ramp_ports = []
        for k in range(2):
            mem = Memory(shape=p.t_bits, depth=256, init=[int(a) for a in t0s])
            m.submodules[f"ramp_in{k}"] = mem
            ramp_ports.append(mem.read_port())

        # ---- control state
        fwd = Signal(init=1)
        labels_valid = Signal(init=1)
        ch_t = Signal()
        ch_l = Signal()
        sweeps = Signal(8)
        conv = Signal()
        step = Signal(range(last_step + 2))
        fa = Signal(range(Pp))           # real pair address fetched this step
        fa1 = Signal(range(Pp))
        fa2 = Signal(range(Pp))
        fa3 = Signal(range(Pp))          # ... of the pair in `src`
        ax = Signal(range(Wp))           # virtual pair column / row of the stage-1 centre
        ay = Signal(range(H + 1))
        ca = Signal(range(Pp))           # real pair address of the last stage's centre
        started = Signal()
        ended = Signal()
        short = Signal()
        long_ = Signal()
        lane = Signal()                  # ingest: the next pixel is the pair's second
        hold_s = Signal(8)               # ingest: the pair's first stimulus
        apos = Signal(range(P + 1))      # ingest: pixels of this frame assembled so far
        a_more = Signal(init=1)          # apos < P
        a_final = Signal(init=P == 1)    # apos == P - 1
        pq_valid = Signal()              # ingest: an assembled pair waits for the sweep
        pq_s = Signal(16)
        dropped = Signal(16)
        cycles = Signal(32)
        stalls = Signal(32)
        sum_valid = Signal()
        sum_data = Signal(pcnn_summary_layout)
        oa = Signal(range(Pp + 1))       # next pair to read in the output pass
        more = Signal()                  # oa != Pp
        ov = Signal(LF)                  # output reads in flight, one bit per pipeline stage
        olane = Signal()                 # output: sending the pair's second pixel
        ofirst = Signal(init=1)
        olast = Signal()
        opix = Signal(range(P + 1))

        adv = Signal()
        ingest = Signal()
        in_frame = Signal()
        stalled = Signal()

        head = depth_in_layout(fin.r_data)
        m.d.comb += [
            fin.w_data.eq(self.i.payload), fin.w_en.eq(self.i.valid),
            self.i.ready.eq(fin.w_rdy),
            self.summary.valid.eq(sum_valid), self.summary.payload.eq(sum_data),
        ]
        with m.If(self.summary.valid & self.summary.ready):
            m.d.sync += sum_valid.eq(0)

        # ---- output serialiser: pairs from the FIFO, one pixel per beat
        opair = res_pair(fout.r_data)
        cur = Mux(olane, opair[1].as_value(), opair[0].as_value())
        cur = res_layout(cur)
        m.d.comb += [
            self.o.valid.eq(fout.r_rdy),
            self.o.p.t.eq(cur.t), self.o.p.seg.eq(cur.seg),
            self.o.p.first.eq(ofirst), self.o.p.last.eq(olast),
            fout.r_en.eq(self.o.valid & self.o.ready & olane),
        ]
        with m.If(self.o.valid & self.o.ready):
            m.d.sync += [olane.eq(~olane), ofirst.eq(0), olast.eq(opix == P - 2),
                         opix.eq(opix + 1)]

        # ---- control flags: registers set one step ahead from the counters
        fetch_on = Signal(init=1)        # step < Pp
        a_on = Signal()                  # a_start <= step < a_start + Pp
        at_last = Signal()               # step == last_step
        with m.If(adv):
            m.d.sync += at_last.eq(step == last_step - 1)
            with m.If(step == Pp - 1):
                m.d.sync += fetch_on.eq(0)
            with m.If(step == a_start - 1):
                m.d.sync += a_on.eq(1)
            with m.If(step == a_start + Pp - 1):
                m.d.sync += a_on.eq(0)

        # ---- ingest conversion, three stages like the frame store's read latency
        fill = ended | (started & fin.r_rdy & head.first)
        in_depth = Mux(fill, 0, head.depth)
        pix_s = stimulus_of(in_depth, p)
        in_s1 = Signal(16)
        in_s2 = Signal(16)
        in_t2 = Signal(2 * p.t_bits)
        in3 = Signal(pair)
        m.d.comb += [
            ramp_ports[0].addr.eq(pq_s[:8]), ramp_ports[1].addr.eq(pq_s[8:]),
            ramp_ports[0].en.eq(adv), ramp_ports[1].en.eq(adv),
        ]
        with m.If(adv):
            m.d.sync += [
                in_s1.eq(pq_s),
                in_s2.eq(in_s1), in_t2.eq(Cat(ramp_ports[0].data, ramp_ports[1].data)),
                in3[0].s.eq(in_s2[:8]), in3[1].s.eq(in_s2[8:]),
                in3[0].t.eq(in_t2[:p.t_bits]), in3[1].t.eq(in_t2[p.t_bits:]),
                fa1.eq(fa), fa2.eq(fa1), fa3.eq(fa2),
            ]

        # ---- the window source: the pair fetched three steps ago, in virtual lane order, with
        # labels restarted from the pixel index when the previous sweep changed a firing time
        stored = store.r_data
        real_addr = [Cat(Const(0, 1), fa3), Cat(Const(1, 1), fa3)]
        src = Signal(pair)
        for v in range(2):
            r = Mux(fwd, stored[v].as_value(), stored[1 - v].as_value())
            r = word(r)
            addr = Mux(fwd, real_addr[v], real_addr[1 - v])
            m.d.comb += [
                src[v].s.eq(Mux(ingest, in3[v].s, r.s)),
                src[v].t.eq(Mux(ingest, in3[v].t, r.t)),
                src[v].lab.eq(Mux(ingest | ~labels_valid, addr, r.lab)),
            ]

        # ---- window taps for the stage-1 centre pair a: old pairs a+Wp+1 .. a-1, new pairs
        # a-Wp-1 .. a-Wp+1 (from the results)
        def reg(value, name):
            r = Signal(pair, name=name)
            with m.If(adv):
                m.d.sync += r.eq(value)
            return r

        def delay(value, n, name):
            dl = DelayLine(pair, n)
            m.submodules[name] = dl
            m.d.comb += [dl.en.eq(adv), dl.i.eq(value)]
            return dl.o

        prev = Signal(pair)                          # the last stage's previous result
        o_wp1 = src                                  # a + Wp + 1
        o_w = reg(o_wp1, "o_w")                      # a + Wp
        o_wm1 = reg(o_w, "o_wm1")                    # a + Wp - 1
        o_p1 = delay(o_wm1, Wp - 2, "old_line")      # a + 1
        o_0 = reg(o_p1, "o_0")                       # a
        o_m1 = reg(o_0, "o_m1")                      # a - 1 (the stimulus of its second pixel)
        n_wm1 = delay(prev, Wp - K - 2, "new_line")  # a - Wp + 1
        n_w = reg(n_wm1, "n_w")                      # a - Wp
        n_wp1 = reg(n_w, "n_wp1")                    # a - Wp - 1

        left, right = Signal(), Signal(init=Wp > 1)
        top, bottom = Signal(), Signal(init=H > 1)
        one = Const(1, 1)
        lanes = [
            (nrn0, o_0[0],
             [n_wp1[1], n_w[0], n_w[1], o_m1[1], o_0[1], o_wm1[1], o_w[0], o_w[1]],
             [top & left, top, top, left, one, bottom & left, bottom, bottom]),
            (nrn1, o_0[1],
             [n_w[0], n_w[1], n_wm1[0], o_0[0], o_p1[0], o_w[0], o_w[1], o_wp1[0]],
             [top, top, top & right, one, right, bottom, bottom, bottom & right]),
        ]
        for nrn, centre, nbs, present in lanes:
            m.d.comb += [nrn.en.eq(adv), nrn.valid.eq(a_on), nrn.centre.eq(centre)]
            for j in range(8):
                m.d.comb += [nrn.nb[j].eq(nbs[j]), nrn.present[j].eq(present[j])]
        with m.If(adv & a_on):
            with m.If(ax == Wp - 1):
                m.d.sync += [ax.eq(0), ay.eq(ay + 1), left.eq(0), right.eq(Wp > 1), top.eq(1),
                             bottom.eq(ay + 1 != H - 1)]
            with m.Else():
                m.d.sync += [ax.eq(ax + 1), left.eq(1), right.eq(ax + 1 != Wp - 1)]

        # ---- the last two stages: the left neighbours. The first pixel's is the previous
        # pair's second pixel (``prev``, one cycle old); the second pixel's is the first one's
        # new value of the same cycle. The pair stage composes the two updates so that the last
        # stage is one clamp and one comparison deep from ``prev``, like a single neuron:
        #   T0 = median(lo0, prev.t, h0)          if the first pixel links left, else h0
        #   T1 = median(lo1, T0, h1)              if the second links to the first, else h1
        # with lo = t1 (t1 <= t0 and so t1 <= h: the clamps are proper); the composition of two
        # such clamps is a clamp (lo01, hi01), and the labels reduce to comparisons of prev's
        # label with b0 and b1 plus min(b0, b1).
        def pstage(name, shape, value):
            r = Signal(shape, name=name)
            with m.If(adv):
                m.d.sync += r.eq(value)
            return r

        def clip(x, lo, hi):
            up = Mux(x < lo, lo, x)
            return Mux(up > hi, hi, up)

        tb, lb = p.t_bits, p.seg_bits
        lo = [nrn0.t1, nrn1.t1]
        v7 = pstage("v7", 1, nrn0.out_valid)
        c = [pstage(f"c7_{k}", word, n.out_centre) for k, n in enumerate((nrn0, nrn1))]
        h = [pstage(f"h7_{k}", tb, n.h) for k, n in enumerate((nrn0, nrn1))]
        lo7 = pstage("lo7_0", tb, lo[0])
        b = [pstage(f"b7_{k}", lb, n.b) for k, n in enumerate((nrn0, nrn1))]
        sl = [pstage(f"sl7_{k}", 1, n.sim_left) for k, n in enumerate((nrn0, nrn1))]
        lo01 = pstage("lo01", tb, clip(lo[0], lo[1], nrn1.h))
        hi01 = pstage("hi01", tb, clip(nrn0.h, lo[1], nrn1.h))
        m01 = pstage("m01", lb, Mux(nrn0.b < nrn1.b, nrn0.b, nrn1.b))
        # Whether T0 will equal the second pixel's old firing time x (its link test), decided
        # by comparing prev.t with constants only: clip(v, lo, hi) == x iff v <= lo == x, or
        # v >= hi == x, or v == x strictly inside.
        x = nrn1.out_centre.t
        x_lo = pstage("x_lo", 1, x == lo[0])
        x_hi = pstage("x_hi", 1, x == nrn0.h)
        x_in = pstage("x_in", 1, (lo[0] < x) & (x < nrn0.h))

        pt, pl = prev[1].t, prev[1].lab
        t0_new = Mux(sl[0], clip(pt, lo7, h[0]), h[0])
        t1_new = Mux(sl[1], Mux(sl[0], clip(pt, lo01, hi01), hi01), h[1])
        link0 = sl[0] & (c[0].t != never) & (pt == c[0].t)
        take0 = link0 & (pl < b[0])
        l0_new = Mux(take0, pl, b[0])
        t0_is_x = Mux(sl[0], (x_lo & (pt <= lo7)) | (x_hi & (pt >= h[0])) | (x_in & (pt == c[1].t)),
                      h[0] == c[1].t)
        link1 = sl[1] & (c[1].t != never) & t0_is_x
        l1_new = Mux(link1, Mux(take0, Mux(pl < b[1], pl, b[1]), m01), b[1])
        c0, c1 = c
        new = Signal(pair)
        m.d.comb += [
            new[0].s.eq(c0.s), new[0].t.eq(t0_new), new[0].lab.eq(l0_new),
            new[1].s.eq(c1.s), new[1].t.eq(t1_new), new[1].lab.eq(l1_new),
        ]
        out_valid = v7
        # The change flags compare the registered results with the registered old words one
        # cycle later, off the feedback path; the TURN state adds the last pair's comparison.
        prev_old = Signal(pair)
        fresh = Signal()
        with m.If(adv & out_valid):
            m.d.sync += [prev.eq(new), prev_old[0].eq(c0), prev_old[1].eq(c1)]
        m.d.sync += fresh.eq(adv & out_valid)
        pend_t = fresh & ((prev[0].t != prev_old[0].t) | (prev[1].t != prev_old[1].t))
        pend_l = fresh & ((prev[0].lab != prev_old[0].lab) | (prev[1].lab != prev_old[1].lab))
        with m.If(pend_t):
            m.d.sync += ch_t.eq(1)
        with m.If(pend_l):
            m.d.sync += ch_l.eq(1)
        wdata = Signal(pair)
        m.d.comb += [
            wdata[0].eq(Mux(fwd, new[0].as_value(), new[1].as_value())),
            wdata[1].eq(Mux(fwd, new[1].as_value(), new[0].as_value())),
            store.w_addr.eq(ca), store.w_data.eq(wdata), store.w_en.eq(adv & out_valid),
        ]

        def step_addr(a):
            return Mux(fwd, Mux(a == Pp - 1, 0, a + 1), Mux(a == 0, Pp - 1, a - 1))

        with m.If(adv & out_valid):
            m.d.sync += ca.eq(step_addr(ca))

        with m.If(in_frame):
            m.d.sync += cycles.eq(cycles + 1)
            with m.If(stalled):
                m.d.sync += stalls.eq(stalls + 1)

        def start_sweep(forward):
            first_addr = Mux(forward, 0, Pp - 1)
            m.d.sync += [step.eq(0), fwd.eq(forward), fa.eq(first_addr), ca.eq(first_addr),
                         ax.eq(0), ay.eq(0), left.eq(0), right.eq(Wp > 1), top.eq(0),
                         bottom.eq(H > 1), fetch_on.eq(1),
                         a_on.eq(0), at_last.eq(0)]

        m.d.comb += [store.r_addr.eq(fa), store.en.eq(adv)]

        with m.FSM(init="INGEST"):
            with m.State("INGEST"):
                # Sweep 1. A pair assembler cuts the frame out of the input stream, one pixel a
                # cycle, into a one-pair queue; the sweep steps whenever a pair is there, so the
                # pipeline's enable depends on registers only.
                m.d.comb += ingest.eq(1)
                consume = fetch_on & pq_valid
                m.d.comb += adv.eq(Mux(fetch_on, pq_valid, 1))
                can = a_more & (~lane | ~pq_valid | consume)
                take = Signal()
                drop = Signal()
                have = Signal()      # this cycle's pixel is here (taken, or invalid filling)
                need = Signal()
                with m.If(~started):
                    # Waiting for a frame: drop beats until one carries `first`.
                    m.d.comb += [drop.eq(fin.r_rdy & ~head.first),
                                 take.eq(fin.r_rdy & head.first), have.eq(take)]
                    with m.If(drop & (dropped != 0xFFFF)):
                        m.d.sync += dropped.eq(dropped + 1)
                with m.Elif(can & ~fill):
                    m.d.comb += [take.eq(fin.r_rdy), have.eq(fin.r_rdy), need.eq(1)]
                with m.Elif(can):
                    m.d.comb += have.eq(1)
                m.d.comb += [
                    fin.r_en.eq(take | drop),
                    in_frame.eq(started | take),
                    stalled.eq(need & ~fin.r_rdy),
                ]
                with m.If(consume):
                    m.d.sync += pq_valid.eq(0)
                with m.If(have):
                    m.d.sync += [lane.eq(~lane), apos.eq(apos + 1), a_final.eq(apos == P - 2)]
                    with m.If(a_final):
                        m.d.sync += a_more.eq(0)
                    with m.If(~lane):
                        m.d.sync += hold_s.eq(pix_s)
                    with m.Else():
                        m.d.sync += [pq_s.eq(Cat(hold_s, pix_s)), pq_valid.eq(1)]
                with m.If(take):
                    m.d.sync += started.eq(1)
                    with m.If(head.last):
                        m.d.sync += ended.eq(1)
                        with m.If(~a_final):
                            m.d.sync += short.eq(1)
                    with m.Elif(a_final):
                        m.d.sync += long_.eq(1)
                with m.If(started & a_more & ~ended & fin.r_rdy & head.first):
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
                any_t = ch_t | pend_t
                done = labels_valid & ~any_t & ~(ch_l | pend_l)
                m.d.sync += [sweeps.eq(sweeps + 1), ch_t.eq(0), ch_l.eq(0)]
                with m.If(done | (sweeps + 1 == p.max_sweeps)):
                    m.d.sync += [oa.eq(0), more.eq(1), ov.eq(0), conv.eq(done)]
                    m.next = "OUTPUT"
                with m.Else():
                    m.d.sync += labels_valid.eq(~any_t)
                    start_sweep(~fwd)
                    m.next = "SWEEP"
            with m.State("OUTPUT"):
                # Pair reads flow through the store's pipeline into the output FIFO; a read is
                # only issued when the FIFO has room for it and for those in flight, so the FIFO
                # never overflows and, once full, never runs dry while reads are pending.
                inflight = ov[0] + ov[1] + ov[2]
                issue = more & (fout.level + inflight < 8)
                m.d.comb += [store.r_addr.eq(oa), store.en.eq(1), in_frame.eq(1)]
                m.d.sync += ov.eq(Cat(issue, ov[:-1]))
                with m.If(issue):
                    m.d.sync += [oa.eq(oa + 1), more.eq(oa != Pp - 1)]
                rp = Signal(res_pair)
                for v in range(2):
                    m.d.comb += [
                        rp[v].t.eq(stored[v].t),
                        rp[v].seg.eq(Mux(stored[v].t == never, p.no_segment, stored[v].lab)),
                    ]
                m.d.comb += [fout.w_en.eq(ov[LF - 1]), fout.w_data.eq(rp)]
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
                    ch_t.eq(0), ch_l.eq(0), lane.eq(0), apos.eq(0), a_more.eq(1),
                    a_final.eq(P == 1), pq_valid.eq(0),
                    olane.eq(0), ofirst.eq(1), olast.eq(0), opix.eq(0),
                ]
                start_sweep(1)
                m.next = "INGEST"
        return m
