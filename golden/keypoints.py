"""Key-point sums (DESIGN.md 3.5; issue 6): per body part, over its labelled pixels, the sums
of the weight ``w``, ``w * u``, ``w * v`` and ``w * s`` (u = column, v = row, s = the stimulus,
the depth as nearness in 32 mm steps), exactly as the hardware (``hw/keypoints.py``)
accumulates them while the part labels stream out. The centroid is ``(sum wu / sum w,
sum wv / sum w)`` and its nearness ``sum ws / sum w``; :func:`key_points` turns them into
3D camera coordinates in metres (x right, y down, z forward, as ``sim.camera``), with the
correction for the centroid lying on the body's visible surface (docs/keypoints.md 2).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .params import DEFAULT, PcnnParams
from .tree import N_PARTS, WEIGHT_BITS

__all__ = ["KeySums", "part_sums", "sum_bits", "nearness_mm", "key_points", "SURFACE_OFFSET_MM",
           "MIN_WEIGHT"]


def sum_bits(params: PcnnParams = DEFAULT):
    """``(weight, moment)`` widths: a whole frame of weight 255, times a coordinate or a
    stimulus below 256."""
    w = (params.pixels * ((1 << WEIGHT_BITS) - 1)).bit_length()
    return w, w + 8


@dataclass
class KeySums:
    """Per part (index 0 = part 1 .. 14 = part 15), int64 arrays."""

    w: np.ndarray
    wu: np.ndarray
    wv: np.ndarray
    ws: np.ndarray

    def centroids(self):
        """``(N_PARTS, 3)`` float: u, v (pixels) and nearness per part; NaN where ``w == 0``."""
        w = self.w.astype(np.float64)
        with np.errstate(invalid="ignore", divide="ignore"):
            out = np.stack([self.wu / w, self.wv / w, self.ws / w], axis=1)
        out[self.w == 0] = np.nan
        return out


def part_sums(part, weight, s):
    """The sums of one frame from its part map (0 = not labelled), weight map and stimulus."""
    part = np.asarray(part, dtype=np.int64)
    w = np.asarray(weight, dtype=np.int64)
    s = np.asarray(s, dtype=np.int64)
    v, u = np.indices(part.shape)
    on = part > 0
    idx = part[on] - 1
    ww = w[on]
    return KeySums(np.bincount(idx, ww, N_PARTS).astype(np.int64),
                   np.bincount(idx, ww * u[on], N_PARTS).astype(np.int64),
                   np.bincount(idx, ww * v[on], N_PARTS).astype(np.int64),
                   np.bincount(idx, ww * s[on], N_PARTS).astype(np.int64))


#: Joint depth behind the part's visible surface, mm, per part in PART_NAMES order: the median
#: over the training split's frames (paper preset, subjects S00-S07) of (true joint z - z of the
#: centroid of the part's true pixels), measured with ``sim.pose_eval.surface_offsets``
#: (docs/keypoints.md 2). A limb's axis lies about pi/4 of its radius behind the mean of its
#: visible half-cylinder; the head and torso are the deepest.
SURFACE_OFFSET_MM = (25, 44, 79, 11, 11, 7, 7, 1, 6, 40, 38, 12, 17, 43, 42)

#: A part whose weight sum is below this (about one pixel of full weight) has no key point.
MIN_WEIGHT = 255


def nearness_mm(n, params: PcnnParams = DEFAULT):
    """Depth in mm of a (mean) stimulus ``n``: the centre of its ``2**shift`` mm step
    (``golden.pcnn.stimulus`` inverted; 1 = at or beyond the far end)."""
    return params.near_mm + (255.5 - np.asarray(n, dtype=np.float64)) * (1 << params.shift)


def key_points(sums: KeySums, fx, fy, cx, cy, params: PcnnParams = DEFAULT,
               offsets_mm=None, min_weight=MIN_WEIGHT):
    """``(N_PARTS, 3)`` camera coordinates in metres of each part's key point; NaN rows where
    the part's weight sum is below ``min_weight``.

    The centroid (u, v, depth) is a point on the body's surface; the joint lies behind it, so
    the point is moved along its viewing ray by the part's offset (``SURFACE_OFFSET_MM``
    unless ``offsets_mm`` is given; zeros for no correction)."""
    c = sums.centroids()
    off = np.asarray(SURFACE_OFFSET_MM if offsets_mm is None else offsets_mm, np.float64)
    z = (nearness_mm(c[:, 2], params) + off) / 1000.0
    out = np.stack([(c[:, 0] - cx) / fx * z, (c[:, 1] - cy) / fy * z, z], axis=1)
    out[sums.w < min_weight] = np.nan
    return out
