"""Structured test frames: the edge cases every stage is crossed with."""

import numpy as np
import pytest

from golden.params import DEFAULT
from sim.dataset import default_mocap_dir

__all__ = ["needs_mocap", "depth_of_stimulus", "spiral_path", "spiral_frame", "edge_frames",
           "random_frames", "mover_frames", "framed_beats", "bad_framing_beats"]

#: Tests that render the paper preset or read BVH clips need the CMU mocap folder
#: (``../shared/mocap`` beside the clone, or ``$PCNNPOSE_MOCAP``); elsewhere they skip, saying why.
needs_mocap = pytest.mark.skipif(
    not default_mocap_dir().is_dir(),
    reason=f"mocap folder {default_mocap_dir()} not found (set PCNNPOSE_MOCAP)")


def depth_of_stimulus(s, params=DEFAULT):
    """A depth (mm) whose stimulus is ``s`` (1..255), the middle of its bucket."""
    s = np.asarray(s, dtype=np.int64)
    return (params.near_mm + (255 - s) * (1 << params.shift) + (1 << params.shift) // 2).astype(
        np.uint16)


def spiral_path(h, w):
    """A square spiral corridor one pixel wide with one-pixel walls, from the top-left corner
    inwards. Returns the path as a list of (y, x)."""
    on = np.zeros((h, w), dtype=bool)
    y, x, dy, dx = 0, 0, 0, 1
    on[0, 0] = True
    path = [(0, 0)]
    turns = 0
    while turns < 2:
        y1, x1, y2, x2 = y + dy, x + dx, y + 2 * dy, x + 2 * dx
        ok1 = 0 <= y1 < h and 0 <= x1 < w and not on[y1, x1]
        ok2 = not (0 <= y2 < h and 0 <= x2 < w) or not on[y2, x2]
        if ok1 and ok2:
            y, x = y1, x1
            on[y, x] = True
            path.append((y, x))
            turns = 0
        else:
            dy, dx = dx, -dy
            turns += 1
    return path


def spiral_frame(h, w, params=DEFAULT, wall=0):
    """A spiral whose inner end is nearer: it fires first and captures the whole corridor
    through linking, one neighbour after another, so both firing times and labels have to travel
    the full length of the spiral (many sweeps)."""
    path = spiral_path(h, w)
    th = params.theta0 - 5 * params.delta
    seed_s, path_s = th, th - 2
    d = np.full((h, w), wall, dtype=np.uint16)
    for yx in path:
        d[yx] = depth_of_stimulus(path_s, params)
    d[path[-1]] = depth_of_stimulus(seed_s, params)
    return d


