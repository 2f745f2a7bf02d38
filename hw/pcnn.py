"""The PCNN segmentation engine (DESIGN.md 3.2, golden model: ``golden/pcnn.py``).

The engine does not build a grid of neurons. It holds the frame in one block RAM and computes
the network's firing times through the equivalent circuit::

    T_i = min(t0_i, max(t1_i, min over similar neighbours j of T_j))

``params.lanes`` neuron updates per clock, in raster sweeps that alternate forward and backward
and update in place; the same sweeps relax segment labels to the smallest pixel index of each
segment.
"""

from amaranth.hdl import Array, Cat, Const, Module, Mux, Signal, Value
from amaranth.lib import data, stream, wiring
from amaranth.lib.fifo import SyncFIFOBuffered
from amaranth.lib.memory import Memory
from amaranth.lib.wiring import In, Out

from golden.params import DEFAULT, NEURON_STAGES, PcnnParams, min_width
from golden.pcnn import first_times, pipeline_lag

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
    """One neuron's update datapath up to its left neighbour, pipelined (6 stages).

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
        Six enabled cycles later: the centre's valid bit and old word, ``h``, ``t1``, ``b`` and
        whether the left neighbour is similar.
    """

    LATENCY = NEURON_STAGES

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

        # Stage 1: the similarity tests and the firing-time comparisons, registered with the
        # neighbours' words; stage 2: the masked candidates for the seven neighbours. (One
        # stage until session 36: its registers were the engine's slowest endpoints.)
        c = self.centre
        sim = []
        for j in range(8):
            s_j = self.nb[j].s
            diff = Mux(c.s > s_j, c.s - s_j, s_j - c.s)
            sim.append(self.present[j] & (c.s != 0) & (s_j != 0) & (diff <= p.tau))
        m.d.comb += [ramp_rd.addr.eq(c.s), ramp_rd.en.eq(self.en)]
        c1 = stage("c1", word, c)
        fired1 = stage("fired1", 1, c.t != never)
        ct, cl = [], []
        for j in (0, 1, 2, 4, 5, 6, 7):
            nbj = self.nb[j]
            sim1 = stage(f"sim1_{j}", 1, sim[j])
            same1 = stage(f"same1_{j}", 1, nbj.t == c.t)
            t1j = stage(f"nt1_{j}", tb, nbj.t)
            l1j = stage(f"nl1_{j}", lb, nbj.lab)
            ct.append(stage(f"ct{j}", tb, Mux(sim1, t1j, never)))
            cl.append(stage(f"cl{j}", lb, Mux(sim1 & fired1 & same1, l1j, lmax)))
        c2 = stage("c2", word, c1)

        # Stages 3-5: the minima; stage 6: h.
        ramp2 = stage("ramp2", ramp_layout(p), ramp_rd.data)
        ct, cl = halve(ct, tb, "t2_"), halve(cl + [c2.lab], lb, "l2_")
        ct, cl = halve(ct, tb, "t3_"), halve(cl, lb, "l3_")
        (m7,), (b4,) = halve(ct, tb, "t4_"), halve(cl, lb, "l4_")
        ramp4 = carry("ramp", ramp_layout(p), ramp2, 3)
        up = Mux(ramp4.t1 > m7, ramp4.t1, m7)
        m.d.comb += [
            self.h.eq(stage("h5", tb, Mux(ramp4.t0 < up, ramp4.t0, up))),
            self.t1.eq(stage("t1_5", tb, ramp4.t1)),
            self.b.eq(stage("b5", lb, b4)),
            self.out_valid.eq(carry("v", 1, self.valid, self.LATENCY)),
            self.out_centre.eq(carry("c", word, c2, self.LATENCY - 2)),
            self.sim_left.eq(carry("sim_left", 1, sim[3], self.LATENCY)),
        ]
        return m


class DelayLine(wiring.Component):
    """A fixed delay of ``length`` advances, with a clock enable.

    ``o`` equals the ``i`` of ``length`` enabled cycles ago. Lengths up to 3 are registers.
    Longer ones keep ``length - 2`` words in a memory and register its word twice: up to
    :attr:`BANKED_DEPTH` words, in banks of 16 (LUT RAM, read without a clock) whose words are
    registered before the bank multiplexer and again after it, so that neither the LUT RAM's
    read nor the multiplexer meets the other in one cycle (the PCNN engine's line buffers,
    whose read through a 3-way multiplexer was among the chip's slowest paths); deeper ones
    in one memory read with a clock (a block RAM: its slow clock-to-output ends at a
    flip-flop) and a register.

    Members
    -------
    en : In(1)
    i : In(shape)
    o : Out(shape)
    """

    #: The deepest memory built in banks of 16 words.
    BANKED_DEPTH = 128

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
            return m
        depth = n - 2
        ptr = Signal(range(depth))
        out = Signal.like(self.i)
        m.d.comb += self.o.eq(out)
        with m.If(self.en):
            m.d.sync += ptr.eq(Mux(ptr == depth - 1, 0, ptr + 1))
        if depth > self.BANKED_DEPTH:
            m.submodules.mem = mem = Memory(shape=self._shape, depth=depth, init=[])
            wr = mem.write_port()
            rd = mem.read_port()
            m.d.comb += [wr.addr.eq(ptr), wr.data.eq(self.i), wr.en.eq(self.en),
                         rd.addr.eq(ptr), rd.en.eq(self.en)]
            with m.If(self.en):
                m.d.sync += out.eq(rd.data)
            return m
        # each bank's word at the pointer (the old one: a write lands at the clock edge) is
        # registered with the pointer's bank, then the bank's word is selected into `out`
        nbanks = (depth + 15) // 16
        lo = ptr[:4]
        hi = ptr[4:]
        hi_d = Signal(range(nbanks))     # the bank of the words in `q*`
        qs = []
        for k in range(nbanks):
            mem = Memory(shape=self._shape, depth=16, init=[])
            m.submodules[f"bank{k}"] = mem
            wr = mem.write_port()
            rd = mem.read_port(domain="comb")
            q = Signal.like(self.i, name=f"q{k}")
            m.d.comb += [wr.addr.eq(lo), wr.data.eq(self.i),
                         wr.en.eq(self.en & (hi == k) if nbanks > 1 else self.en),
                         rd.addr.eq(lo)]
            with m.If(self.en):
                m.d.sync += q.eq(rd.data)
            qs.append(q)
        with m.If(self.en):
            if nbanks > 1:
                m.d.sync += [hi_d.eq(hi), out.eq(Array(qs)[hi_d])]
            else:
                m.d.sync += out.eq(qs[0])
        return m


