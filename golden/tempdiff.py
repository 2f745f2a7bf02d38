"""Golden model of the temporal difference (DESIGN.md 3.1, paper eq. 1). The specification.

``E(t)`` marks the pixels whose truncated depth changed between two frames where frame t shows a
smooth surface; ``near`` says at which of them the nearer surface (the mover, by the paper's
rule) is in frame t, ``gone`` at which it was in frame t-1. The exact definitions are in
:class:`golden.params.DetectParams`.
"""

import numpy as np

from .params import DETECT_DEFAULT

__all__ = ["quantise", "flat", "TempDiff", "tempdiff"]


def quantise(depth, dp=DETECT_DEFAULT):
    """``Q(d)``: ``d >> q`` saturated below ``qmax``; invalid (0) reads as ``qmax``."""
    d = np.asarray(depth).astype(np.int32)
    return np.where(d == 0, dp.qmax, np.minimum(d >> dp.q, dp.qmax - 1)).astype(np.int32)


def flat(qd, dp=DETECT_DEFAULT):
    """Pixels whose 3x3 window lies inside the frame and spans at most ``dp.flat`` in Q."""
    h, w = qd.shape
    out = np.zeros((h, w), dtype=bool)
    if h < 3 or w < 3:
        return out
    win = np.stack([qd[dy:dy + h - 2, dx:dx + w - 2] for dy in range(3) for dx in range(3)])
    out[1:-1, 1:-1] = (win.max(axis=0) - win.min(axis=0)) <= dp.flat
    return out


class TempDiff:
    """The temporal difference of one frame against the previous one."""

    __slots__ = ("e", "near", "qd")

    def __init__(self, e, near, qd):
        self.e = e          # E(t), bool (H, W)
        self.near = near    # E(t) and frame t nearer, bool (H, W)
        self.qd = qd        # Q(D(t)), what the hardware keeps for the next frame

    @property
    def gone(self):
        return self.e & ~self.near

    @property
    def n_near(self):
        return int(self.near.sum())

    @property
    def n_far(self):
        return int(self.e.sum()) - self.n_near

    @property
    def foreground_is_current(self):
        """The paper's foreground-frame decision: D(t) when it is nearer on at least half of E."""
        return self.n_near >= self.n_far


def tempdiff(depth, prev_depth, dp=DETECT_DEFAULT):
    """E(t) of ``depth`` against ``prev_depth`` (None: no previous frame, E is empty). Both are
    the frames after the floor gate."""
    qd = quantise(depth, dp)
    if prev_depth is None:
        z = np.zeros(qd.shape, dtype=bool)
        return TempDiff(z, z.copy(), qd)
    qp = quantise(prev_depth, dp)
    if qp.shape != qd.shape:
        raise ValueError(f"tempdiff: frames differ in shape, {qd.shape} vs {qp.shape}")
    e = np.abs(qd - qp) > dp.thr
    if dp.flat:
        e &= flat(qd, dp)
        if dp.flat_prev:
            e &= flat(qp, dp) | (qp != dp.qmax)
    if not dp.invalid_far:
        e &= (qd != dp.qmax) & (qp != dp.qmax)
    return TempDiff(e, e & (qd < qp), qd)
