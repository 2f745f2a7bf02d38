"""The chip on a board: a serial-port wrapper (UART, 8N1) and the ULX3S build.

Wire protocol (the host side is ``sim.board``):

* **In** (host -> board): every depth pixel as two bytes, little-endian, of a 16-bit word
  ``first << 15 | last << 14 | depth_mm`` (depth 0..16383 mm; 0 = invalid). The markers are
  the chip's own, so a host can send malformed frames and read the chip's flags back. After a
  pause of ``resync_bits`` bit times inside a word the byte phase starts again (a lost byte
  costs one frame, not the session).
* **Out** (board -> host): per result pixel one byte ``person << 4 | part`` (always < 0x20);
  per frame, after its pixels, the sync byte ``0xA5`` and the chip's summary
  (``layouts.chip_summary_layout``) as ``ceil(bits / 8)`` bytes, least significant first.

The link is the bottleneck on a board (1 Mbaud by default: about 2 frames/s at 176x144); the
chip itself stalls without loss on both streams, as the co-simulations check.
"""

from amaranth.hdl import Cat, Const, Module, Signal
from amaranth.lib import stream, wiring
from amaranth.lib.cdc import FFSynchronizer
from amaranth.lib.fifo import SyncFIFOBuffered
from amaranth.lib.wiring import In, Out

from golden.chip import ChipConfig

__all__ = ["UartRx", "UartTx", "SerialChip", "Ulx3sChip", "SUMMARY_SYNC", "DEPTH_MAX",
           "BAUD", "CLOCK_HZ", "summary_bytes"]

SUMMARY_SYNC = 0xA5
DEPTH_MAX = (1 << 14) - 1
#: the ULX3S's oscillator and the default link rate (the FT231X does 1 Mbaud exactly)
CLOCK_HZ = 25_000_000
BAUD = 1_000_000


def summary_bytes(dp, params):
    """Bytes of one summary on the wire, after the sync byte."""
    from .layouts import chip_summary_layout
    return (chip_summary_layout(dp, params).size + 7) // 8


