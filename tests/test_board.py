"""The serial wrapper of the board build (``hw/board.py``) and its host side (``sim/board.py``):
the UART, the wire protocol, and the whole chip behind it, bit for bit, at the pin level."""

import numpy as np
import pytest
from amaranth.sim import Simulator
from scenes import mover_frames
from test_detect_hw import DP, P24
from test_parts_golden import random_model

from golden.chip import ChipConfig, run_chip
from golden.features import nominal_focal
from hw.board import SUMMARY_SYNC, SerialChip, UartRx, UartTx, summary_bytes
from sim.board import Decoder, ProtocolError, encode_beats, encode_frames
from sim.host import beats_of

DIV = 4


async def send_byte(ctx, pin, b, div, stop=1):
    for bit in [0] + [(b >> k) & 1 for k in range(8)] + [stop]:
        ctx.set(pin, bit)
        await ctx.tick().repeat(div)


async def recv_bytes(ctx, pin, div, out, until):
    """Sample an 8N1 line in the middle of each bit; append bytes to ``out``."""
    while not until():
        await ctx.tick().until(pin == 0)
        await ctx.tick().repeat(div + div // 2)
        b = 0
        for k in range(8):
            b |= ctx.get(pin) << k
            await ctx.tick().repeat(div)
        assert ctx.get(pin) == 1, "stop bit"
        out.append(b)


def test_uart_round_trip_and_bad_stop_bit():
    """Every byte value through UartTx -> UartRx; a byte with a low stop bit is dropped and
    counted, and the line recovers."""
    tx, rx = UartTx(5), UartRx(5)
    from amaranth.hdl import Module
    m = Module()
    m.submodules.tx, m.submodules.rx = tx, rx
    sent = list(range(256)) + [0x55, 0xAA]
    got = []

    async def bench(ctx):
        ctx.set(rx.o.ready, 1)
        for b in sent:
            ctx.set(tx.i.valid, 1)
            ctx.set(tx.i.payload, b)
            await ctx.tick().until(tx.i.ready)
        ctx.set(tx.i.valid, 0)

    async def wire(ctx):
        async for _, _, line in ctx.tick().sample(tx.tx):
            ctx.set(rx.rx, line)

    async def sink(ctx):
        while len(got) < len(sent):
            _, _, v, p = await ctx.tick().sample(rx.o.valid, rx.o.payload)
            if v:
                got.append(p)

    sim = Simulator(m)
    sim.add_clock(1e-6)
    sim.add_testbench(bench)
    sim.add_process(wire)
    sim.add_testbench(sink)
    sim.run_until(1e-6 * 60 * len(sent))
    assert got == sent

    rx2 = UartRx(4)
    got2 = []

    async def bad(ctx):
        ctx.set(rx2.o.ready, 1)
        await ctx.tick().repeat(8)
        await send_byte(ctx, rx2.rx, 0x3C, 4, stop=0)
        await ctx.tick().repeat(20)          # the line held low (a break), then idle
        ctx.set(rx2.rx, 1)
        await ctx.tick().repeat(20)
        await send_byte(ctx, rx2.rx, 0xC3, 4)
        await ctx.tick().repeat(12)
        assert ctx.get(rx2.errors) == 1

    async def sink2(ctx):
        async for _, _, v, p in ctx.tick().sample(rx2.o.valid, rx2.o.payload):
            if v and (not got2 or got2[-1] is None):
                got2.append(p)
            elif not v and got2 and got2[-1] is not None:
                got2.append(None)

    sim = Simulator(rx2)
    sim.add_clock(1e-6)
    sim.add_testbench(bad)
    sim.add_process(sink2)
    sim.run()
    assert [b for b in got2 if b is not None] == [0xC3]


def test_wire_encoding_and_decoder_errors():
    d = np.array([0, 16383, 700, 5000])
    f = np.array([1, 0, 0, 0])
    l_ = np.array([0, 0, 0, 1])
    w = np.frombuffer(encode_beats(d, f, l_), "<u2")
    assert w.tolist() == [0x8000, 16383, 700, 5000 | 0x4000]
    with pytest.raises(ValueError, match="0..16383 mm"):
        encode_beats(np.array([20000]), np.array([1]), np.array([1]))
    dec = Decoder(P24, DP)
    with pytest.raises(ProtocolError, match="0x40"):
        dec.feed(bytes([0x01, 0x40]))


def test_serial_chip_pin_level_matches_golden():
    """Three frames in over the rx pin, results out of the tx pin: every pixel's part and
    person bit and every summary field against the golden chip (and the decoder's framing)."""
    tables = random_model(2, np.random.default_rng(4)).tables(*nominal_focal(P24), P24)
    cfg = ChipConfig(P24, DP, tables)
    frames = mover_frames(12, 24, 3, 5)
    want = run_chip(*beats_of(frames), cfg)
    dut = SerialChip(cfg, divisor=DIV)
    data = encode_frames(frames)
    n_out = len(frames) * (P24.pixels + 1 + summary_bytes(DP, P24))
    out = []

    async def host_tx(ctx):
        for b in data:
            await send_byte(ctx, dut.rx, b, DIV)

    async def host_rx(ctx):
        await recv_bytes(ctx, dut.tx, DIV, out, lambda: len(out) >= n_out)

    sim = Simulator(dut)
    sim.add_clock(1e-6)
    sim.add_testbench(host_tx)
    sim.add_testbench(host_rx)
    sim.run_until(1e-6 * (len(data) + n_out) * 10 * DIV * 1.3)
    assert len(out) == n_out and out.count(SUMMARY_SYNC) >= len(frames)
    got = Decoder(P24, DP).feed(bytes(out))
    assert len(got) == len(frames)
    for k, (g, c) in enumerate(zip(got, want)):
        assert np.array_equal(g.part, c.parts.part), f"frame {k} parts"
        assert np.array_equal(g.person.astype(bool), c.sel.mask), f"frame {k} person"
        s = g.summary
        assert (s["frame"], s["flags"], s["person_pixels"]) == (c.index, c.flags,
                                                                c.sel.person_pixels)
        assert s["sweeps"] == c.pcnn.sweeps and s["roi_pixels"] == c.parts.roi_pixels
        assert [s[f"kw_{n}"] for n in ("head", "torso")] == [int(c.sums.w[0]),
                                                             int(c.sums.w[2])]
    assert (got[1].part > 0).sum() > 20


def test_serial_link_over_a_pty():
    """The host driver's port handling (termios raw mode, 1 Mbaud, chunked writes, reads until
    every frame is back) against a board emulated on the other end of a pseudo-terminal."""
    import os
    import pty
    import threading

    from hw.layouts import chip_summary_layout
    from sim.board import SerialLink
    p = P24
    frames = mover_frames(12, 24, 3, 5)
    n_in = 2 * p.pixels
    layout = chip_summary_layout(DP, p)
    master, slave = pty.openpty()

    def board():
        buf, k = b"", 0
        while k < len(frames):
            buf += os.read(master, 4096)
            while len(buf) >= n_in and k < len(frames):
                words = np.frombuffer(buf[:n_in], "<u2")
                buf = buf[n_in:]
                px = ((words & 0x3FFF) % 15 + 1).astype(np.uint8) | np.uint8(0x10)
                summ = layout.const({"frame": k, "person_pixels": int(words[0] & 0x3FFF)})
                value = summ.as_value().value
                os.write(master, px.tobytes() + bytes([SUMMARY_SYNC])
                         + value.to_bytes(summary_bytes(DP, p), "little"))
                k += 1

    t = threading.Thread(target=board, daemon=True)
    t.start()
    link = SerialLink(os.ttyname(slave), params=p, dp=DP, timeout_s=10)
    got = link.run(frames)
    link.close()
    t.join(5)
    os.close(slave)
    os.close(master)
    assert [g.summary["frame"] for g in got] == [0, 1, 2]
    for g, f in zip(got, frames):
        assert np.array_equal(g.part, (f % 15 + 1).astype(np.uint8)) and g.person.all()
        assert g.summary["person_pixels"] == int(f.ravel()[0])