def edge_frames(h, w, params=DEFAULT):
    """``{name: depth}``: the structured cases."""
    yy, xx = np.mgrid[0:h, 0:w]
    one = np.zeros((h, w), dtype=np.uint16)
    one[h // 2, w // 3] = 1500
    checker = np.where((yy + xx) % 2 == 0, 1200, 3400).astype(np.uint16)
    fine_checker = np.where((yy + xx) % 2 == 0, 2000, 2000 + 3 * (1 << params.shift)).astype(
        np.uint16)
    ramp = (900 + 45 * yy + 7 * xx).astype(np.uint16)
    steps = np.where(xx < w // 2, 1000, 65535).astype(np.uint16)
    return {
        "all_invalid": np.zeros((h, w), dtype=np.uint16),
        "flat": np.full((h, w), 2500, dtype=np.uint16),
        "one_valid": one,
        "checkerboard": checker,
        "checkerboard_similar": fine_checker,
        "floor_ramp": ramp,
        "extreme_depths": steps,
        "spiral": spiral_frame(h, w, params),
    }


def random_frames(rng, n, h, w, invalid=0.08):
    """Random scenes: tilted planes (so that linking has gradients to capture along), one
    behind the other, with noise and holes."""
    out = []
    yy, xx = np.mgrid[0:h, 0:w]
    for _ in range(n):
        d = np.full((h, w), int(rng.integers(2500, 5000)), dtype=np.int64)
        for _ in range(int(rng.integers(1, 5))):
            y0, x0 = rng.integers(0, h), rng.integers(0, w)
            ys = slice(y0, y0 + rng.integers(1, h))
            xs = slice(x0, x0 + rng.integers(1, w))
            gy, gx = rng.integers(-60, 61, size=2)
            d[ys, xs] = (rng.integers(600, 4500) + gy * (yy[ys, xs] - y0)
                         + gx * (xx[ys, xs] - x0))
        d += rng.integers(0, 90, size=(h, w))
        d = np.clip(d, 1, 65535)
        d[rng.random((h, w)) < invalid] = 0
        out.append(d.astype(np.uint16))
    return out


def mover_frames(h, w, n, seed, *, step=2, floor_rows=3, holes=0.03, still_from=None,
                 block_mm=1500, arm=0):
    """A near block moving right in front of a noisy wall, over a sloping "floor" band at the
    bottom, with invalid pixels sprinkled in: every detection case in a few frames (arrivals,
    uncovered wall, flicker of validity, floor contact). The block stops moving from frame
    ``still_from`` on (a person who stands still). ``arm``: the block's top two rows reach that
    many pixels to the right (an arm held out: many bounding-box pixels after the last one of
    the block)."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        d = np.full((h, w), 3000, np.int64) + rng.integers(-20, 20, (h, w))
        d[h - floor_rows:, :] = 2000 + 40 * np.arange(floor_rows)[:, None]
        kk = k if still_from is None else min(k, still_from)
        x0 = 2 + step * kk
        d[2:h - floor_rows + 1, x0:x0 + 5] = block_mm + rng.integers(-10, 10,
                                                                     (h - floor_rows - 1, 5))
        if arm:
            d[2:4, x0:x0 + arm] = block_mm + rng.integers(-10, 10, (2, min(arm, w - x0)))
        d[rng.random((h, w)) < holes] = 0
        out.append(d.astype(np.uint16))
    return out


def short_mover_frames(h, w, n, seed, *, start=3, depth_mm=2200):
    """:func:`mover_frames` (its block: the person) and a short block three rows high at
    ``depth_mm`` near the right edge, just above the floor band, that starts moving right one
    pixel a frame at frame ``start`` (a ball, a robot vacuum)."""
    out = []
    rng = np.random.default_rng([seed, 1])
    for k, d in enumerate(mover_frames(h, w, n, seed)):
        d = d.astype(np.int64)
        x0 = w - 8 + max(0, k - start)
        d[h - 6:h - 3, x0:x0 + 3] = depth_mm + rng.integers(-10, 10, (3, 3))
        out.append(d.astype(np.uint16))
    return out


def framed_beats(pieces):
    """Beats ``(depth, first, last)`` from pieces, in order: ``(frame, count, last_at)`` sends the
    first ``count`` pixels of ``frame`` with ``first`` on pixel 0 and ``last`` on pixel
    ``last_at`` (None: nowhere); ``(value, count)`` sends ``count`` junk beats of depth
    ``value`` without markers."""
    beats = []
    for piece in pieces:
        if len(piece) == 2:
            value, count = piece
            beats += [(value, False, False)] * count
            continue
        frame, count, last_at = piece
        flat = frame.ravel()
        beats += [(flat[k], k == 0, k == last_at) for k in range(count)]
    return tuple(np.array(x) for x in zip(*beats))


def bad_framing_beats(good, n):
    """The framing-error sequence every bench runs: junk before ``first``, a whole frame, ``last``
    too early, ``last`` missing, junk, a ``first`` inside a frame, a whole frame (``good``: four
    frames of ``n`` pixels)."""
    return framed_beats([(700, 2), (good[0], n, n - 1), (good[1], 5, 4), (good[2], n, None),
                         (900, 3), (good[3], 3, None), (good[0], n, n - 1)])
