"""Key-point sums (golden/keypoints.py), and the hardware's against them."""

import numpy as np
from scenes import mover_frames
from test_detect_hw import DP, P24
from test_parts_golden import random_model

from golden.features import nominal_focal
from golden.keypoints import part_sums, sum_bits
from golden.params import DEFAULT
from golden.pcnn import split_stream
from golden.tree import PART_NAMES
from sim.host import Host, beats_of, frame_mismatches


def test_part_sums_hand_case():
    part = np.array([[0, 1, 1], [3, 3, 0]])
    weight = np.array([[9, 2, 4], [1, 3, 7]])
    s = np.array([[5, 10, 20], [30, 40, 50]])
    k = part_sums(part, weight, s)
    assert k.w[0] == 6 and k.wu[0] == 2 * 1 + 4 * 2 and k.wv[0] == 0
    assert k.ws[0] == 2 * 10 + 4 * 20
    assert k.w[2] == 4 and k.wu[2] == 0 + 3 * 1 and k.wv[2] == 4 and k.ws[2] == 30 + 120
    assert k.w[1] == 0 and np.isnan(k.centroids()[1]).all()
    assert np.allclose(k.centroids()[0], [10 / 6, 0, 100 / 6])
    # widths: a full frame of weight 255, times 255
    wb, mb = sum_bits(DEFAULT)
    assert (1 << wb) > DEFAULT.pixels * 255 and (1 << mb) > DEFAULT.pixels * 255 * 255


def test_hardware_key_point_sums_match_and_can_fail():
    model = random_model(2, np.random.default_rng(5))
    tables = model.tables(*nominal_focal(P24), P24)
    frames = mover_frames(12, 24, 4, 3)
    host = Host("verilator", P24, top="parts", dp=DP, tables=tables, log=None)
    rep = host.run(frames, in_gap=0.2, out_stall=0.3, seed=2)
    assert rep.mismatches == 0
    assert sum(f.hw[f"kw_{n}"] for f in rep.frames for n in PART_NAMES) > 1000
    # the judge sees a single sum off by one
    f = rep.frames[2]
    ref, sel, prt = f.ref
    bad = dict(f.hw, ku_torso=f.hw["ku_torso"] + 1)
    cut = split_stream(*beats_of(frames), P24)[2]
    assert frame_mismatches(f.hw, cut, ref, sel, P24, prt, 2)["keypoints"] == 0
    assert frame_mismatches(bad, cut, ref, sel, P24, prt, 2)["keypoints"] == 1
