"""cocotb bench for the detection top's generated Verilog (run by ``test_pcnn_cocotb.py``).

The PCNN bench's driver and monitor; the model is ``golden.select.detect_stream``; the checker
compares every pixel (firing time, segment, person bit) and every summary field. Geometry and the
detection constants come from the environment (PCNN_WIDTH, PCNN_HEIGHT, DETECT_PARAMS), as the
Verilog was built.
"""

import json
import os

import cocotb
import numpy as np
from cocotb_pcnn import reset, stream
from scenes import bad_framing_beats, mover_frames, random_frames

from golden.params import DEFAULT, DETECT_DEFAULT
from golden.select import detect_stream
from hw.layouts import detect_out_layout, detect_summary_layout
from hw.vsim import unpack, words_of
from sim.host import beats_of, frame_mismatches, split_results

PARAMS = DEFAULT.replace(width=int(os.environ.get("PCNN_WIDTH", DEFAULT.width)),
                         height=int(os.environ.get("PCNN_HEIGHT", DEFAULT.height)))
DP = DETECT_DEFAULT.replace(**json.loads(os.environ.get("DETECT_PARAMS", "{}")))


def check(pixels, summaries, want):
    """Checker: the result stream cut into frames (markers and pixel count checked), then every
    pixel and summary field against the model (``sim.host.frame_mismatches``)."""
    p, dp = PARAMS, DP
    out = unpack(detect_out_layout(p), np.array(pixels, dtype=np.uint64))
    lay = detect_summary_layout(dp)
    hw = split_results(out, unpack(lay, words_of(lay, summaries)), p)
    frames, refs, sels = want
    assert len(hw) == len(frames), "frame count"
    for k, (h, f, r, s) in enumerate(zip(hw, frames, refs, sels)):
        mm = frame_mismatches(h, f, r, s, p)
        assert not any(mm.values()), f"frame {k}: {mm}"


async def _run(dut, d, f, l, gap, stall, seed):
    want = detect_stream(d, f, l, PARAMS, DP)
    mon = await stream(dut, d, f, l, len(want[0]), gap, stall, seed)
    check(mon.pixels, mon.summaries, want)
    return want


@cocotb.test(timeout_time=400, timeout_unit="ms")
@cocotb.parametrize(in_gap=[0.0, 0.3], out_stall=[0.0, 0.5])
async def frames_match_golden(dut, in_gap, out_stall):
    """A mover that stops, then random frames, back to back, under gaps and backpressure."""
    await reset(dut)
    p = PARAMS
    seed = int(in_gap * 10) * 7 + int(out_stall * 10)
    frames = mover_frames(p.height, p.width, 6, seed, still_from=3)
    frames += random_frames(np.random.default_rng(seed), 2, p.height, p.width)
    want = await _run(dut, *beats_of(frames), in_gap, out_stall, seed)
    assert any(s.person_pixels for s in want[2]), "the scene must have a person to find"


@cocotb.test(timeout_time=400, timeout_unit="ms")
async def bad_framing_is_followed(dut):
    """Junk before `first`, `last` too early, `last` missing, a `first` inside a frame."""
    await reset(dut)
    p = PARAMS
    good = mover_frames(p.height, p.width, 4, 9)
    d, f, l = bad_framing_beats(good, p.pixels)
    await _run(dut, d, f, l, 0.2, 0.3, 3)


FRAMES = os.environ.get("DETECT_FRAMES")


@cocotb.test(skip=FRAMES is None, timeout_time=100, timeout_unit="ms")
async def clips_match_golden(dut):
    """Rendered frames (DETECT_FRAMES: an .npz with ``depth (T, H, W)``), back to back, with
    gaps and backpressure."""
    assert FRAMES, "DETECT_FRAMES is not set"
    await reset(dut)
    depth = np.load(FRAMES)["depth"]
    want = await _run(dut, *beats_of(depth), 0.1, 0.2, 5)
    assert sum(s.person_pixels > 0 for s in want[2]) >= len(want[2]) // 2
