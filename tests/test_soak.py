"""The soak run: a long stream through the whole chip with stalls, malformed frames and resets
in the middle of frames (``sim/soak.py``, ``pcnnpose soak``)."""

import numpy as np

from golden.params import DEFAULT
from sim import soak
from sim.cli import main

P32 = DEFAULT.replace(width=32, height=24)


def test_soak_small_frames():
    """300 frames of 32x24, three chunks: bit-exact between resets, every kind of malformed
    frame and several resets in the stream, no hang, memory flat across chunks."""
    r = soak.run_soak(300, params=P32, chunk=100, resets=0.05, bad=0.12, seed=1, log=None)
    assert r["passed"] and r["mismatches"] == 0, r["failures"]
    assert r["resets"] >= 5 and all(v > 0 for v in r["injected"].values())
    assert r["flags_seen"] >= 10 and r["frames_checked"] >= 250
    assert r["max_lost_at_reset"] <= soak.MAX_LOST and r["memory_stable"]
    assert len(r["chunks"]) == 3


def test_soak_stream_injects_what_it_says():
    rng = np.random.default_rng(0)
    frames = [np.full((24, 32), 1000 + k, np.uint16) for k in range(3)]
    d, f, l, resets, inj = soak.soak_stream(frames, 200, rng, P32, bad=0.5, resets=0.2)
    assert sum(inj.values()) > 60 and len(resets) > 20
    assert all(not f[b - 1:b + 1].all() for b in resets)     # inside frames, never on a marker
    assert f.sum() == 200 and l.sum() == 200 - inj["long"] - inj["first_inside"]


def test_soak_catches_a_wrong_golden(monkeypatch):
    """The soak can fail: a golden whose frame counter is off by one is a chip mismatch in
    every compared frame, reported with the frame."""
    real = soak.run_chip

    def off_by_one(*a, **kw):
        out = real(*a, **kw)
        for c in out:
            c.index += 1
        return out

    monkeypatch.setattr(soak, "run_chip", off_by_one)
    r = soak.run_soak(30, params=P32, chunk=30, resets=0.0, bad=0.0, seed=2, log=None)
    assert not r["passed"] and r["mismatches_by_stage"]["chip"] == r["frames_checked"] == 30
    assert r["failures"][0]["fields"] == {"frame": 1}


def test_soak_cli(tmp_path, capsys):
    out = tmp_path / "soak.json"
    rc = main(["soak", "--frames", "40", "--chunk", "20", "--width", "32", "--height", "24",
               "--json", str(out)])
    assert rc == 0 and "RESULT: passed" in capsys.readouterr().out
    assert main(["soak", "--bad", "1.5", "--width", "32", "--height", "24"]) == 2
