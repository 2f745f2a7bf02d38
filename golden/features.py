"""Feature bins of the body-part tree (DESIGN.md 3.4, paper section III, eq. 5): the bit-exact
model of the hardware's ``hw/parts.py``.

The person's pixels carry their *nearness*, the PCNN stimulus ``S`` (``golden.pcnn.stimulus``:
255 - (depth - near) / 32 mm, at least 1 for a valid pixel); every other pixel, and everything
outside the frame, has nearness 0, i.e. it is the constant far depth. A summed-area table of that
map gives the sum over any box in 4 reads; a *bin* is a box placed relative to the pixel x.

Bins are defined in millimetres on the body (``Bin``: centre offset and half size) and turned into
pixels once per frame from the person's mean nearness (the *scale bucket* ``k``, 128 mm wide):
``offset_px = round(mm * f / Z_k)``. So a bin covers the same piece of body at 2 m and at 4 m (the
paper's scale invariance). Thresholds are depth differences in nearness units (32 mm); depth
differences on a body do not change with distance, so they need no scaling, and the comparisons
multiply them by the bin's pixel area (its scaled "threshold") instead of dividing the sum.

A layer turns two bins into a 2-bit node index ``h`` (eq. 5):

* ``sil`` (two-level per bin, the silhouette): bit = "the bin's mean depth is behind x by more
  than t", i.e. ``N < (n(x) - t) * A``; ``h = 2 * bit1 + bit2``.
* ``depth`` (four-level of one depth difference): the two bins have the same size, and
  ``h = #{j : N1 - N2 > T_j * A}`` for three increasing thresholds (bin 2 nearer than bin 1
  by more than T_j).

Integer arithmetic throughout; no divider except the per-frame mean (``scale_bucket``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .params import DEFAULT, PcnnParams

__all__ = ["Bin", "Layer", "SCALES", "Z_MIN_MM", "OFFSET_MAX", "nearness", "sat", "scale_bucket",
           "bucket_depth_mm", "bin_geometry", "box_sums", "layer_index", "CANDIDATES",
           "NOMINAL_FOV_DEG", "nominal_focal"]

#: Scale buckets: ``k = min(mean nearness >> 2, SCALES - 1)``.
SCALES = 64
#: Bins are not scaled beyond this nearness (a person nearer than 1 m is outside the use case).
Z_MIN_MM = 1000
#: Pixel offsets are clipped to this magnitude (the hardware's 9-bit signed offsets).
OFFSET_MAX = 255


@dataclass(frozen=True)
class Bin:
    """A box relative to the pixel: centre ``(cx, cy)`` and half size ``(hx, hy)`` in mm on the
    body, ``y`` pointing down the image. ``name`` is for people."""

    cx: int
    cy: int
    hx: int
    hy: int
    name: str = ""

    def to_dict(self):
        return {"cx": self.cx, "cy": self.cy, "hx": self.hx, "hy": self.hy, "name": self.name}

    @classmethod
    def from_dict(cls, d):
        return cls(int(d["cx"]), int(d["cy"]), int(d["hx"]), int(d["hy"]), str(d.get("name", "")))

    @property
    def size(self):
        return (self.hx, self.hy)


@dataclass(frozen=True)
class Layer:
    """One tree layer: ``kind`` ``sil`` (thresholds ``(t1, t2)``, one per bin) or ``depth``
    (thresholds ``(T1, T2, T3)`` increasing, bins of equal size)."""

    kind: str
    bins: tuple
    thresholds: tuple

    def __post_init__(self):
        if self.kind not in ("sil", "depth"):
            raise ValueError(f"layer kind must be 'sil' or 'depth', not {self.kind!r}")
        if len(self.bins) != 2:
            raise ValueError("a layer has two bins")
        if self.kind == "sil" and len(self.thresholds) != 2:
            raise ValueError("a 'sil' layer has two thresholds")
        if self.kind == "depth":
            t = self.thresholds
            if len(t) != 3 or not t[0] < t[1] < t[2]:
                raise ValueError(f"a 'depth' layer has three increasing thresholds, not {t}")
            if self.bins[0].size != self.bins[1].size:
                raise ValueError("a 'depth' layer's bins must have the same size")
        for t in self.thresholds:
            if not isinstance(t, int) or not -255 <= t <= 255:
                raise ValueError(f"thresholds are integers in -255..255, not {t!r}")

    def to_dict(self):
        return {"kind": self.kind, "bins": [b.to_dict() for b in self.bins],
                "thresholds": list(self.thresholds)}

    @classmethod
    def from_dict(cls, d):
        return cls(str(d["kind"]), tuple(Bin.from_dict(b) for b in d["bins"]),
                   tuple(int(t) for t in d["thresholds"]))


def nearness(depth, mask, params: PcnnParams = DEFAULT):
    """The map the table is built from: ``S`` on the ROI, 0 elsewhere (int32)."""
    from .pcnn import stimulus
    s = stimulus(np.asarray(depth), params).astype(np.int32)
    return np.where(np.asarray(mask, dtype=bool), s, 0)


def sat(n):
    """Summed-area table with a zero row and column in front: ``I[y+1, x+1]`` = sum of
    ``n[:y+1, :x+1]`` (int64)."""
    n = np.asarray(n, dtype=np.int64)
    out = np.zeros((n.shape[0] + 1, n.shape[1] + 1), dtype=np.int64)
    out[1:, 1:] = n.cumsum(0).cumsum(1)
    return out


def scale_bucket(n):
    """The frame's scale bucket from its nearness map, or None when the ROI is empty:
    ``min((sum // count) >> 2, SCALES - 1)`` over the pixels with ``n > 0``."""
    n = np.asarray(n)
    count = int((n > 0).sum())
    if count == 0:
        return None
    return min((int(n.sum()) // count) >> 2, SCALES - 1)


def bucket_depth_mm(k, params: PcnnParams = DEFAULT):
    """The depth a bucket's bins are scaled for: the centre of its nearness range, in mm, at
    least ``Z_MIN_MM``."""
    mid2 = 2 * (255 - 4 * k) - 3          # twice the nearness at the bucket's centre: 4k + 1.5
    return max(Z_MIN_MM, params.near_mm + (mid2 << params.shift) // 2)


def _round_div(a, b):
    """round(a / b) for integers, halves away from zero."""
    q = (2 * abs(a) + b) // (2 * b)
    return q if a >= 0 else -q


def bin_geometry(b: Bin, k, fx, fy, params: PcnnParams = DEFAULT):
    """``(x0, x1, y0, y1, area)``: the bin's box in pixels relative to x (inclusive bounds) at
    scale bucket ``k`` for focal lengths ``fx, fy`` (pixels), and its nominal area (the part
    outside the frame counts: it is far)."""
    z = bucket_depth_mm(k, params)
    fxm, fym = round(fx * 1024), round(fy * 1024)   # focal lengths in 1/1024 px: integer maths
    ox = _round_div(b.cx * fxm, z * 1024)
    oy = _round_div(b.cy * fym, z * 1024)
    hx = _round_div(b.hx * fxm, z * 1024)
    hy = _round_div(b.hy * fym, z * 1024)
    clip = lambda v: max(-OFFSET_MAX, min(OFFSET_MAX, v))  # noqa: E731
    x0, x1, y0, y1 = clip(ox - hx), clip(ox + hx), clip(oy - hy), clip(oy + hy)
    return x0, x1, y0, y1, (x1 - x0 + 1) * (y1 - y0 + 1)


def box_sums(I, ys, xs, geom):
    """Sum of the nearness over the box ``geom`` placed at each pixel ``(ys, xs)``, the box
    clipped to the frame (outside counts 0). ``I`` from :func:`sat`. Corner coordinates are
    clamped to ``-1 .. size - 1`` (``-1`` reads the zero row/column), exactly as the hardware."""
    h, w = I.shape[0] - 1, I.shape[1] - 1
    x0, x1, y0, y1 = geom[:4]
    ys = np.asarray(ys, dtype=np.int64)
    xs = np.asarray(xs, dtype=np.int64)
    cx0 = np.clip(xs + x0 - 1, -1, w - 1) + 1
    cx1 = np.clip(xs + x1, -1, w - 1) + 1
    cy0 = np.clip(ys + y0 - 1, -1, h - 1) + 1
    cy1 = np.clip(ys + y1, -1, h - 1) + 1
    return I[cy1, cx1] - I[cy0, cx1] - I[cy1, cx0] + I[cy0, cx0]


def layer_index(kind, thresholds, n_x, sums, areas):
    """The 2-bit node index of each pixel for one layer of ``kind`` with ``thresholds``:
    ``n_x`` the pixels' own nearness, ``sums = (N1, N2)`` their bin sums, ``areas = (A1, A2)``
    the bins' areas (one per layer at a frame's scale, or one per pixel across frames)."""
    n_x = np.asarray(n_x, dtype=np.int64)
    n1, n2 = (np.asarray(s, dtype=np.int64) for s in sums)
    a1, a2 = (np.asarray(a, dtype=np.int64) for a in areas)
    if kind == "sil":
        t1, t2 = thresholds
        b1 = n1 < (n_x - t1) * a1
        b2 = n2 < (n_x - t2) * a2
        return (b1.astype(np.int64) << 1) | b2
    d = n1 - n2
    return sum((d > t * a1).astype(np.int64) for t in thresholds)


def _candidates():
    out = []
    dirs = (("n", 0, -1), ("ne", 1, -1), ("e", 1, 0), ("se", 1, 1), ("s", 0, 1), ("sw", -1, 1),
            ("w", -1, 0), ("nw", -1, -1))
    for dist, half in ((120, 40), (250, 90), (450, 150), (700, 250), (1000, 350)):
        for name, ux, uy in dirs:
            # diagonals at the same distance: 0.7071 ~ 181/256
            c = dist if ux == 0 or uy == 0 else dist * 181 // 256
            out.append(Bin(ux * c, uy * c, half, half, f"{name}{dist}"))
    for r in (150, 300):                 # quadrant "pies" around x
        h = r // 2
        for name, ux, uy in (("ul", -1, -1), ("ur", 1, -1), ("ll", -1, 1), ("lr", 1, 1)):
            out.append(Bin(ux * h, uy * h, h, h, f"pie_{name}{r}"))
    for h in (60, 150, 300):             # centred squares (nested squares stand in for rings)
        out.append(Bin(0, 0, h, h, f"sq{h}"))
    return tuple(out)


#: The candidate set training chooses from: boxes displaced in 8 directions at 5 distances,
#: quadrant pies at 2 radii and centred squares of 3 sizes.
CANDIDATES = _candidates()


#: The SR4000's nominal field of view, degrees (DESIGN.md 2).
NOMINAL_FOV_DEG = (43.6, 34.6)


def nominal_focal(params: PcnnParams = DEFAULT):
    """``(fx, fy)`` in pixels of a pinhole camera with the SR4000's nominal field of view at
    this frame size (what ``sim.camera.Intrinsics`` defaults to)."""
    import math
    fx = params.width / 2 / math.tan(math.radians(NOMINAL_FOV_DEG[0] / 2))
    fy = params.height / 2 / math.tan(math.radians(NOMINAL_FOV_DEG[1] / 2))
    return fx, fy