#: Tests only: a :class:`BankedStore` built with ``rw_check=False`` (or an
#: :func:`unchecked_memory`) returns the word of a read issued at the address of a landing
#: write inverted (the block RAMs' is undefined then).
POISON_COLLISIONS = False
#: Tests only: a list, or None. Every :func:`unchecked_memory` elaborated appends its
#: ``(name, read port, write port)`` to it.
UNCHECKED_MEMORIES = None


def collision_word(m, rd, wr, name):
    """The data of the memory read port ``rd``; with :data:`POISON_COLLISIONS` (tests only),
    inverted after a read issued at the address that the write port ``wr`` writes in that
    cycle: the tests' model of a block RAM built without Yosys' read-before-write emulation,
    whose word is undefined then."""
    if not POISON_COLLISIONS:
        return rd.data
    hit = Signal(name=f"{name}_hit")
    with m.If(rd.en):
        m.d.sync += hit.eq(wr.en & (rd.addr == wr.addr))
    return Mux(hit, ~Value.cast(rd.data), rd.data)


def unchecked_memory(m, name, shape, depth):
    """A memory with one synchronous read port and one write port, built without Yosys'
    read-before-write emulation (the attribute ``no_rw_check``; see :class:`BankedStore`): the
    user promises never to use the word of a read issued at the address written in that cycle.
    Returns ``(rd, wr, data)``: the ports, and the read data to use (:func:`collision_word`)."""
    mem = Memory(shape=shape, depth=depth, init=[], attrs={"no_rw_check": 1})
    m.submodules[name] = mem
    rd, wr = mem.read_port(), mem.write_port()
    if UNCHECKED_MEMORIES is not None:
        UNCHECKED_MEMORIES.append((name, rd, wr))
    return rd, wr, collision_word(m, rd, wr, name)


