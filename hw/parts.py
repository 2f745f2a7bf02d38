"""The body-part stage (DESIGN.md 3.4; golden model: ``golden/features.py``, ``golden/tree.py``):
a summed-area-table builder, the feature/quantiser datapath and the ROM-indexed tree, after the
detection stage; and :class:`PartsTop`, the detection top with it joined on.

Dataflow of :class:`PartsTop`::

    depth -> Detector(Select emits each frame twice) --pass 1--> Parts: build the table,
                  |                                                  classify the ROI
                  +-----pass 2: (t, seg, person) -------> Merge <--- (part, weight) per ROI pixel
                                                            |
                                                  (t, seg, person, part, weight) + summary

:class:`Parts`, per frame:

1. *Build* (one pixel per cycle): the nearness ``n`` (the stimulus ``s`` on person pixels with
   a valid depth, else 0) goes into the summed-area table ``I(y, x) = rowsum + I(y-1, x)`` (the
   row above read back from the table itself), a 1-bit ROI map, the ROI count, nearness sum and
   bounding box.
2. *Scale*: an 8-step restoring divider gives the mean nearness; its top 6 bits are the scale
   bucket that selects the row of the bin-geometry and threshold ROMs.
3. *Classify*: the ROI's bounding box is scanned in raster order (one cycle per pixel) into a
   queue of the ROI pixels found, ahead of the stepper; each ROI pixel from the queue runs a
   fixed program of ``2L + 1`` steps, one box per step, its four corners read at once (the
   table's four read ports, :class:`SatStore`): the pixel's own 1x1 box (its nearness),
   then each layer's two bins. A pipeline behind the reads sums the corners, compares (one
   multiply ``n(x) * A`` per ``sil`` bin) and shifts the 2-bit node indices into the leaf
   address; the leaf ROM gives ``(part, weight)``. A 1024-entry output FIFO with credits: a
   pixel is only started when its result has room.
"""

from amaranth.hdl import Array, Cat, Const, Module, Mux, Shape, Signal, signed
from amaranth.lib import data, stream, wiring
from amaranth.lib.fifo import SyncFIFOBuffered
from amaranth.lib.memory import Memory
from amaranth.lib.wiring import In, Out

from golden.features import OFFSET_MAX, SCALES
from golden.params import DEFAULT, DETECT_DEFAULT
from golden.tree import SCAN_QUEUE, Tables, steps_per_pixel

from .keypoints import KeyPointSums
from .layouts import (
    depth_in_layout,
    detect_out_layout,
    detect_summary_layout,
    keypoint_summary_layout,
    part_label_layout,
    parts_out_layout,
    parts_summary_layout,
    parts_top_summary_layout,
)
from .pcnn import check_params, unchecked_memory
from .streams import SkidBuffer

__all__ = ["SatStore", "Parts", "Merge", "PartsTop", "check_tables", "sat_bits",
           "FIFO_DEPTH", "DIV_STEPS"]

#: The part labels' output FIFO (one block RAM). The selection's second pass, which the labels
#: are merged into, passes every pixel before the ROI's first at one a cycle while the
#: classification already runs: a deep FIFO lets the labels pile up meanwhile instead of the
#: classification waiting for the pass (with 4 entries the two moved in lockstep and the
#: selection took about 99k cycles a frame on the demo clip instead of 87k).
FIFO_DEPTH = 1024
DIV_STEPS = 8


def sat_bits(params):
    """Width of a table word: the sum of a whole frame of nearness 255."""
    return (params.pixels * 255).bit_length()


def check_tables(component, params, tables):
    check_params(component, params)
    if not isinstance(tables, Tables):
        component._MustUse__silence = True
        raise TypeError(f"tables must be golden.tree.Tables, not {tables!r}")
    if len(tables.geometry) != SCALES:
        component._MustUse__silence = True
        raise ValueError(f"tables have {len(tables.geometry)} scale rows, not {SCALES}")
    if params.width > 256 or params.height > 256:
        component._MustUse__silence = True
        raise ValueError("the part stage's coordinates are 8-bit: frames up to 256x256")
    return params, tables