class UartRx(wiring.Component):
    """8N1 receiver: ``rx`` (idle high) -> a stream of bytes. ``divisor`` clocks per bit. A byte
    whose stop bit is low, or that arrives before the last one was taken, is dropped and
    counted in ``errors`` (saturating)."""

    def __init__(self, divisor):
        if divisor < 4:
            raise ValueError(f"divisor must be >= 4 clocks per bit, not {divisor}")
        self._div = divisor
        super().__init__({"rx": In(1, init=1), "o": Out(stream.Signature(8)),
                          "errors": Out(8)})

    def elaborate(self, platform):
        m = Module()
        d = self._div
        rx = Signal(init=1)
        m.submodules.sync = FFSynchronizer(self.rx, rx, init=1)
        timer = Signal(range(d * 3 // 2 + 1))
        bits = Signal(range(10))
        shreg = Signal(8)
        with m.If(self.o.valid & self.o.ready):
            m.d.sync += self.o.valid.eq(0)
        with m.FSM():
            with m.State("idle"):
                with m.If(~rx):
                    # sample in the middle of each data bit: 1.5 bit times after the edge
                    m.d.sync += [timer.eq(d * 3 // 2 - 1), bits.eq(0)]
                    m.next = "data"
            with m.State("data"):
                with m.If(timer != 0):
                    m.d.sync += timer.eq(timer - 1)
                with m.Else():
                    m.d.sync += [timer.eq(d - 1), bits.eq(bits + 1)]
                    with m.If(bits == 8):
                        # a bad stop bit, or the last byte not taken yet (overrun): the new
                        # byte is dropped and counted; the line is never stalled
                        bad = ~rx | (self.o.valid & ~self.o.ready)
                        with m.If(~bad):
                            m.d.sync += [self.o.payload.eq(shreg), self.o.valid.eq(1)]
                        with m.Elif(self.errors != 0xFF):
                            m.d.sync += self.errors.eq(self.errors + 1)
                        m.next = "stop"
                    with m.Else():
                        m.d.sync += shreg.eq(Cat(shreg[1:], rx))
            with m.State("stop"):
                # wait for the line to be idle (the rest of the stop bit, or a break's end)
                with m.If(rx):
                    m.next = "idle"
        return m


class UartTx(wiring.Component):
    """8N1 transmitter: a stream of bytes -> ``tx`` (idle high)."""

    def __init__(self, divisor):
        if divisor < 1:
            raise ValueError(f"divisor must be >= 1, not {divisor}")
        self._div = divisor
        super().__init__({"i": In(stream.Signature(8)), "tx": Out(1, init=1)})

    def elaborate(self, platform):
        m = Module()
        d = self._div
        timer = Signal(range(d))
        frame = Signal(10, init=0x3FF)     # start, 8 data bits, stop; shifted out LSB first
        left = Signal(range(11))
        m.d.comb += [self.tx.eq(frame[0]), self.i.ready.eq(left == 0)]
        with m.If(self.i.valid & self.i.ready):
            m.d.sync += [frame.eq(Cat(Const(0, 1), self.i.payload, Const(1, 1))),
                         left.eq(10), timer.eq(d - 1)]
        with m.Elif(left != 0):
            with m.If(timer != 0):
                m.d.sync += timer.eq(timer - 1)
            with m.Else():
                m.d.sync += [frame.eq(Cat(frame[1:], Const(1, 1))), left.eq(left - 1),
                             timer.eq(d - 1)]
        return m


class SerialChip(wiring.Component):
    """The chip behind a serial port (the protocol in the module docstring).

    Members: ``rx`` (In), ``tx`` (Out), and for LEDs ``frame_tick`` (toggles per summary sent),
    ``person`` (the last frame had person pixels), ``error`` (the last frame had a flag set or a
    byte was received with a bad stop bit).
    """

    def __init__(self, config: ChipConfig = None, *, divisor=CLOCK_HZ // BAUD,
                 resync_bits=64, fifo_depth=1024):
        self.config = (config or ChipConfig()).resolved()
        self._div = divisor
        self._resync = resync_bits * divisor
        self._fifo_depth = fifo_depth
        super().__init__({"rx": In(1, init=1), "tx": Out(1, init=1), "frame_tick": Out(1),
                          "person": Out(1), "error": Out(1)})

    def elaborate(self, platform):
        from .layouts import chip_summary_layout
        from .top import PcnnPose
        m = Module()
        cfg = self.config
        p, dp = cfg.params, cfg.dp
        m.submodules.rxu = rxu = UartRx(self._div)
        m.submodules.txu = txu = UartTx(self._div)
        m.submodules.chip = chip = PcnnPose(cfg)
        m.d.comb += [rxu.rx.eq(self.rx), self.tx.eq(txu.tx)]

        # bytes -> depth beats: low byte, then high byte
        low = Signal(8)
        phase = Signal()
        idle = Signal(range(self._resync + 1))
        word = Signal(16)
        m.d.comb += word.eq(Cat(low, rxu.o.payload))
        # The chip takes no input while it relaxes a frame (up to max_sweeps passes) and the
        # line cannot be paused, so words wait in a FIFO: 1024 words are 20480 bit times, 512k
        # clocks at 25 MHz and 1 Mbaud, three times the demo clip's busiest 176x144 frame
        # (166k cycles); an overrun is counted as an error
        m.submodules.fifo = fifo = SyncFIFOBuffered(width=16, depth=self._fifo_depth)
        m.d.comb += [fifo.w_data.eq(word), fifo.w_en.eq(rxu.o.valid & phase),
                     rxu.o.ready.eq(~phase | fifo.w_rdy),
                     chip.i.payload.depth.eq(fifo.r_data[:14]),
                     chip.i.payload.last.eq(fifo.r_data[14]),
                     chip.i.payload.first.eq(fifo.r_data[15]),
                     chip.i.valid.eq(fifo.r_rdy), fifo.r_en.eq(chip.i.ready)]
        with m.If(rxu.o.valid & rxu.o.ready):
            m.d.sync += [phase.eq(~phase), idle.eq(0)]
            with m.If(~phase):
                m.d.sync += low.eq(rxu.o.payload)
        with m.Elif(phase):
            with m.If(idle == self._resync):
                m.d.sync += phase.eq(0)
            with m.Else():
                m.d.sync += idle.eq(idle + 1)

        # results -> bytes: a summary (sync byte + payload) when one is there, else a pixel
        layout = chip_summary_layout(dp, p)
        n_bytes = summary_bytes(dp, p)
        shreg = Signal(8 * n_bytes)
        left = Signal(range(n_bytes + 2))      # summary bytes still to send, sync included
        summ = layout(chip.summary.payload)
        m.d.comb += chip.summary.ready.eq((left == 0) & txu.i.ready)
        with m.If(chip.summary.valid & chip.summary.ready):
            # the sync byte goes out in this cycle; the payload follows from the register
            m.d.sync += [shreg.eq(chip.summary.payload.as_value()), left.eq(n_bytes),
                         self.frame_tick.eq(~self.frame_tick),
                         self.person.eq(summ.person_pixels != 0),
                         self.error.eq((summ.flags != 0) | (rxu.errors != 0))]
        with m.If((left == 0) & chip.summary.valid):
            m.d.comb += [txu.i.payload.eq(SUMMARY_SYNC), txu.i.valid.eq(1)]
        with m.Elif(left != 0):
            m.d.comb += [txu.i.payload.eq(shreg[:8]), txu.i.valid.eq(1)]
            with m.If(txu.i.ready):
                m.d.sync += [shreg.eq(shreg >> 8), left.eq(left - 1)]
        with m.Else():
            px = chip.o.payload
            m.d.comb += [txu.i.payload.eq(Cat(px.part, px.person)), txu.i.valid.eq(chip.o.valid),
                         chip.o.ready.eq(txu.i.ready)]
        return m


class Ulx3sChip(wiring.Component):
    """:class:`SerialChip` on the ULX3S: the FTDI port (``uart`` 0), the 25 MHz clock, button
    F1 as reset (the platform's ``default_rst``), LEDs 0-2 = frame tick, person seen, error,
    LED 7 = a byte is being received."""

    def __init__(self, config: ChipConfig = None, *, baud=BAUD):
        if CLOCK_HZ % baud:
            raise ValueError(f"baud {baud} does not divide the {CLOCK_HZ} Hz clock")
        self.config = config or ChipConfig()
        self.baud = baud
        super().__init__({})

    def elaborate(self, platform):
        m = Module()
        m.submodules.serial = ser = SerialChip(self.config, divisor=CLOCK_HZ // self.baud)
        uart = platform.request("uart", 0)
        m.d.comb += [ser.rx.eq(uart.rx.i), uart.tx.o.eq(ser.tx)]
        for k, sig in ((0, ser.frame_tick), (1, ser.person), (2, ser.error), (7, ~uart.rx.i)):
            m.d.comb += platform.request("led", k).o.eq(sig)
        return m


def ulx3s_platform(device="85F"):
    """The amaranth-boards ULX3S platform with button F1 as the reset."""
    from amaranth_boards import ulx3s
    base = {"12F": ulx3s.ULX3S_12F_Platform, "25F": ulx3s.ULX3S_25F_Platform,
            "45F": ulx3s.ULX3S_45F_Platform, "85F": ulx3s.ULX3S_85F_Platform}[device]

    class Platform(base):
        default_rst = "button_fire"

    return Platform()