class BankedStore(wiring.Component):
    """A frame-sized 1R1W memory built from banks of ``bank_depth`` words, with registered bank
    outputs so that the block RAMs' slow clock-to-output never meets the bank multiplexer in one
    cycle.

    Read latency: ``r_data`` holds the word at the ``r_addr`` given three enabled cycles before
    (``en`` gates all three stages). Writes take effect one cycle after ``w_en`` (the write
    address and data are registered); a read issued after that sees the new word.

    With ``en_copies`` = n > 1, ``en`` is n copies of one enable, all bits equal (the user
    builds them apart, so that no one net reaches every bank): the banks are split into n
    groups in order, group k enabled by bit k; the bank select and the output register by
    bit 0.

    With ``rw_check=False`` the user promises that no read is issued at the address whose write
    lands in that cycle (``w_en`` the cycle before, at that ``w_addr``): the block RAMs' word
    is undefined then. The banks carry Yosys' ``no_rw_check``, and Yosys maps them without its
    emulation of a read before a write on another port (a register of the write data and a
    multiplexer after every bank output bit, on the way into the bank output registers).
    The simulators still read the old word (or, with :data:`POISON_COLLISIONS`, a wrong one:
    the tests' model of the block RAMs, so that a design that uses such a word fails them).

    Members
    -------
    en : In(en_copies)
    r_addr : In(range(depth))
    r_data : Out(shape)
    w_addr : In(range(depth))
    w_data : In(shape)
    w_en : In(1)
    """

    LATENCY = 3

    def __init__(self, shape, depth, bank_depth=2048, en_copies=1, rw_check=True):
        if depth < 1:
            raise ValueError(f"depth must be >= 1, not {depth}")
        if en_copies < 1:
            raise ValueError(f"en_copies must be >= 1, not {en_copies}")
        self._shape = shape
        self._depth = depth
        self._bank_depth = min(bank_depth, depth)
        self._en_copies = en_copies
        self._rw_check = rw_check
        super().__init__({
            "en": In(en_copies), "r_addr": In(range(depth)), "r_data": Out(shape),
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
        self._wa, self._we = wa, we                  # for tests: the write the banks see
        sel1 = Signal(range(nbanks))
        sel2 = Signal(range(nbanks))
        en0 = self.en[0]
        with m.If(en0):
            m.d.sync += [sel1.eq(self.r_addr >> abits), sel2.eq(sel1)]
        outs = []
        for k in range(nbanks):
            depth_k = min(bd, self._depth - k * bd)
            en_k = self.en[k * self._en_copies // nbanks]
            mem = Memory(shape=self._shape, depth=depth_k, init=[],
                         attrs=None if self._rw_check else {"no_rw_check": 1})
            m.submodules[f"bank{k}"] = mem
            rd = mem.read_port()
            wr = mem.write_port()
            m.d.comb += [
                rd.addr.eq(self.r_addr[:abits] if nbanks > 1 else self.r_addr),
                rd.en.eq(en_k),
                wr.addr.eq(wa[:abits] if nbanks > 1 else wa),
                wr.data.eq(wd),
                wr.en.eq(we & ((wa >> abits) == k)),
            ]
            q = Signal.like(self.r_data, name=f"q{k}")
            word = rd.data if self._rw_check else collision_word(m, rd, wr, f"bank{k}")
            with m.If(en_k):
                m.d.sync += q.eq(word)
            outs.append(q)
        out = Signal.like(self.r_data)
        with m.If(en0):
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

    The frame store holds groups of ``params.lanes`` pixels, and the sweeps update one group per
    clock: a :class:`Neuron` datapath per lane, each pixel's left neighbour being the previous
    lane's new value of the same cycle (the last lane of the previous group for the first). The
    order of the updates is the raster order of ``golden.pcnn.relax``, so lanes change the speed,
    not the result.

    How a frame is processed:

    1. *Ingest + sweep 1.* Pixels (one per cycle) are converted to stimuli and written to the
       frame store while a forward relaxation sweep runs ``golden.pcnn.pipeline_lag`` groups
       behind the input.
    2. *Sweeps.* Backward and forward sweeps alternate (a backward sweep is a forward one on the
       frame turned by 180 degrees: groups in reverse order, the pixels of a group reversed).
       Each updates every pixel's firing time and label in place from its 3x3 window (new values
       behind, old values ahead). Labels only count after a sweep left every firing time
       unchanged (until then each sweep restarts them from the pixel index). The engine stops
       after a sweep that changed nothing, or after ``params.max_sweeps`` (``converged`` = 0).
    3. *Output.* One pixel per cycle from the frame store through an output FIFO, then the
       summary. The output pass runs beside the next frame's ingest: the ingest only writes the
       store, the output pass only reads it, both in raster order, and the ingest writes a group
       only after the output pass has read it (it waits otherwise). The next frame's second
       sweep waits for the output pass to end.

    Busy cycles per frame are ``golden.pcnn.frame_cycles(sweeps)`` (ingest and sweeps; the
    output pass overlaps the next frame); the summary's ``cycles`` adds the stall cycles, which
    ``stalls`` counts (input gaps, and waiting for the previous frame's output pass).

    Bad framing (see ``golden.pcnn.split_stream``): beats before a ``first`` are dropped and
    counted; ``last`` before the final pixel, or a ``first`` inside a frame, ends the frame as
    ``short`` (the rest is invalid depth; the new ``first`` beat starts the next frame); a final
    pixel without ``last`` sets ``long`` and the rest of that frame is dropped.

    Parameters
    ----------
    params : PcnnParams
        ``width`` must be a multiple of ``lanes``, with at least ``pipeline_lag - 3 - width /
        lanes + 2`` groups a row (the row above must be final before the window reaches it).

    Members
    -------
    i : In(stream.Signature(depth_in_layout))
        Depth pixels, through a 4-entry input FIFO (``ready`` does not depend on ``valid``).
    o : Out(stream.Signature(pcnn_out_layout(params)))
        Results, raster order, with ``first``/``last``, from an 8-group FIFO. Full backpressure.
    summary : Out(stream.Signature(pcnn_summary_layout))
        One per frame, valid once its last result pixel has been taken. The engine takes the next
        frame while a summary waits, and stalls only when a second one would overwrite it.
    """

    def __init__(self, params: PcnnParams = DEFAULT):
        self._params = check_params(self, params)
        problem = self.width_problem(params)
        if problem is not None:
            self._MustUse__silence = True
            raise ValueError(problem)
        super().__init__({
            "i": In(stream.Signature(depth_in_layout)),
            "o": Out(stream.Signature(pcnn_out_layout(params))),
            "summary": Out(stream.Signature(pcnn_summary_layout)),
        })

    #: The advance's copies (``advs``): control and ingest, the window's old rows, its new
    #: rows, the four neurons (lane k: ``ADV_NEURON + k % 4``), the lane stages (two halves).
    ADV_CONTROL, ADV_OLD, ADV_NEW, ADV_NEURON, ADV_LANES = 0, 1, 2, 3, 7
    ADV_COPIES = 9

    @staticmethod
    def compose_levels(params):
        return max(1, (params.lanes - 1).bit_length())

    @classmethod
    def width_problem(cls, params):
        """Why the engine cannot be built for ``params``' frame width, or None: with N lanes
        the width must be a multiple of N and hold the pipeline's groups between the window
        and the last stage (``N * (stages_before_last + 2)`` pixels)."""
        n = params.lanes
        need = min_width(n)                 # n * (stages_before_last + 2)
        assert need == n * (cls.stages_before_last(params) + 2)
        if params.width % n or params.width < need:
            return (f"with {n} lane(s) the engine needs a frame width that is a multiple of {n} "
                    f"and at least {need}, not {params.width}")
        return None

    @classmethod
    def stages_before_last(cls, params):
        """Pipeline stages between the window (stage 1) and the last stage."""
        return Neuron.LATENCY + cls.compose_levels(params) + 1

    @property
    def params(self):
        return self._params

    def elaborate(self, platform):
        m = Module()
        p = self._params
        N = p.lanes
        lb_n = (N - 1).bit_length()          # address bits of a lane
        W, H, P = p.width, p.height, p.pixels
        Wg, Pg = W // N, P // N
        word = pcnn_word_layout(p)
        group = data.ArrayLayout(word, N)
        res_layout = data.StructLayout({"t": p.t_bits, "seg": p.seg_bits, "s": 8})
        res_group = data.ArrayLayout(res_layout, N)
        never = p.never
        tb, lb = p.t_bits, p.seg_bits
        LF = BankedStore.LATENCY
        K = self.stages_before_last(p)
        a_start = Wg + 1 + LF                # step at which the stage-1 centre is group 0
        last_step = Pg - 1 + a_start + K     # step at which the last stage holds the last group
        assert a_start + K == pipeline_lag(p)

        # No read is ever issued at the group whose write lands in that cycle (the sweeps fetch
        # ahead of the last stage, the output pass reads ahead of the ingest's writes, `wok`):
        # no read-before-write emulation after the block RAMs (`tests/test_pcnn.py` checks it)
        m.submodules.store = store = BankedStore(group, Pg, rw_check=False)
        self._store = store                      # for tests
        m.submodules.fin = fin = SyncFIFOBuffered(width=depth_in_layout.size, depth=4)
        m.submodules.fout = fout = SyncFIFOBuffered(width=res_group.size, depth=8)
        nrns = []
        for k in range(N):
            nrn = Neuron(p)
            m.submodules[f"nrn{k}"] = nrn
            nrns.append(nrn)
        t0s, _ = first_times(list(range(256)), p)
        ramp_ports = []
        for k in range(N):
            mem = Memory(shape=p.t_bits, depth=256, init=[int(a) for a in t0s])
            m.submodules[f"ramp_in{k}"] = mem
            ramp_ports.append(mem.read_port())

        # ---- control state
        fwd = Signal(init=1)
        labels_valid = Signal(init=1)
        ch_t = Signal()
        ch_l = Signal()
        sweeps1 = Signal(9, init=1)        # the sweeps so far + 1
        sw_last = Signal(init=p.max_sweeps == 1)
        step = Signal(range(last_step + 2))
        fa = Signal(range(Pg))           # real group address fetched this step
        fa1 = Signal(range(Pg))
        fa2 = Signal(range(Pg))
        fa3 = Signal(range(Pg))          # ... of the group in `src`
        ax = Signal(range(Wg))           # virtual group column / row of the stage-1 centre
        ay = Signal(range(H + 1))
        ca = Signal(range(Pg))           # real group address of the last stage's centre
        started = Signal()
        ended = Signal()
        short = Signal()
        long_ = Signal()
        lane = Signal(range(N))          # ingest: the lane of the next pixel
        hold_s = Signal(8 * N)           # ingest: the group's stimuli so far
        apos = Signal(range(P + 1))      # ingest: pixels of this frame assembled so far
        a_more = Signal(init=1)          # apos < P
        a_final = Signal(init=P == 1)    # apos == P - 1
        pq_valid = Signal()              # ingest: an assembled group waits for the sweep
        pq_s = Signal(8 * N)
        dropped = Signal(16)
        stalls = Signal(32)
        sum_valid = Signal()
        sum_data = Signal(pcnn_summary_layout)
        oa = Signal(range(Pg + 1))       # next group to read in the output pass
        oact = Signal()                  # a frame's output pass runs (beside the next ingest)
        wok = Signal()                   # the ingest may write: the output pass is ahead
        fsum = Signal(pcnn_summary_layout)   # the summary of the frame being sent
        more = Signal()                  # oa != Pg
        ov = Signal(LF)                  # output reads in flight, one bit per pipeline stage
        olane = Signal(range(N))         # output: the lane being sent
        ofirst = Signal(init=1)
        olast = Signal()
        opix = Signal(range(P + 1))

        # The advance, in copies: one net to 4600 clock enables was the engine's slowest path
        # (docs/chip.md 6), so each region gets a copy of its own (ADV_* below). Copies of one
        # function of the same registers would be merged by Yosys, so copy c reads, for each
        # bit b of c, the complement twin of one of four registers (``n_*``) instead of the
        # register: 16 different functions with one value.
        advs = [Signal(name=f"adv_c{c}") for c in range(self.ADV_COPIES)]
        adv = advs[self.ADV_CONTROL]
        ingest_f, n_ingest_f = Signal(init=1), Signal()     # the FSM is in INGEST
        sweep_f, n_sweep_f = Signal(), Signal(init=1)       # ... in SWEEP
        n_fetch_on = Signal()
        n_wok = Signal(init=1)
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

        # ---- output serialiser: groups from the FIFO, one pixel per beat
        ogroup = res_group(fout.r_data)
        cur = res_layout(Array([ogroup[k].as_value() for k in range(N)])[olane])
        last_lane = olane == N - 1
        m.d.comb += [
            self.o.valid.eq(fout.r_rdy),
            self.o.p.t.eq(cur.t), self.o.p.seg.eq(cur.seg), self.o.p.s.eq(cur.s),
            self.o.p.first.eq(ofirst), self.o.p.last.eq(olast),
            fout.r_en.eq(self.o.valid & self.o.ready & last_lane),
        ]
        with m.If(self.o.valid & self.o.ready):
            m.d.sync += [olane.eq(Mux(last_lane, 0, olane + 1)), ofirst.eq(0),
                         olast.eq(opix == P - 2), opix.eq(opix + 1)]

        # ---- control flags: registers set one step ahead from the counters
        fetch_on = Signal(init=1)        # step < Pg
        a_on = Signal()                  # a_start <= step < a_start + Pg
        at_last = Signal()               # step == last_step
        with m.If(adv):
            m.d.sync += at_last.eq(step == last_step - 1)
            with m.If(step == Pg - 1):
                m.d.sync += [fetch_on.eq(0), n_fetch_on.eq(1)]
            with m.If(step == a_start - 1):
                m.d.sync += a_on.eq(1)
            with m.If(step == a_start + Pg - 1):
                m.d.sync += a_on.eq(0)

        # ---- ingest conversion, three stages like the frame store's read latency
        fill = ended | (started & fin.r_rdy & head.first)
        # the stimulus of the FIFO's word, and then the choice of the fill's (stimulus_of(0) is
        # 0): the conversion's carry chains start at the FIFO's output register, beside the
        # handshake that decides `fill`
        pix_s = Mux(fill, 0, stimulus_of(head.depth, p))
        # the ingest's group slots: the lane's slot takes every cycle's pixel (INGEST, below)
        with m.Switch(lane):
            for k in range(N - 1):
                with m.Case(k):
                    m.d.sync += hold_s[8 * k:8 * k + 8].eq(pix_s)
        in_s1 = Signal(8 * N)
        in_s2 = Signal(8 * N)
        in_t2 = Signal(tb * N)
        in3 = Signal(group)
        for k in range(N):
            m.d.comb += [ramp_ports[k].addr.eq(pq_s[8 * k:8 * k + 8]),
                         ramp_ports[k].en.eq(adv)]
        with m.If(adv):
            m.d.sync += [
                in_s1.eq(pq_s), in_s2.eq(in_s1),
                in_t2.eq(Cat(*[rp.data for rp in ramp_ports])),
                fa1.eq(fa), fa2.eq(fa1), fa3.eq(fa2),
            ]
            m.d.sync += [in3[k].s.eq(in_s2[8 * k:8 * k + 8]) for k in range(N)]
            m.d.sync += [in3[k].t.eq(in_t2[tb * k:tb * k + tb]) for k in range(N)]

        # ---- the window source: the group fetched three steps ago, in virtual lane order, with
        # labels restarted from the pixel index when the previous sweep changed a firing time
        stored = store.r_data
        src = Signal(group)
        for v in range(N):
            r = word(Mux(fwd, stored[v].as_value(), stored[N - 1 - v].as_value()))
            addr = Cat(Mux(fwd, v, N - 1 - v)[:lb_n], fa3) if N > 1 else fa3
            m.d.comb += [
                src[v].s.eq(Mux(ingest, in3[v].s, r.s)),
                src[v].t.eq(Mux(ingest, in3[v].t, r.t)),
                src[v].lab.eq(Mux(ingest | ~labels_valid, addr, r.lab)),
            ]

        # ---- window taps for the stage-1 centre group a: old groups a+Wg+1 .. a-1, new groups
        # a-Wg-1 .. a-Wg+1 (from the results)
        def reg(value, name, en):
            r = Signal(group, name=name)
            with m.If(en):
                m.d.sync += r.eq(value)
            return r

        def delay(value, n, name, en):
            dl = DelayLine(group, n)
            m.submodules[name] = dl
            m.d.comb += [dl.en.eq(en), dl.i.eq(value)]
            return dl.o

        old_en, new_en = advs[self.ADV_OLD], advs[self.ADV_NEW]
        prev = Signal(group)                         # the last stage's previous result
        o_wp1 = src                                  # a + Wg + 1
        o_w = reg(o_wp1, "o_w", old_en)              # a + Wg
        o_wm1 = reg(o_w, "o_wm1", old_en)            # a + Wg - 1
        o_p1 = delay(o_wm1, Wg - 2, "old_line", old_en)  # a + 1
        o_0 = reg(o_p1, "o_0", old_en)               # a
        o_m1 = reg(o_0, "o_m1", old_en)              # a - 1 (the stimulus of its last pixel)
        n_wm1 = delay(prev, Wg - K - 2, "new_line", new_en)  # a - Wg + 1
        n_w = reg(n_wm1, "n_w", new_en)              # a - Wg
        n_wp1 = reg(n_w, "n_wp1", new_en)            # a - Wg - 1

        left, right = Signal(), Signal(init=Wg > 1)
        top, bottom = Signal(), Signal(init=H > 1)
        one = Const(1, 1)
        rows = {-1: (n_wp1, n_w, n_wm1), 0: (o_m1, o_0, o_p1), 1: (o_wm1, o_w, o_wp1)}

        def tap(dy, j):
            # Pixel j of the centre group's row dy, j in -1 .. N: the neighbouring groups' edges.
            before, here, after = rows[dy]
            if j < 0:
                return before[N - 1]
            if j >= N:
                return after[0]
            return here[j]

        dirs = [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)]
        for k, nrn in enumerate(nrns):
            nbs, present = [], []
            for dy, dx in dirs:
                nbs.append(tap(dy, k + dx))
                pres = one
                if dy == -1:
                    pres = pres & top
                if dy == 1:
                    pres = pres & bottom
                if k + dx < 0:
                    pres = pres & left
                if k + dx >= N:
                    pres = pres & right
                present.append(pres)
            m.d.comb += [nrn.en.eq(advs[self.ADV_NEURON + k % 4]), nrn.valid.eq(a_on),
                         nrn.centre.eq(o_0[k])]
            for j in range(8):
                m.d.comb += [nrn.nb[j].eq(nbs[j]), nrn.present[j].eq(present[j])]
        with m.If(adv & a_on):
            with m.If(ax == Wg - 1):
                m.d.sync += [ax.eq(0), ay.eq(ay + 1), left.eq(0), right.eq(Wg > 1), top.eq(1),
                             bottom.eq(ay + 1 != H - 1)]
            with m.Else():
                m.d.sync += [ax.eq(ax + 1), left.eq(1), right.eq(ax + 1 != Wg - 1)]

        # ---- the lane stages and the last stage: the left neighbours. Each pixel's update from
        # its left neighbour is a clamp of the left's new T, ``T = clip(T_left, t1, h)`` when
        # similar (t1 <= t0 and so t1 <= h), else the constant h (a clamp with lo = hi = h).
        # Clamps compose into clamps, so a prefix scan over the lanes gives every lane's T as
        # one clamp of the previous group's last T (``prev``): the last stage is one clamp deep,
        # the engine's only feedback loop. Each lane's link test (left's new T equal to my old
        # T) becomes comparisons of prev.t with constants, and each label the minimum of a run
        # of lanes' b (and prev's label when the run reaches back to it).
        def lstage(name, shape, value, lane=0):
            r = Signal(shape, name=name)
            with m.If(advs[self.ADV_LANES + (2 * lane) // N]):
                m.d.sync += r.eq(value)
            return r

        # Every clamp here has lo <= hi: a neuron's own (t1 <= t0, so t1 <= h), and so each
        # composite (a clamp is monotonic: lo' = clip(lo1, lo2, hi2) <= clip(hi1, lo2, hi2) = hi'),
        # so the two comparisons stand side by side (they were in series until session 39)
        def clip(x, lo, hi):
            return Mux(x < lo, lo, Mux(x > hi, hi, x))

        lo = [Mux(n.sim_left, n.t1, n.h) for n in nrns]
        hi = [n.h for n in nrns]
        bmin = {(k, k): n.b for k, n in enumerate(nrns)}
        cw = [n.out_centre for n in nrns]
        sl = [n.sim_left for n in nrns]
        valid = nrns[0].out_valid
        levels = self.compose_levels(p)
        clamps = list(zip(lo, hi))           # every clamp of the lane stages (for a test)
        for lvl in range(levels):
            d = 1 << lvl
            nlo, nhi = list(lo), list(hi)
            for k in range(d, N):
                nlo[k] = clip(lo[k - d], lo[k], hi[k])
                nhi[k] = clip(hi[k - d], lo[k], hi[k])
            nb = {}
            for (r, k), v in bmin.items():
                nb[(r, k)] = v
            for r in range(N):
                for k in range(r + d, min(N, r + 2 * d)):
                    mid = r + d - 1
                    nb[(r, k)] = Mux(bmin[(r, mid)] < bmin[(mid + 1, k)], bmin[(r, mid)],
                                     bmin[(mid + 1, k)])
            lo = [lstage(f"lo{lvl}_{k}", tb, v, k) for k, v in enumerate(nlo)]
            hi = [lstage(f"hi{lvl}_{k}", tb, v, k) for k, v in enumerate(nhi)]
            clamps.extend(zip(lo, hi))
            bmin = {rk: lstage(f"b{lvl}_{rk[0]}_{rk[1]}", lb, v, rk[1])
                    for rk, v in nb.items()}
            cw = [lstage(f"c{lvl}_{k}", word, v, k) for k, v in enumerate(cw)]
            sl = [lstage(f"sl{lvl}_{k}", 1, v, k) for k, v in enumerate(sl)]
            valid = lstage(f"v{lvl}", 1, valid)
        # Link-test preparation, one group ahead. Lane k's left neighbour gets
        # clip(pt, LO_k, HI_k), LO/HI the composite of lanes 0..k-1 (for lane 0: pt itself), and
        # clip(v, lo, hi) == x iff v <= lo == x, or v >= hi == x, or v == x strictly inside. The
        # previous group's last T (pt) is itself clip(p2, LO, HI) of the group before it (p2:
        # ``prev`` now, LO/HI: the composite of the group in the last stage now), one of LO, HI
        # or p2, so each test on pt is a choice among tests on those three, all here a cycle
        # early: the engine's feedback loop is left with one clamp (the T) and one label
        # comparison, and the link tests are registers. A group without a left neighbour in
        # lane 0 (a row's first) does not depend on pt, so the pairing at a sweep's first group
        # (the last stage holding no group) does not matter.
        def choose(s_hi, s_lo, on_hi, on_lo, on_p):
            return Mux(s_hi, on_hi, Mux(s_lo, on_lo, on_p))

        lo_f = [lstage(f"lof_{k}", tb, v, k) for k, v in enumerate(lo)]
        hi_f = [lstage(f"hif_{k}", tb, v, k) for k, v in enumerate(hi)]
        p2 = prev[N - 1].t
        lo_g, hi_g = lo_f[N - 1], hi_f[N - 1]        # the last stage's composite (group g - 1)
        s_lo = p2 < lo_g
        s_hi = ~s_lo & (p2 > hi_g)
        link = []
        for k in range(N):
            x = cw[k].t
            plo, phi = (Const(0, tb), Const(never, tb)) if k == 0 else (lo[k - 1], hi[k - 1])
            le = choose(s_hi, s_lo, hi_g <= plo, lo_g <= plo, p2 <= plo)
            ge = choose(s_hi, s_lo, hi_g >= phi, lo_g >= phi, p2 >= phi)
            eq = choose(s_hi, s_lo, hi_g == x, lo_g == x, p2 == x)
            left_is_x = ((x == plo) & le) | ((x == phi) & ge) | ((plo < x) & (x < phi) & eq)
            link.append(lstage(f"link_{k}", 1, sl[k] & (x != never) & left_is_x, k))
        lo, hi = lo_f, hi_f
        bmin = {rk: lstage(f"bf_{rk[0]}_{rk[1]}", lb, v, rk[1]) for rk, v in bmin.items()}
        cw = [lstage(f"cf_{k}", word, v, k) for k, v in enumerate(cw)]
        valid = lstage("vf", 1, valid)

        # The last stage: the new T of every lane, clip(pt, lo, hi), and the labels.
        clamps.extend(zip(lo, hi))
        self._clamps = clamps
        pt, pl = prev[N - 1].t, prev[N - 1].lab
        t_new = [clip(pt, lo[k], hi[k]) for k in range(N)]
        l_new = []
        for k in range(N):
            # The run of lanes ending at k whose links all hold back to lane r.
            value = bmin[(k, k)]
            for r in range(k - 1, -1, -1):
                cond = link[r + 1]
                for q in range(r + 2, k + 1):
                    cond = cond & link[q]
                value = Mux(cond, bmin[(r, k)], value)
            whole = link[0]
            for q in range(1, k + 1):
                whole = whole & link[q]
            value = Mux(whole & (pl < bmin[(0, k)]), pl, value)
            l_new.append(value)
        new = Signal(group)
        for k in range(N):
            m.d.comb += [new[k].s.eq(cw[k].s), new[k].t.eq(t_new[k]), new[k].lab.eq(l_new[k])]
        out_valid = valid
        # The change flags compare the registered results with the registered old words one
        # cycle later, off the feedback path; SETTLE waits for the last group's comparison.
        prev_old = Signal(group)
        fresh = Signal()
        with m.If(adv & out_valid):
            m.d.sync += [prev.eq(new)] + [prev_old[k].eq(cw[k]) for k in range(N)]
        m.d.sync += fresh.eq(adv & out_valid)
        diff_t = Const(0, 1)
        diff_l = Const(0, 1)
        for k in range(N):
            diff_t = diff_t | (prev[k].t != prev_old[k].t)
            diff_l = diff_l | (prev[k].lab != prev_old[k].lab)
        pend_t = fresh & diff_t
        pend_l = fresh & diff_l
        with m.If(pend_t):
            m.d.sync += ch_t.eq(1)
        with m.If(pend_l):
            m.d.sync += ch_l.eq(1)
        wdata = Signal(group)
        for k in range(N):
            m.d.comb += wdata[k].eq(Mux(fwd, new[k].as_value(), new[N - 1 - k].as_value()))
        m.d.comb += [store.w_addr.eq(ca), store.w_data.eq(wdata),
                     store.w_en.eq(adv & out_valid)]

        def step_addr(a):
            return Mux(fwd, Mux(a == Pg - 1, 0, a + 1), Mux(a == 0, Pg - 1, a - 1))

        with m.If(adv & out_valid):
            m.d.sync += ca.eq(step_addr(ca))

        # The counters take their increments a cycle late, from registers (`inc`, `sinc`), and
        # restart a cycle after the frame's end (`restart`), so that neither the input's
        # handshake nor the frame-done decision reaches their 64 flip-flops (docs/chip.md 6:
        # they were among the slowest endpoints). The summary adds the increment still in
        # flight; the one in flight at the restart belongs to the frame that ended.
        # The summary takes the totals from counters kept one and two ahead (`cycles1`,
        # `cycles2`, `stalls1`), chosen by the increment in flight: no 32-bit adder between the
        # frame-done decision's inputs and the summary (docs/chip.md 6, session 39).
        inc, sinc, restart = Signal(), Signal(), Signal()
        cycles1, cycles2, stalls1 = Signal(32, init=1), Signal(32, init=2), Signal(32, init=1)
        m.d.sync += [inc.eq(in_frame), sinc.eq(in_frame & stalled), restart.eq(0),
                     cycles1.eq(Mux(restart, 1, cycles1 + inc)),
                     cycles2.eq(Mux(restart, 2, cycles2 + inc)),
                     stalls.eq(Mux(restart, 0, stalls + sinc)),
                     stalls1.eq(Mux(restart, 1, stalls1 + sinc))]

        def start_sweep(forward):
            first_addr = Mux(forward, 0, Pg - 1)
            m.d.sync += [step.eq(0), fwd.eq(forward), fa.eq(first_addr), ca.eq(first_addr),
                         ax.eq(0), ay.eq(0), left.eq(0), right.eq(Wg > 1), top.eq(0),
                         bottom.eq(H > 1), fetch_on.eq(1), n_fetch_on.eq(0), a_on.eq(0),
                         at_last.eq(0)]

        # the store's read port: the sweeps' fetch, or the output pass of the frame before,
        # which runs beside the next frame's ingest (that only writes the store). The ingest
        # writes a group only once the output pass has issued the read of the group three
        # ahead of it (`wok`, registered: the read address only grows and the write address
        # grows by at most one a cycle), so nothing is overwritten before it was read.
        # The store's read pipeline never stalls (its enable is 1): its words are used only by
        # the sweeps, whose pipeline advances every cycle (SWEEP), and by the output pass, which
        # reads every cycle and tracks what is in flight (`ov`). While the ingest runs (sweep 1)
        # the window takes the new stimuli instead, and in TURN nothing reads it. The enable was
        # `oact | adv`, three LUTs deep from the handshake and then one net to the store's 46
        # block RAMs and 480 bank-output flip-flops: the chip's slowest path (docs/chip.md 6).
        m.d.comb += [store.r_addr.eq(Mux(oact, oa, fa)), store.en.eq(1)]
        ahead = oa > ca + 3
        m.d.sync += [wok.eq(~oact | ahead), n_wok.eq(oact & ~ahead)]
        hold = Signal()
        m.d.comb += hold.eq(oact & out_valid & ~wok)
        self._advances, self._hold = advs, hold      # for tests: the copies are all equal

        # The advance: every cycle of a sweep after the first; in the first (the ingest),
        # whenever a group is there or the fetch is over, unless the output pass is behind.
        twins = [(sweep_f, n_sweep_f), (ingest_f, n_ingest_f), (fetch_on, n_fetch_on),
                 (wok, n_wok)]
        for c, a in enumerate(advs):
            sw, ing, fo, wk = (~n if c >> b & 1 else r for b, (r, n) in enumerate(twins))
            m.d.comb += a.eq(sw | (ing & (~fo | pq_valid) & ~(oact & out_valid & ~wk)))

        def goto(state):
            m.next = state
            m.d.sync += [ingest_f.eq(state == "INGEST"), n_ingest_f.eq(state != "INGEST"),
                         sweep_f.eq(state == "SWEEP"), n_sweep_f.eq(state != "SWEEP")]

        with m.FSM(init="INGEST"):
            with m.State("INGEST"):
                # Sweep 1. A group assembler cuts the frame out of the input stream, one pixel a
                # cycle, into a one-group queue; the sweep steps whenever a group is there, so
                # the pipeline's enable depends on registers only.
                m.d.comb += ingest.eq(1)
                consume = fetch_on & pq_valid & ~hold
                closing = lane == N - 1
                can = a_more & (~closing | ~pq_valid | consume) & ~hold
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
                    stalled.eq((need & ~fin.r_rdy) | (hold & started)),
                ]
                with m.If(consume):
                    m.d.sync += pq_valid.eq(0)
                with m.If(have):
                    m.d.sync += [lane.eq(Mux(closing, 0, lane + 1)), apos.eq(apos + 1),
                                 a_final.eq(apos == P - 2)]
                    with m.If(a_final):
                        m.d.sync += a_more.eq(0)
                    with m.If(closing):
                        m.d.sync += pq_valid.eq(1)
                # The group's stimuli are written without `have` in their enables (its logic
                # from the input handshake into their ~70 clock enables was among the chip's
                # slowest paths): the lane's slot takes the pixel every cycle, and keeps the one
                # of the cycle that moved the lane on; the queue takes the assembled group
                # whenever it is free (or freed), and so holds the one of the cycle that set
                # `pq_valid` until the sweep consumes it.
                with m.If(~pq_valid | consume):
                    m.d.sync += pq_s.eq(Cat(hold_s[:8 * (N - 1)], pix_s))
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
                        goto("SETTLE")
            with m.State("SWEEP"):
                m.d.comb += in_frame.eq(1)
                m.d.sync += step.eq(step + 1)
                with m.If(fetch_on):
                    m.d.sync += fa.eq(step_addr(fa))
                with m.If(at_last):
                    goto("SETTLE")
            with m.State("SETTLE"):
                # The sweep's last group was written in the cycle before: its change flags
                # (`pend_t`, `pend_l`) reach `ch_t`/`ch_l` now, so TURN decides from registers
                # only. Deciding from `pend_t` made the five-LUT compare tree -> `done` -> the
                # clock enables of the ingest's counters the chip's slowest path (docs/chip.md 6).
                m.d.comb += in_frame.eq(1)
                goto("TURN")
            with m.State("TURN"):
                m.d.comb += in_frame.eq(1)
                with m.If(oact):
                    # the frame before is still being sent: the next sweep (or this frame's
                    # output pass) needs the store's read port
                    m.d.comb += stalled.eq(1)
                with m.Else():
                    done = labels_valid & ~ch_t & ~ch_l
                    m.d.sync += [sweeps1.eq(sweeps1 + 1),
                                 sw_last.eq(sweeps1 + 1 == p.max_sweeps), ch_t.eq(0), ch_l.eq(0)]
                    with m.If(done | sw_last):
                        # the frame is done: its output pass starts, and beside it the next
                        # frame's ingest; the summary waits for the last result to be taken
                        m.d.sync += [
                            oa.eq(0), more.eq(1), ov.eq(0), oact.eq(1),
                            fsum.sweeps.eq(sweeps1),
                            fsum.converged.eq(done),
                            fsum.short.eq(short),
                            fsum.long.eq(long_),
                            fsum.dropped.eq(dropped),
                            fsum.cycles.eq(Mux(inc, cycles2, cycles1)),
                            fsum.stalls.eq(Mux(sinc, stalls1, stalls)),
                            started.eq(0), ended.eq(0), short.eq(0), long_.eq(0), dropped.eq(0),
                            restart.eq(1), sweeps1.eq(1),
                            sw_last.eq(p.max_sweeps == 1), labels_valid.eq(1),
                            lane.eq(0), apos.eq(0), a_more.eq(1), a_final.eq(P == 1),
                            pq_valid.eq(0),
                        ]
                        start_sweep(1)
                        goto("INGEST")
                    with m.Else():
                        m.d.sync += labels_valid.eq(~ch_t)
                        start_sweep(~fwd)
                        goto("SWEEP")

        # ---- the output pass of the last finished frame. Group reads flow through the store's
        # pipeline into the output FIFO; a read is only issued when the FIFO has room for it and
        # for those in flight, so the FIFO never overflows and, once full, never runs dry while
        # reads are pending. Once the last result has been taken, the summary is published
        # (when the one before has been taken).
        # The FIFO's level plus the reads in flight, kept as a thermometer code (`occ[k]`: more
        # than k) that moves up with an issue and down with a pop: the issue reads one register
        # bit, not an adder and a compare of the FIFO's level (they were among the slowest
        # paths into `oa`, docs/chip.md 6). It equals `fout.level + ov[0] + .. + ov[LF - 1]`
        # at every cycle: a read issued is in flight LF cycles, then written into the FIFO.
        occ = Signal(8)
        issue = Signal()
        pop = fout.r_en
        m.d.comb += issue.eq(oact & more & ~occ[7])
        with m.If(issue & ~pop):
            m.d.sync += occ.eq(Cat(1, occ[:-1]))
        with m.Elif(~issue & pop):
            m.d.sync += occ.eq(occ[1:])
        self._occ, self._out_fifo, self._out_ov = occ, fout, ov      # for tests
        with m.If(oact):
            m.d.sync += ov.eq(Cat(issue, ov[:-1]))
            with m.If(issue):
                m.d.sync += [oa.eq(oa + 1), more.eq(oa != Pg - 1)]
            rg = Signal(res_group)
            for v in range(N):
                m.d.comb += [
                    rg[v].t.eq(stored[v].t),
                    rg[v].seg.eq(Mux(stored[v].t == never, p.no_segment, stored[v].lab)),
                    rg[v].s.eq(stored[v].s),
                ]
            m.d.comb += [fout.w_en.eq(ov[LF - 1]), fout.w_data.eq(rg)]
            drained = ~more & ~occ[0]
            with m.If(drained & ~sum_valid):
                m.d.sync += [sum_valid.eq(1), sum_data.eq(fsum), oact.eq(0),
                             olane.eq(0), ofirst.eq(1), olast.eq(0), opix.eq(0)]
        return m
