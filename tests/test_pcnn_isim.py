"""The host's Icarus backend (generated Verilog testbench, whole clip per call) against golden."""

import numpy as np
import pytest
from scenes import edge_frames, random_frames

from golden.params import DEFAULT
from hw.toolchain import have_icarus
from sim.host import Host

pytestmark = pytest.mark.skipif(not have_icarus(), reason="Icarus Verilog is not installed")


@pytest.mark.parametrize("stalls", [(0.0, 0.0), (0.3, 0.4)])
def test_icarus_host_is_bit_exact(stalls):
    p = DEFAULT.replace(width=20, height=9)
    frames = random_frames(np.random.default_rng(12), 6, p.height, p.width) + [
        edge_frames(p.height, p.width, p)[k] for k in ("spiral", "checkerboard", "one_valid")]
    rep = Host("icarus", p, log=None).run(frames, in_gap=stalls[0], out_stall=stalls[1], seed=3)
    assert len(rep.frames) == len(frames) and rep.mismatches == 0
    assert all((f.stalls > 0) == (stalls != (0.0, 0.0)) for f in rep.frames)


def test_icarus_host_counts_a_mismatch():
    p = DEFAULT.replace(width=20, height=9)
    host = Host("icarus", p, log=None)
    frames = random_frames(np.random.default_rng(2), 2, p.height, p.width)
    host.params = p.replace(tau=0)    # golden now disagrees with the built hardware
    assert host.run(frames).mismatches > 0


def test_icarus_waves(tmp_path):
    p = DEFAULT.replace(width=20, height=9)
    vcd = tmp_path / "w.vcd"
    Host("icarus", p, log=None).run(random_frames(np.random.default_rng(1), 1, 9, 20), waves=vcd)
    assert vcd.stat().st_size > 1000
