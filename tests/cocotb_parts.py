"""cocotb bench for the body-part top's generated Verilog (run by ``test_pcnn_cocotb.py``).

The PCNN bench's driver and monitor; the model is ``golden.select.detect_stream`` followed by
``golden.tree.classify``; the checker compares every pixel (firing time, segment, person bit,
stimulus, part, weight) and every summary field (the part stage's scale and cycle count
included). Geometry, detection constants and the tree (a model file, its bins scaled for the
nominal focal lengths) come from the environment (PCNN_WIDTH, PCNN_HEIGHT, DETECT_PARAMS,
PARTS_MODEL), as the Verilog was built.
"""

import json
import os

import cocotb
import numpy as np
from cocotb_pcnn import reset, stream
from scenes import mover_frames, random_frames

from golden.features import nominal_focal
from golden.params import DEFAULT, DETECT_DEFAULT
from golden.select import detect_stream, gate
from golden.tree import Model, classify
from hw.layouts import parts_out_layout, parts_top_summary_layout
from hw.vsim import unpack, words_of
from sim.host import beats_of, frame_mismatches, split_results

PARAMS = DEFAULT.replace(width=int(os.environ.get("PCNN_WIDTH", DEFAULT.width)),
                         height=int(os.environ.get("PCNN_HEIGHT", DEFAULT.height)))
DP = DETECT_DEFAULT.replace(**json.loads(os.environ.get("DETECT_PARAMS", "{}")))
TABLES = Model.load(os.environ.get("PARTS_MODEL")).tables(*nominal_focal(PARAMS), PARAMS)


def check(pixels, summaries, d, f, l):
    p, dp = PARAMS, DP
    out = unpack(parts_out_layout(p), np.array(pixels, dtype=np.uint64))
    lay = parts_top_summary_layout(dp, p)
    hw = split_results(out, unpack(lay, words_of(lay, summaries)), p)
    frames, refs, sels = detect_stream(d, f, l, p, dp)
    assert len(hw) == len(frames), "frame count"
    labelled = 0
    for k, (h, fr, r, s) in enumerate(zip(hw, frames, refs, sels)):
        g = classify(gate(fr.depth, dp), s.mask, TABLES, p)
        mm = frame_mismatches(h, fr, r, s, p, g, TABLES.n_layers)
        assert not any(mm.values()), f"frame {k}: {mm}"
        labelled += g.roi_pixels
    return labelled


@cocotb.test(timeout_time=400, timeout_unit="ms")
@cocotb.parametrize(in_gap=[0.0, 0.3], out_stall=[0.0, 0.5])
async def frames_match_golden(dut, in_gap, out_stall):
    """A mover that stops, then random frames, back to back, under gaps and backpressure."""
    await reset(dut)
    p = PARAMS
    seed = int(in_gap * 10) * 7 + int(out_stall * 10)
    frames = mover_frames(p.height, p.width, 5, seed, still_from=3)
    frames += random_frames(np.random.default_rng(seed), 1, p.height, p.width)
    d, first, last = beats_of(frames)
    mon = await stream(dut, d, first, last, len(frames), in_gap, out_stall, seed)
    assert check(mon.pixels, mon.summaries, d, first, last) > 50, "the person must be labelled"
