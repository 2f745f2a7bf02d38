"""Key-point sums (DESIGN.md 3.5; issue 6): per body part, over its labelled pixels, the sums
of the weight ``w``, ``w * u``, ``w * v`` and ``w * s`` (u = column, v = row, s = the stimulus,
the depth as nearness in 32 mm steps), exactly as the hardware (``hw/keypoints.py``)
accumulates them while the part labels stream out. The centroid is ``(sum wu / sum w,
sum wv / sum w)`` and its nearness ``sum ws / sum w``; the host turns them into metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .params import DEFAULT, PcnnParams
from .tree import N_PARTS, WEIGHT_BITS

__all__ = ["KeySums", "part_sums", "sum_bits"]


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