class SatStore(wiring.Component):
    """A frame-sized table in banks of ``bank_depth`` words with four read ports: port A reads
    or writes (a write goes to every copy), ports B, C and D read. All reads have latency
    :attr:`LATENCY` (address, block RAM, bank output and the bank multiplexer's two levels
    registered); a write presented in cycle c is visible to reads presented from cycle c + 1
    on. Port C's data is undefined after a cycle that writes (the write takes that port's
    address in the block RAM); ports A, B and D read normally meanwhile.

    Four reads need two copies of each bank, each a true-dual-port block RAM with one port
    that reads or writes and one that reads. Yosys's memory mapping (0.70) does not fold a
    write port into a read port, so it would give every read port its own copy: on an ECP5
    (a platform whose ``family`` is ``"ecp5"``: the amaranth-boards ULX3S, and
    :data:`hw.synth.ECP5` for ``pcnnpose synth``) the banks are ``DP16KD`` primitives wired
    here (:func:`dp16kd_bank`, their output register inside the block RAM); elsewhere
    (simulation, Verilog for Verilator and Icarus) a behavioural memory with four read ports.

    Members
    -------
    a_addr, a_wdata, a_we : In
    a_data : Out
    b_addr, c_addr, d_addr : In
    b_data, c_data, d_data : Out
    """

    LATENCY = 5
    PORTS = "abcd"

    def __init__(self, width, depth, bank_depth=2048):
        self._width = width
        self._depth = depth
        self._bank_depth = min(bank_depth, depth)
        ports = {"a_wdata": In(width), "a_we": In(1)}
        for n in self.PORTS:
            ports[f"{n}_addr"] = In(range(depth))
            ports[f"{n}_data"] = Out(width)
        super().__init__(ports)

    def elaborate(self, platform):
        m = Module()
        ecp5 = getattr(platform, "family", None) == "ecp5"
        bd = self._bank_depth
        nbanks = (self._depth + bd - 1) // bd
        abits = (bd - 1).bit_length()
        w = self._width
        # registered inputs; port C's block-RAM port is the second copy's write port
        addr = {n: Signal(range(self._depth), name=f"{n}a") for n in self.PORTS}
        ad = Signal(w)
        awe = Signal()
        m.d.sync += [addr["a"].eq(self.a_addr), addr["b"].eq(self.b_addr),
                     addr["c"].eq(Mux(self.a_we, self.a_addr, self.c_addr)),
                     addr["d"].eq(self.d_addr), ad.eq(self.a_wdata), awe.eq(self.a_we)]
        sel = {}
        for n in self.PORTS:
            s1, s2 = Signal(range(nbanks), name=f"s{n}1"), Signal(range(nbanks), name=f"s{n}2")
            m.d.sync += [s1.eq(addr[n] >> abits), s2.eq(s1)]
            sel[n] = s2
        low = (lambda a: a[:abits]) if nbanks > 1 else (lambda a: a)
        q = {n: [] for n in self.PORTS}
        for k in range(nbanks):
            depth_k = min(bd, self._depth - k * bd)
            we_k = awe & ((addr["a"] >> abits) == k)
            outs = {n: Signal(w, name=f"q{n}{k}") for n in self.PORTS}
            if ecp5:
                # copy 0: A (read/write) + B, copy 1: C (read, or the write) + D
                for c, (p0, p1) in enumerate((("a", "b"), ("c", "d"))):
                    dp16kd_bank(m, f"bank{k}_{c}", depth_k, w, low(addr[p0]), ad, we_k,
                                outs[p0], low(addr[p1]), outs[p1])
            else:
                mem = Memory(shape=w, depth=depth_k, init=[])
                m.submodules[f"bank{k}"] = mem
                wr = mem.write_port()
                m.d.comb += [wr.addr.eq(low(addr["a"])), wr.data.eq(ad), wr.en.eq(we_k)]
                for n in self.PORTS:
                    rp = mem.read_port()
                    m.d.comb += rp.addr.eq(low(addr[n]))
                    m.d.sync += outs[n].eq(rp.data)
            for n in self.PORTS:
                q[n].append(outs[n])
        # the bank multiplexer in two registered levels, groups of 4 banks and then the group:
        # one 13-way multiplexer from block RAMs spread over the die into one register was
        # among the chip's slowest endpoints (docs/chip.md 6)
        ngroups = (nbanks + 3) // 4
        for n in self.PORTS:
            s3 = Signal(range(ngroups), name=f"s{n}3")
            m.d.sync += s3.eq(sel[n] >> 2)
            grp = []
            for j in range(ngroups):
                gj = Signal(w, name=f"g{n}{j}")
                banks = q[n][4 * j:4 * j + 4]
                if len(banks) == 1:
                    m.d.sync += gj.eq(banks[0])
                else:
                    with m.Switch(sel[n][:2]):
                        for k, qk in enumerate(banks):
                            with m.Case(k):
                                m.d.sync += gj.eq(qk)
                grp.append(gj)
            o = Signal(w, name=f"o{n}")
            if ngroups == 1:
                m.d.sync += o.eq(grp[0])
            else:
                m.d.sync += o.eq(Array(grp)[s3])
            m.d.comb += getattr(self, f"{n}_data").eq(o)
        return m


