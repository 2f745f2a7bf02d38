"""The host side of the board's serial protocol (``hw/board.py``): frames to bytes, bytes to
results, and a driver for a real serial port.

Example (a ULX3S-85F with the bitstream of ``pcnnpose bitstream`` loaded)::

    from sim.board import SerialLink
    link = SerialLink("/dev/ttyUSB0")           # 1 Mbaud, 8N1, raw
    results = link.run(clip.depth[:10])         # per frame: part, person (H, W) and summary
"""

import numpy as np

from golden.params import DEFAULT, DETECT_DEFAULT

__all__ = ["encode_beats", "encode_frames", "Decoder", "ProtocolError", "SerialLink",
           "WireFrame"]


class ProtocolError(ValueError):
    """Bytes from the board that break the protocol."""


def encode_beats(depth, first, last):
    """Beats (1-D arrays) -> the bytes the board takes. Depths above 16383 mm do not fit the
    wire word: a clear error, never a silent clamp."""
    from hw.board import DEPTH_MAX
    depth = np.asarray(depth, dtype=np.int64)
    if depth.size and (depth.min() < 0 or depth.max() > DEPTH_MAX):
        raise ValueError(f"depth must be 0..{DEPTH_MAX} mm on the serial link, got "
                         f"{depth.min()}..{depth.max()}")
    word = (depth | (np.asarray(last, dtype=np.int64) << 14)
            | (np.asarray(first, dtype=np.int64) << 15)).astype("<u2")
    return word.tobytes()


def encode_frames(frames):
    from .host import beats_of
    return encode_beats(*beats_of(frames))


class WireFrame:
    """One frame as the board sends it: ``part``, ``person`` (H, W) and the summary fields."""

    def __init__(self, part, person, summary):
        self.part, self.person, self.summary = part, person, summary


class Decoder:
    """Incremental decoder of the board's output: ``feed(data)`` returns the frames completed
    by ``data`` (pixels and summary both in)."""

    def __init__(self, params=DEFAULT, dp=DETECT_DEFAULT):
        from hw.board import summary_bytes
        from hw.layouts import chip_summary_layout
        self.params = params
        self.layout = chip_summary_layout(dp, params)
        self.n_sum = summary_bytes(dp, params)
        self._pixels = bytearray()
        self._sums = []
        self._cur = None        # summary bytes being collected
        self._done = 0

    def feed(self, data):
        from hw.board import SUMMARY_SYNC
        from hw.vsim import unpack, words_of
        for b in bytes(data):
            if self._cur is not None:
                self._cur.append(b)
                if len(self._cur) == self.n_sum:
                    value = int.from_bytes(bytes(self._cur), "little")
                    fields = unpack(self.layout, words_of(self.layout, [value]))
                    self._sums.append({k: int(v[0]) for k, v in fields.items()})
                    self._cur = None
            elif b == SUMMARY_SYNC:
                self._cur = bytearray()
            elif b < 0x20:
                self._pixels.append(b)
            else:
                raise ProtocolError(f"byte 0x{b:02x} is neither a pixel (< 0x20) nor the "
                                    f"summary sync 0x{SUMMARY_SYNC:02x}")
        p = self.params
        out = []
        while (len(self._sums) > self._done
               and len(self._pixels) >= (self._done + 1) * p.pixels):
            k = self._done
            px = np.frombuffer(bytes(self._pixels[k * p.pixels:(k + 1) * p.pixels]),
                               dtype=np.uint8).reshape(p.height, p.width)
            out.append(WireFrame(px & 0xF, px >> 4, self._sums[k]))
            self._done += 1
        return out


class SerialLink:
    """A board on a serial port (Linux/macOS termios, no extra package): ``run(frames)`` sends
    the frames and returns their :class:`WireFrame` results."""

    def __init__(self, port, baud=None, params=DEFAULT, dp=DETECT_DEFAULT, timeout_s=30.0):
        import os
        import termios

        from hw.board import BAUD
        baud = BAUD if baud is None else baud
        rate = getattr(termios, f"B{baud}", None)
        if rate is None:
            raise ValueError(f"this system's termios has no {baud} baud")
        self.fd = os.open(port, os.O_RDWR | os.O_NOCTTY)
        attrs = termios.tcgetattr(self.fd)
        attrs[0] = 0                                         # iflag: raw
        attrs[1] = 0                                         # oflag
        attrs[2] = termios.CS8 | termios.CREAD | termios.CLOCAL
        attrs[3] = 0                                         # lflag
        attrs[4] = attrs[5] = rate
        attrs[6][termios.VMIN] = 0
        attrs[6][termios.VTIME] = 1
        termios.tcsetattr(self.fd, termios.TCSANOW, attrs)
        self.decoder = Decoder(params, dp)
        self.timeout_s = timeout_s

    def run(self, frames):
        import os
        import time
        data = encode_frames(frames)
        got = []
        pos = 0
        last = time.time()
        while len(got) < len(frames):
            if pos < len(data):
                pos += os.write(self.fd, data[pos:pos + 4096])
            chunk = os.read(self.fd, 65536)
            if chunk:
                got += self.decoder.feed(chunk)
                last = time.time()
            elif time.time() - last > self.timeout_s:
                raise TimeoutError(f"{len(got)} of {len(frames)} frames came back")
        return got

    def close(self):
        import os
        os.close(self.fd)