def dp16kd_bank(m, name, depth, width, addr0, wdata, we, q0, addr1, q1):
    """One copy of a table bank in ECP5 ``DP16KD`` block RAMs (true dual port): port A (address
    ``addr0``) writes ``wdata`` when ``we``, else reads into ``q0``; port B reads ``addr1``
    into ``q1``. Each port reads with two cycles of latency (the array, then the block RAM's
    own output register: ``REGMODE OUTREG``), as the behavioural bank's read port and output
    register. Banks of up to 1024 words use the 1024 x 18 configuration, up to 2048 the
    2048 x 9 one; the word address sits in the top address pins (``AD13..AD4`` or
    ``AD13..AD3``), the low ones are 0, and in the x18 configuration ``ADA1``/``ADA0`` are the
    two byte-write enables (both set)."""
    from amaranth.hdl import ClockSignal, Instance
    if depth <= 1024:
        dw, shift = 18, 4
    elif depth <= 2048:
        dw, shift = 9, 3
    else:
        raise ValueError(f"a DP16KD bank holds at most 2048 words, not {depth}")
    for j in range((width + dw - 1) // dw):
        lo, hi = j * dw, min(width, (j + 1) * dw)
        ports = {}
        for side, a, q in (("A", addr0, q0), ("B", addr1, q1)):
            aw = Signal(14, name=f"{name}_{j}_ad{side.lower()}")
            m.d.comb += aw.eq(a << shift)
            if dw == 18 and side == "A":
                m.d.comb += aw[:2].eq(0b11)       # byte-write enables
            for b in range(14):
                ports[f"i_AD{side}{b}"] = aw[b]
            dout = Signal(18, name=f"{name}_{j}_do{side.lower()}")
            for b in range(18):
                ports[f"o_DO{side}{b}"] = dout[b]
                ports[f"i_DI{side}{b}"] = (wdata[lo + b] if side == "A" and lo + b < hi
                                           else Const(0))
            m.d.comb += q[lo:hi].eq(dout[:hi - lo])
            ports.update({f"i_CLK{side}": ClockSignal(), f"i_CE{side}": Const(1),
                          f"i_OCE{side}": Const(1), f"i_RST{side}": Const(0),
                          f"i_WE{side}": we if side == "A" else Const(0),
                          **{f"i_CS{side}{b}": Const(0) for b in range(3)}})
        m.submodules[f"{name}_{j}"] = Instance(
            "DP16KD", p_DATA_WIDTH_A=dw, p_DATA_WIDTH_B=dw, p_REGMODE_A="OUTREG",
            p_REGMODE_B="OUTREG", p_RESETMODE="SYNC", p_ASYNC_RESET_RELEASE="SYNC",
            p_CSDECODE_A="0b000", p_CSDECODE_B="0b000", p_WRITEMODE_A="NORMAL",
            p_WRITEMODE_B="NORMAL", p_GSR="DISABLED", **ports)


def _geom_layout(width):
    # corner offsets: x0 - 1, x1, and the rows' y0 - 1, y1 times the frame width (the corners a
    # box's sum reads: a row's address offset needs no multiplier), and the area
    c = signed((OFFSET_MAX + 1).bit_length() + 1)
    r = signed(((OFFSET_MAX + 1) * width).bit_length() + 1)
    return data.StructLayout({"x0": c, "x1": c, "y0w": r, "y1w": r,
                              "area": ((2 * OFFSET_MAX + 1) ** 2).bit_length()})


class Parts(wiring.Component):
    """The body-part stage: per frame, the detection stage's first emit pass in, per ROI pixel
    ``(part, weight)`` out (raster order), then the summary.

    Members
    -------
    i : In(stream.Signature(detect_out_layout(params)))
    o : Out(stream.Signature(part_label_layout))
    summary : Out(stream.Signature(parts_summary_layout))
    """

    #: The scan's move in copies, one per group of what it enables: the queue (and the
    #: control), the ROI map's read pipeline, the scan's position, the ROI map's read address.
    MOVE_QUEUE, MOVE_PIPE, MOVE_SCAN, MOVE_ROI = 0, 1, 2, 3
    MOVE_COPIES = 4

    def __init__(self, tables, params=DEFAULT):
        self._params, self._tables = check_tables(self, params, tables)
        super().__init__({
            "i": In(stream.Signature(detect_out_layout(params))),
            "o": Out(stream.Signature(part_label_layout)),
            "summary": Out(stream.Signature(parts_summary_layout)),
        })

    @property
    def steps(self):
        """Read steps per ROI pixel: one box (four table reads) each, 2L + 1 boxes."""
        return steps_per_pixel(self._tables.n_layers)

    def elaborate(self, platform):
        m = Module()
        p, tb = self._params, self._tables
        W, H, P = p.width, p.height, p.pixels
        L = tb.n_layers
        NB = 2 * L + 1                       # boxes: the pixel itself, then two per layer
        SB = sat_bits(p)
        gl = _geom_layout(W)
        # comparisons: box sums (< 2**SB), n(x) * A and thresholds x area (< 2**(8 + area bits))
        wide = signed(max(SB, 8 + Shape.cast(gl["area"].shape).width) + 2)

        # ---- memories
        m.submodules.sat = sat = SatStore(SB, P)
        # without Yosys' read-before-write emulation: the build writes it while the scan's
        # read pipeline holds still, and the scan reads it after the build
        roi_rd, roi_wr, roi_data = unchecked_memory(m, "roi", 1, P)
        geom_init = []
        for k in range(SCALES):
            geom_init.append({"x0": -1, "x1": 0, "y0w": -W, "y1w": 0, "area": 1})
            for x0, x1, y0, y1, area in tb.geometry[k]:
                geom_init.append({"x0": x0 - 1, "x1": x1, "y0w": (y0 - 1) * W, "y1w": y1 * W,
                                  "area": area})
        m.submodules.geom = geom = Memory(shape=gl, depth=SCALES * NB, init=geom_init)
        g_rd = geom.read_port()
        thr_l = data.ArrayLayout(wide, 3)
        thr_init = [[int(v) for v in tb.thr_area[k][li]] for k in range(SCALES)
                    for li in range(L)]
        m.submodules.thr = thr = Memory(shape=thr_l, depth=SCALES * L, init=thr_init)
        t_rd = thr.read_port()
        leaf_init = [int(pt) | (int(w) << 4) for pt, w in zip(tb.parts, tb.weights)]
        m.submodules.leaf = leaf = Memory(shape=12, depth=4 ** L, init=leaf_init)
        l_rd = leaf.read_port()
        kinds = Const(sum(1 << li for li, k in enumerate(tb.kinds) if k == "sil"), L)
        m.submodules.fifo = fifo = SyncFIFOBuffered(width=12, depth=FIFO_DEPTH)

        BUILD, DRAIN, DIV, BASE, SCAN, SUM = range(6)
        state = Signal(range(6), init=BUILD)
        busy = Signal()
        cycles = Signal(32)
        stalls = Signal(32)
        stalled = Signal()

        # ---- build: B0 (input beat) .. B0 + LATENCY (the row above back; write)
        inp = detect_out_layout(p)(self.i.payload)
        m.d.comb += self.i.ready.eq(state == BUILD)
        fire = self.i.valid & self.i.ready
        bx = Signal(range(W))
        by = Signal(range(H))
        bi = Signal(range(P))
        rowsum = Signal(SB)
        is_roi = inp.person & (inp.s != 0)
        n_in = Mux(is_roi, inp.s, 0)
        row_new = Mux(bx == 0, 0, rowsum) + n_in
        count = Signal(16)
        nsum = Signal(SB)
        xmin, xmax = Signal(range(W), init=W - 1), Signal(range(W))
        ymin, ymax = Signal(range(H), init=H - 1), Signal(range(H))
        with m.If(fire):
            m.d.sync += [bx.eq(Mux(bx == W - 1, 0, bx + 1)), bi.eq(bi + 1),
                         rowsum.eq(row_new)]
            with m.If(bx == W - 1):
                m.d.sync += by.eq(by + 1)
            with m.If(is_roi):
                m.d.sync += [count.eq(count + 1), nsum.eq(nsum + inp.s)]
                with m.If(bx < xmin):
                    m.d.sync += xmin.eq(bx)
                with m.If(bx > xmax):
                    m.d.sync += xmax.eq(bx)
                with m.If(by < ymin):
                    m.d.sync += ymin.eq(by)
                with m.If(by > ymax):
                    m.d.sync += ymax.eq(by)
        # the beat's table entry waits LATENCY cycles for the entry above it
        pipe = [(Signal(name=f"b{k}_v"), Signal(range(P), name=f"b{k}_i"),
                 Signal(SB, name=f"b{k}_r"), Signal(name=f"b{k}_top"))
                for k in range(SatStore.LATENCY)]
        m.d.sync += [pipe[0][0].eq(fire), pipe[0][1].eq(bi), pipe[0][2].eq(row_new),
                     pipe[0][3].eq(by == 0)]
        for k in range(1, SatStore.LATENCY):
            m.d.sync += [pipe[k][n].eq(pipe[k - 1][n]) for n in range(4)]
        bv, bidx, brow, btop = pipe[-1]
        building = (state == BUILD) | (state == DRAIN)
        above = Mux(btop, 0, sat.b_data)
        m.d.comb += [roi_wr.addr.eq(bi), roi_wr.data.eq(is_roi), roi_wr.en.eq(fire)]

        # ---- classify: sequencer, I0 (step) .. I1 (geometry) .. I2 (corners) .. +LATENCY
        # (corner data) .. (differences) .. (box sum) .. (compare) .. (leaf read) .. FIFO
        bucket = Signal(range(SCALES))
        gbase = Signal(range(SCALES * NB))
        tbase = Signal(range(SCALES * L))
        sx, sy, sa = Signal(range(W)), Signal(range(H + 1)), Signal(range(P + W + 1))
        # the ROI map is read three cycles ahead of the decision (Q): R1 = the read in flight,
        # R2 = its bit registered, Q = registered again. The block RAM's slow clock-to-output
        # meets no logic, and R2 may sit next to the block RAM, Q next to the sequencer: with
        # 206 of 208 block RAMs used, the ROI map's can be far from it (the chip's slowest
        # path at one register, docs/chip.md 6). The pipeline moves whenever the scan does.
        rx, ry, ra = Signal(range(W)), Signal(range(H)), Signal(range(P))
        rv = Signal()
        r2x, r2y = Signal(range(W)), Signal(range(H))
        r2v = Signal()
        r2bit = Signal()
        qx, qy = Signal(range(W)), Signal(range(H))
        qv = Signal()
        qbit = Signal()
        inflight = Signal(range(FIFO_DEPTH + 1))
        # room in the label FIFO for one more pixel, from last cycle's level and pixels in
        # flight (a register: the level is an adder, and the room gates the whole scan). Their
        # sum only grows by a start, and two starts are at least `steps` (>= 3) cycles apart,
        # so in a cycle that can start a pixel the sum is at most last cycle's
        can_start = Signal(init=1)
        m.d.sync += can_start.eq((fifo.level + inflight) < FIFO_DEPTH)
        # `sy > ymax`, kept in a register beside `sy` (the compare fed the clock enables of
        # the whole read pipeline, docs/chip.md 6): the scan only steps from a row inside the
        # box, so it ends when it steps past the end of row `ymax`
        scan_done = Signal()
        seen = qv & qbit

        # The scan and the steps run side by side: the scan moves one bounding-box pixel a
        # cycle through the read pipeline and puts each ROI pixel it finds into a queue of
        # SCAN_QUEUE coordinates; the stepper takes one from the queue and runs its read
        # steps, the next pixel's straight after (golden.tree.scan_schedule). The scan waits
        # only while the queue is full, so the bounding box's pixels outside the ROI cost
        # cycles only where the queued ROI pixels' steps cannot cover them. While a pixel
        # waits for room in the label FIFO, scan and stepper both stand still (`frozen`), so
        # the busy cycles do not depend on the output's stalls.
        qd = SCAN_QUEUE
        qw = len(qx)
        q_mem = Array(Signal(qw + len(qy), name=f"cq{k}") for k in range(qd))
        # the write pointer one-hot: the free entry it points at is written every cycle the
        # queue has room, and a push only moves it on, so no entry's enable waits for the push
        # decision (with it, the queue's entries were among the chip's slowest endpoints,
        # docs/chip.md 6)
        q_wsel = Signal(qd, init=1)
        q_rp = Signal(range(qd))
        q_cnt = Signal(range(qd + 1))
        # `q_cnt != 0`, `q_cnt != qd` and `state == SCAN` in registers beside them, and the
        # stepper's last step (`j == steps - 1` while stepping): the scan's decisions read
        # registers only (from the state and the count they were the chip's slowest path)
        q_any = Signal()
        q_room, n_q_room = Signal(init=1), Signal()
        in_scan, n_in_scan = Signal(), Signal(init=1)
        stepping = Signal()
        px, py = Signal(range(W)), Signal(range(H))
        j = Signal(range(self.steps))
        last_step = Signal()
        want = in_scan & (~stepping | last_step) & q_any
        frozen = Signal()
        start = Signal()
        m.d.comb += [frozen.eq(want & ~can_start), start.eq(want & can_start)]
        # The scan's move, in copies (MOVE_*): one net reached the queue, the read pipeline,
        # the scan's position and the ROI map's read address. Copy c reads, for each bit b of
        # c, the complement twin of one of two registers instead of the register, so that Yosys
        # does not merge the copies back (as in the selection's emit advance)
        moves = [Signal(name=f"move_c{c}") for c in range(self.MOVE_COPIES)]
        twins = [(in_scan, n_in_scan), (q_room, n_q_room)]
        for c, mv in enumerate(moves):
            sc, room = (~n if c >> b & 1 else r for b, (r, n) in enumerate(twins))
            m.d.comb += mv.eq(sc & ~frozen & (~seen | room))
        self._scan = dict(moves=moves, twins=twins, in_scan=in_scan, state=state, SCAN=SCAN,
                          last_step=last_step, stepping=stepping, j=j, q_cnt=q_cnt,
                          q_any=q_any, q_room=q_room)        # for tests
        move = moves[self.MOVE_QUEUE]
        push = move & seen
        done_px = Signal()            # a pixel's result goes into the FIFO this cycle
        with m.If(start & ~done_px):
            m.d.sync += inflight.eq(inflight + 1)
        with m.Elif(~start & done_px):
            m.d.sync += inflight.eq(inflight - 1)
        for k in range(qd):
            with m.If(q_wsel[k] & q_room):
                m.d.sync += q_mem[k].eq(Cat(qx, qy))
        with m.If(push):
            m.d.sync += q_wsel.eq(q_wsel.rotate_left(1))
        with m.If(start):
            m.d.sync += q_rp.eq(Mux(q_rp == qd - 1, 0, q_rp + 1))
        with m.If(push & ~start):
            m.d.sync += [q_cnt.eq(q_cnt + 1), q_any.eq(1), q_room.eq(q_cnt != qd - 1),
                         n_q_room.eq(q_cnt == qd - 1)]
        with m.Elif(~push & start):
            m.d.sync += [q_cnt.eq(q_cnt - 1), q_any.eq(q_cnt != 1), q_room.eq(1),
                         n_q_room.eq(0)]
        with m.If(stepping & ~frozen):
            m.d.sync += [j.eq(j + 1), last_step.eq(j == self.steps - 2)]
        with m.If(start):
            head = q_mem[q_rp]
            # steps >= 3 (steps_per_pixel): a pixel's first step is never its last
            m.d.sync += [px.eq(head[:qw]), py.eq(head[qw:]), j.eq(0), last_step.eq(0),
                         stepping.eq(1)]
        with m.Elif(last_step & ~frozen):
            m.d.sync += stepping.eq(0)
        all_done = (in_scan & scan_done & ~rv & ~r2v & ~qv & ~q_any & ~stepping
                    & (inflight == 0))

        def advance(x, y, a):
            at_end = x == xmax
            return [sx.eq(Mux(at_end, xmin, x + 1)), sy.eq(Mux(at_end, y + 1, y)),
                    scan_done.eq(at_end & (y == ymax)),
                    sa.eq(Mux(at_end, a + W - (xmax - xmin), a + 1))]

        # the read pipeline moves one place: R2 -> Q, R1 -> R2, the scan's next pixel -> R1
        with m.If(moves[self.MOVE_PIPE]):
            m.d.sync += [qx.eq(r2x), qy.eq(r2y), qv.eq(r2v), qbit.eq(r2bit),
                         r2x.eq(rx), r2y.eq(ry), r2v.eq(rv),
                         r2bit.eq(roi_data)]
        with m.If(moves[self.MOVE_SCAN]):
            with m.If(~scan_done):
                m.d.sync += [rx.eq(sx), ry.eq(sy), ra.eq(sa), rv.eq(1)]
                m.d.sync += advance(sx, sy, sa)
            with m.Else():
                m.d.sync += rv.eq(0)

        # the ROI map: the scan's next address, or R1's again while the scan waits (its data
        # must still be there when the scan moves on)
        m.d.comb += roi_rd.addr.eq(Mux(moves[self.MOVE_ROI], sa, ra))
        issue = Signal()
        m.d.comb += issue.eq(stepping & ~frozen)
        box = j
        m.d.comb += g_rd.addr.eq(gbase + box)
        # the pixel's row as an address, y * W, in shifted adds (no multiplier on the way to the
        # table's read addresses: with one they were the part stage's slowest paths)
        yw = sum(py << b for b in range(W.bit_length()) if W >> b & 1)
        i1 = dict(v=Signal(), x=Signal(range(W)), yw=Signal(range(P)), box=Signal(range(NB)))
        m.d.sync += [i1["v"].eq(issue), i1["x"].eq(px), i1["yw"].eq(yw), i1["box"].eq(box)]
        # the geometry registered (I1 -> I1r) before the corner arithmetic
        g = Signal(gl)
        i1r = {n: Signal.like(v, name=f"i1r_{n}") for n, v in i1.items()}
        m.d.sync += [g.eq(g_rd.data)] + [i1r[n].eq(i1[n]) for n in i1]
        i1 = i1r

        def clamp(v, low, top):
            return Mux(v < low, low, Mux(v > top, top, v))

        # the box's four corners: (y1, x1), (y0 - 1, x1), (y1, x0 - 1), (y0 - 1, x0 - 1); rows
        # as multiples of W (row -1 is -W: its corners read 0, whatever the address)
        cx1, cx0 = Signal(signed(10)), Signal(signed(10))
        rw = signed(Shape.cast(gl["y1w"].shape).width + 2)
        cya, cyb = Signal(rw), Signal(rw)
        m.d.comb += [cx1.eq(clamp(i1["x"] + g.x1, -1, W - 1)),
                     cx0.eq(clamp(i1["x"] + g.x0, -1, W - 1)),
                     cya.eq(clamp(i1["yw"] + g.y1w, -W, (H - 1) * W)),
                     cyb.eq(clamp(i1["yw"] + g.y0w, -W, (H - 1) * W))]
        ab = Shape.cast(range(P)).width
        i2 = dict(v=Signal(), box=Signal(range(NB)), area=Signal(gl["area"].shape),
                  cx1=Signal(range(W)), cx0=Signal(range(W)), cya=Signal(ab),
                  cyb=Signal(ab), z=Signal(4))
        m.d.sync += [i2["v"].eq(i1["v"]), i2["box"].eq(i1["box"]), i2["area"].eq(g.area),
                     i2["cx1"].eq(cx1[:len(i2["cx1"])]), i2["cx0"].eq(cx0[:len(i2["cx0"])]),
                     i2["cya"].eq(cya[:ab]), i2["cyb"].eq(cyb[:ab]),
                     i2["z"].eq(Cat((cx1 < 0) | (cya < 0), (cx1 < 0) | (cyb < 0),
                                    (cx0 < 0) | (cya < 0), (cx0 < 0) | (cyb < 0)))]
        corner = {"a": (i2["cya"], i2["cx1"]), "b": (i2["cyb"], i2["cx1"]),
                  "c": (i2["cya"], i2["cx0"]), "d": (i2["cyb"], i2["cx0"])}
        caddr = {n: (y + x)[:ab] for n, (y, x) in corner.items()}
        # SatStore port A: the build's writes, or a corner read; port B: the build's read of
        # the row above, or a corner read; ports C and D: corner reads
        m.d.comb += [
            sat.a_addr.eq(Mux(building, bidx, caddr["a"])), sat.a_wdata.eq(brow + above),
            sat.a_we.eq(bv & building),
            sat.b_addr.eq(Mux(building, bi - W, caddr["b"])),
            sat.c_addr.eq(caddr["c"]), sat.d_addr.eq(caddr["d"]),
        ]
        # the step's data comes back LATENCY cycles after I2
        dl = [dict(v=Signal(name=f"d{k}_v"), box=Signal(range(NB), name=f"d{k}_box"),
                   area=Signal(gl["area"].shape, name=f"d{k}_area"), z=Signal(4, name=f"d{k}_z"))
              for k in range(SatStore.LATENCY)]
        src = i2
        for st in dl:
            m.d.sync += [st[n].eq(src[n]) for n in st]
            src = st
        d = dl[-1]
        # box sum: (A - B) - (C - D), a corner outside the frame (row or column -1) reads 0;
        # the two differences registered (S6) before their difference (S7): both carry chains
        # in one cycle after the table's outputs were among the chip's slowest paths
        cv = {n: Mux(d["z"][k], 0, getattr(sat, f"{n}_data")) for k, n in enumerate("abcd")}
        s6 = dict(v=Signal(name="s6_v"), box=Signal(range(NB), name="s6_box"),
                  area=Signal(gl["area"].shape, name="s6_area"),
                  right=Signal(signed(SB + 1), name="s6_right"),
                  left=Signal(signed(SB + 1), name="s6_left"))
        m.d.sync += [s6["v"].eq(d["v"]), s6["box"].eq(d["box"]), s6["area"].eq(d["area"]),
                     s6["right"].eq(cv["a"] - cv["b"]), s6["left"].eq(cv["c"] - cv["d"])]
        s7 = dict(v=Signal(), box=Signal(range(NB)), area=Signal(gl["area"].shape),
                  n=Signal(signed(SB + 2)))
        m.d.sync += [s7["v"].eq(s6["v"]), s7["box"].eq(s6["box"]),
                     s7["area"].eq(s6["area"]), s7["n"].eq(s6["right"] - s6["left"])]
        # box result: the pixel's nearness (box 0), or a bin's sum with its layer's thresholds
        # the layer's thresholds: read with the box's differences (S6), registered at S7
        lay_d = Signal(range(L))
        m.d.comb += [lay_d.eq((s6["box"] - 1) >> 1), t_rd.addr.eq(tbase + lay_d)]
        ta = Signal(thr_l)
        m.d.sync += ta.eq(t_rd.data)
        nx = Signal(8)
        s8 = dict(v=Signal(), box=Signal(range(NB)), n=Signal(signed(SB + 2)), prod=Signal(wide))
        with m.If(s7["v"] & (s7["box"] == 0)):
            m.d.sync += nx.eq(s7["n"][:8])
        m.d.sync += [s8["v"].eq(s7["v"]), s8["box"].eq(s7["box"]), s8["n"].eq(s7["n"]),
                     s8["prod"].eq(nx * s7["area"])]
        # S8 -> S9: the differences the quantisers compare, each a carry chain of its own
        # (a difference and then its compare in one cycle was the chip's slowest path,
        # docs/chip.md 6): `n x A - t` of the box's silhouette threshold, and the layer's
        # depth difference `n1 - n` (n1: the first bin's sum, kept at S8)
        second8 = ~s8["box"][0]          # boxes 2, 4, ..: a layer's second bin
        n1 = Signal(signed(SB + 2))
        with m.If(s8["v"] & (s8["box"] != 0) & ~second8):
            m.d.sync += n1.eq(s8["n"])
        s9 = dict(v=Signal(), box=Signal(range(NB)), n=Signal(signed(SB + 2)),
                  pt=Signal(signed(wide.width + 2)), dd=Signal(signed(SB + 3)),
                  ta=Signal(thr_l))
        m.d.sync += [s9["v"].eq(s8["v"]), s9["box"].eq(s8["box"]), s9["n"].eq(s8["n"]),
                     s9["pt"].eq(s8["prod"] - Mux(second8, ta[1], ta[0])),
                     s9["dd"].eq(n1 - s8["n"]), s9["ta"].eq(ta)]
        lay9 = Signal(range(L))
        m.d.comb += lay9.eq((s9["box"] - 1) >> 1)
        second = ~s9["box"][0]
        is_sil = kinds.bit_select(lay9, 1)
        bit = Signal()
        m.d.comb += bit.eq(s9["n"] < s9["pt"])
        bit1 = Signal()
        dd, t9 = s9["dd"], s9["ta"]
        level = (dd > t9[0]).as_unsigned() + (dd > t9[1]) + (dd > t9[2])
        h = Mux(is_sil, Cat(bit, bit1), level[:2])
        addr = Signal(2 * L)
        leaf_v = Signal()
        m.d.sync += leaf_v.eq(0)
        with m.If(s9["v"] & (s9["box"] != 0)):
            with m.If(~second):
                m.d.sync += bit1.eq(bit)
            with m.Else():
                m.d.sync += addr.eq(Cat(h, addr[:-2]) if L > 1 else h)
                with m.If(s9["box"] == NB - 1):
                    m.d.sync += leaf_v.eq(1)
        m.d.comb += [l_rd.addr.eq(addr)]
        leaf_v2 = Signal()
        m.d.sync += leaf_v2.eq(leaf_v)
        m.d.comb += [fifo.w_data.eq(l_rd.data), fifo.w_en.eq(leaf_v2), done_px.eq(leaf_v2),
                     self.o.valid.eq(fifo.r_rdy), self.o.payload.eq(fifo.r_data),
                     fifo.r_en.eq(self.o.ready)]

        # ---- control
        sum_valid = Signal()
        # The summary is read from the registers themselves, which hold still in SUM (the cycle
        # counter stops there; nothing is counted or built): no copy of them registered under
        # the end-of-frame decision, whose fan-out into 110 clock enables and two 32-bit adders
        # were among the part stage's slowest paths (docs/chip.md 6)
        out_sum = parts_summary_layout(self.summary.payload)
        m.d.comb += [self.summary.valid.eq(sum_valid), out_sum.bucket.eq(bucket),
                     out_sum.roi_pixels.eq(count), out_sum.near_sum.eq(nsum),
                     out_sum.p_cycles.eq(cycles), out_sum.p_stalls.eq(stalls)]
        rem = Signal(SB)
        quo = Signal(8)
        # The divisor shifted to the step's bit, a register shifted right each step: no barrel
        # shifter of the count by `dstep` before the compare (the divider's `rem` was among the
        # chip's slowest endpoints, docs/chip.md 6)
        dsh = Signal(SB + DIV_STEPS)
        dstep = Signal(range(DIV_STEPS))
        with m.If(busy & (state != SUM)):
            m.d.sync += cycles.eq(cycles + 1)
        # A stall is counted a cycle after it happens, as in the selection stage (`stalled`
        # reads the scan's end compare, the FIFO's level and the read pipeline's valid bits:
        # into the 32-bit counter's enable that was the chip's slowest path, docs/chip.md 6);
        # the last one is in by SUM (the last cycle before it is no stall)
        stall_d = Signal()
        m.d.sync += stall_d.eq(busy & stalled)
        with m.If(stall_d):
            m.d.sync += stalls.eq(stalls + 1)
        # stalls: no input beat while building; a ROI pixel waiting for output room; the scan
        # and the pipeline done, with results still waiting to be taken
        m.d.comb += stalled.eq(((state == BUILD) & ~self.i.valid) | frozen
                               | (all_done & (fifo.level != 0)))
        pipe_busy = Cat(*[st[0] for st in pipe]).any()
        # The scale bucket and the table bases, computed ahead in registers that follow their
        # inputs every cycle: the ROI count and box are final from DRAIN on, and the quotient's
        # bits from 2 up before the last two DIV steps, so BASE takes final values, and no path
        # runs from the count through a multiplier into the bases in one cycle (the chip's
        # slowest path as placed at 84.41 MHz before session 36, docs/chip.md 6).
        count_zero = Signal()
        k_pre = Signal(range(SCALES))
        g_pre = Signal.like(gbase)
        t_pre = Signal.like(tbase)
        yw_pre = Signal(range(P))
        sa_pre = Signal.like(sa)
        m.d.sync += [count_zero.eq(count == 0), k_pre.eq(Mux(count_zero, 0, quo >> 2)),
                     g_pre.eq(k_pre * NB), t_pre.eq(k_pre * L),
                     yw_pre.eq(ymin * W), sa_pre.eq(yw_pre + xmin)]
        with m.Switch(state):
            with m.Case(BUILD):
                with m.If(fire & ~busy):
                    m.d.sync += [busy.eq(1), cycles.eq(1), stalls.eq(0)]
                with m.If(fire & inp.last):
                    m.d.sync += state.eq(DRAIN)
            with m.Case(DRAIN):
                with m.If(~pipe_busy):
                    m.d.sync += [state.eq(DIV), rem.eq(nsum), quo.eq(0),
                                 dstep.eq(DIV_STEPS - 1), dsh.eq(count << (DIV_STEPS - 1))]
            with m.Case(DIV):
                # dsh == count << dstep
                with m.If(rem >= dsh):
                    m.d.sync += [rem.eq(rem - dsh), quo.eq(quo | (1 << dstep))]
                m.d.sync += [dstep.eq(dstep - 1), dsh.eq(dsh >> 1)]
                with m.If(dstep == 0):
                    m.d.sync += state.eq(BASE)
            with m.Case(BASE):
                m.d.sync += [bucket.eq(k_pre), gbase.eq(g_pre), tbase.eq(t_pre),
                             sx.eq(xmin), sy.eq(Mux(count_zero, ymax + 1, ymin)),
                             scan_done.eq(count_zero),
                             sa.eq(sa_pre), rv.eq(0), r2v.eq(0), qv.eq(0),
                             state.eq(SCAN), in_scan.eq(1), n_in_scan.eq(0)]
            with m.Case(SCAN):
                with m.If(all_done & (fifo.level == 0)):
                    m.d.sync += [state.eq(SUM), sum_valid.eq(1), in_scan.eq(0),
                                 n_in_scan.eq(1)]
            with m.Case(SUM):
                with m.If(self.summary.ready):
                    m.d.sync += [sum_valid.eq(0), state.eq(BUILD), busy.eq(0), bx.eq(0),
                                 by.eq(0), bi.eq(0), count.eq(0), nsum.eq(0),
                                 xmin.eq(W - 1), xmax.eq(0), ymin.eq(H - 1), ymax.eq(0)]
        return m


class Merge(wiring.Component):
    """Joins the detection stage's second emit pass with the part labels: a person pixel with
    a valid depth waits for its label; every other pixel gets part 0.

    Members
    -------
    i : In(stream.Signature(detect_out_layout(params)))
    labels : In(stream.Signature(part_label_layout))
    o : Out(stream.Signature(parts_out_layout(params)))
    """

    def __init__(self, params=DEFAULT):
        self._params = params
        super().__init__({
            "i": In(stream.Signature(detect_out_layout(params))),
            "labels": In(stream.Signature(part_label_layout)),
            "o": Out(stream.Signature(parts_out_layout(params))),
        })

    def elaborate(self, platform):
        m = Module()
        px = detect_out_layout(self._params)(self.i.payload)
        lab = part_label_layout(self.labels.payload)
        roi = px.person & (px.s != 0)
        have = ~roi | self.labels.valid
        m.d.comb += [
            self.o.valid.eq(self.i.valid & have),
            self.i.ready.eq(self.o.ready & have),
            self.labels.ready.eq(self.o.ready & self.i.valid & roi),
            self.o.p.t.eq(px.t), self.o.p.seg.eq(px.seg), self.o.p.person.eq(px.person),
            self.o.p.s.eq(px.s),
            self.o.p.part.eq(Mux(roi, lab.part, 0)), self.o.p.weight.eq(Mux(roi, lab.weight, 0)),
            self.o.p.first.eq(px.first), self.o.p.last.eq(px.last),
        ]
        return m


class PartsTop(wiring.Component):
    """The body-part top: depth stream in; per pixel ``(t, seg, person, part, weight)`` and per
    frame the detection and part-stage summary out.

    Members
    -------
    i : In(stream.Signature(depth_in_layout))
    o : Out(stream.Signature(parts_out_layout(params)))
    summary : Out(stream.Signature(parts_top_summary_layout(dp, params)))
        The detection and part-stage summaries and the key-point sums (``hw/keypoints.py``).
    """

    def __init__(self, tables, params=DEFAULT, dp=DETECT_DEFAULT):
        from .detect import check_detect
        self._params, self._dp = check_detect(self, params, dp)
        check_tables(self, params, tables)
        self._tables = tables
        super().__init__({
            "i": In(stream.Signature(depth_in_layout)),
            "o": Out(stream.Signature(parts_out_layout(params))),
            "summary": Out(stream.Signature(parts_top_summary_layout(dp, params))),
        })

    def elaborate(self, platform):
        from .detect import Detector
        m = Module()
        p, dp = self._params, self._dp
        m.submodules.detect = det = Detector(p, dp, passes=2)
        self._detect = det                       # for tests that look inside
        m.submodules.parts = parts = Parts(self._tables, p)
        self._parts = parts
        m.submodules.merge = merge = Merge(p)
        m.submodules.keys = keys = KeyPointSums(p)
        # a register slice after the selection's output pass: the merge's ready (from the
        # chip's output) no longer reaches the selection's emit pipeline in the same cycle
        # (the part stage's input, the first pass, takes a beat a cycle while it builds)
        m.submodules.out_slice = out_slice = SkidBuffer(detect_out_layout(p))
        # and one after the label FIFO: its block-RAM read data (no output register) reached
        # the merge and the key-point multipliers in the same cycle, and the merge's ready the
        # FIFO's read enable; both were the chip's slowest paths (docs/chip.md 6)
        m.submodules.label_slice = label_slice = SkidBuffer(part_label_layout)
        wiring.connect(m, wiring.flipped(self.i), det.i)
        wiring.connect(m, det.tap, parts.i)
        wiring.connect(m, det.o, out_slice.i)
        wiring.connect(m, out_slice.o, merge.i)
        wiring.connect(m, parts.o, label_slice.i)
        wiring.connect(m, label_slice.o, merge.labels)
        wiring.connect(m, merge.o, keys.i)
        wiring.connect(m, keys.o, wiring.flipped(self.o))
        # one summary per frame: all three parts, when all are there. The three are told it
        # was taken one cycle later, from a register (their valids hold until then): the
        # downstream ready no longer runs through the join into every stage's end-of-frame
        # logic in one cycle (a slowest path of the chip, docs/chip.md 6). A summary a frame
        # can spare the cycle.
        all3 = det.summary.valid & parts.summary.valid & keys.summary.valid
        taken = Signal()
        ds = detect_summary_layout(dp)(det.summary.payload)
        ps = parts_summary_layout(parts.summary.payload)
        ks = keypoint_summary_layout(p)(keys.summary.payload)
        out = parts_top_summary_layout(dp, p)(self.summary.payload)
        m.d.comb += [self.summary.valid.eq(all3 & ~taken),
                     det.summary.ready.eq(taken),
                     parts.summary.ready.eq(taken),
                     keys.summary.ready.eq(taken)]
        m.d.sync += taken.eq(self.summary.valid & self.summary.ready)
        m.d.comb += [out[name].eq(ds[name]) for name, _ in detect_summary_layout(dp)]
        m.d.comb += [out[name].eq(ps[name]) for name, _ in parts_summary_layout]
        m.d.comb += [out[name].eq(ks[name]) for name, _ in keypoint_summary_layout(p)]
        return m
