"""Golden model of person selection (DESIGN.md 3.3, paper eqs. 3-4). The specification.

From frame t's PCNN segmentation and its temporal difference, pick the segments that are the
person: those the mover arrived in (seeds), and those mostly inside the previous frame's person
mask (carried). :func:`detect_clip` runs the whole detection stage (floor gate, PCNN, temporal
difference, selection) over a clip. The rule is in :class:`golden.params.DetectParams`.
"""

from dataclasses import dataclass

import numpy as np

from .floor import floor_gate, tall_pixels
from .params import DEFAULT, DETECT_DEFAULT
from .tempdiff import TempDiff, tempdiff

__all__ = ["Selection", "segment_counts", "band_depth_mm", "area_bounds", "compact_ids",
           "select", "select_paper", "detect_clip", "detect_stream", "gate", "select_cycles",
           "reference_frame"]


@dataclass
class Selection:
    """The detection result of one frame."""

    mask: np.ndarray            # person bit per pixel, bool (H, W)
    seg: np.ndarray             # segment id per pixel as output (no_segment past max_segments)
    foreground_current: bool    # the paper's foreground-frame decision (D(t) nearer on E)
    n_near: int                 # E pixels where frame t is nearer
    n_far: int                  # E pixels where frame t-1 is nearer
    segments: int               # segments in the frame (counted up to max_segments)
    overflow: bool              # more than max_segments - 1 segments
    seeds: int                  # segments selected as seeds
    carried: int                # segments selected only through the carried mask

    @property
    def person_pixels(self):
        return int(self.mask.sum())


def segment_counts(seg, weight, params=DEFAULT):
    """Per-segment sums of ``weight`` (H, W) over the fired pixels, indexed by segment id (the
    canonical id is a pixel index, so the table has ``params.pixels`` entries)."""
    seg = np.asarray(seg).ravel()
    ok = seg != params.no_segment
    return np.bincount(seg[ok], weights=np.asarray(weight).ravel()[ok].astype(np.int64),
                       minlength=params.pixels).astype(np.int64)


def band_depth_mm(params=DEFAULT):
    """Nominal depth (mm) of each firing time: where the ramp meets the stimulus half a step
    above its threshold (``n_iter`` entries)."""
    out = []
    for n in range(params.n_iter):
        s = min(255, params.theta(n) + params.delta // 2)
        out.append(params.near_mm + ((255 - s) << params.shift) + (1 << params.shift) // 2)
    return out


def area_bounds(params=DEFAULT, dp=DETECT_DEFAULT):
    """``(lo, hi)``: per firing time, the pixel counts of ``min_area_cm2`` and ``max_area_cm2``
    (a pixel at depth Z covers Z^2 / (fx fy)); 0 / 65535 where a bound is off. Integers, the
    same tables the hardware holds."""
    lo, hi = [], []
    for z in band_depth_mm(params):
        px_cm2 = (z / 10.0) ** 2 / dp.fxfy
        lo.append(min(65535, int(dp.min_area_cm2 / px_cm2)) if dp.min_area_cm2 else 0)
        hi.append(min(65535, int(dp.max_area_cm2 / px_cm2)) if dp.max_area_cm2 else 65535)
    return lo, hi


def compact_ids(seg, params=DEFAULT, dp=DETECT_DEFAULT):
    """``(cid, roots, overflow)``: each pixel's segment numbered in raster order of the segments'
    first pixels (``-1`` where there is no segment or the segment is past ``max_segments - 1``),
    the canonical id of each number, and whether segments were left out."""
    seg = np.asarray(seg).ravel()
    ok = seg != params.no_segment
    roots = np.unique(seg[ok])              # canonical ids are first pixels: raster order
    keep = roots[:dp.max_segments - 1]
    lut = np.full(params.pixels, -1, dtype=np.int64)
    lut[keep] = np.arange(keep.size)
    cid = np.where(ok, lut[np.where(ok, seg, 0)], -1)
    return cid.reshape(np.shape(seg)), keep, bool(roots.size > keep.size)


def select(seg, t, td: TempDiff, prev_mask=None, params=DEFAULT, dp=DETECT_DEFAULT, s=None):
    """Person mask of frame t from its segmentation ``seg``, firing times ``t`` and temporal
    difference ``td``; ``prev_mask`` is the previous frame's mask (None: no previous frame);
    ``s`` the frame's stimulus (needed by the tall test, ``dp.tall``)."""
    if dp.rule != "pixel":
        raise ValueError("select: rule 'paper' needs the previous segmentation; use select_paper")
    if dp.tall and s is None:
        raise ValueError("select: the tall test (dp.tall) needs the frame's stimulus s")
    shape = np.shape(seg)
    cid, roots, overflow = compact_ids(seg, params, dp)
    cid = cid.ravel()
    ok = cid >= 0
    n = roots.size
    c = cid[ok]

    def count(weight):
        return np.bincount(c, weights=np.asarray(weight).ravel()[ok].astype(np.int64),
                           minlength=n).astype(np.int64)

    size = count(np.ones(cid.size, bool))
    hit = np.minimum(count(td.near), dp.cmax)
    gone = np.minimum(count(td.gone), dp.cmax)
    seg_t = np.asarray(t).ravel()[roots] if n else np.zeros(0, dtype=np.int64)
    lo, hi = (np.asarray(b, dtype=np.int64)[np.minimum(seg_t, params.n_iter - 1)]
              for b in area_bounds(params, dp))
    seed = (hit >= dp.min_overlap) & (size >= lo) & (size <= hi)
    if dp.seed_net:
        seed &= hit > gone
    kept = count(prev_mask) if prev_mask is not None else np.zeros(n, dtype=np.int64)
    if dp.tall and prev_mask is not None and np.any(prev_mask):
        seed &= (kept > 0) | (count(tall_pixels(s, dp.tall)) > 0)
    carried = np.zeros(n, dtype=bool)
    if dp.carry and prev_mask is not None:
        few_gone = ((gone << dp.carry_frac) <= size) if dp.carry_frac else (gone <= dp.carry_gone)
        carried = ((kept << dp.carry_shift) >= size) & few_gone & (size <= hi)
        carried &= ~seed
    chosen = seed | carried
    mask = np.zeros(cid.size, dtype=bool)
    mask[ok] = chosen[c]
    out_seg = np.full(cid.size, params.no_segment, dtype=np.int64)
    out_seg[ok] = roots[c]
    return Selection(mask.reshape(shape), out_seg.reshape(shape), td.foreground_is_current,
                     td.n_near, td.n_far, min(n + int(overflow), dp.max_segments), overflow,
                     int(seed.sum()), int(carried.sum()))


def select_paper(seg, prev_seg, td: TempDiff, params=DEFAULT, dp=DETECT_DEFAULT):
    """The paper's rule, the baseline: the foreground frame's segments that overlap E(t) by
    ``min_overlap`` pixels. The mask is on frame t when ``foreground_current``, else on frame
    t-1 (whose segmentation is ``prev_seg``)."""
    fg = td.foreground_is_current or prev_seg is None
    s = np.asarray(seg if fg else prev_seg)
    ok = s != params.no_segment
    chosen = segment_counts(s, td.e, params) >= dp.min_overlap
    mask = ok & chosen[np.where(ok, s, 0)]
    return Selection(mask, s, bool(fg), td.n_near, td.n_far, 0, False, int(chosen.sum()), 0)


def gate(depth, dp=DETECT_DEFAULT):
    """The floor gate over a frame or a clip (no-op when ``dp.floor`` is empty)."""
    return floor_gate(depth, dp.floor) if dp.floor else np.asarray(depth)


def detect_clip(depth, params=DEFAULT, dp=DETECT_DEFAULT, pcnn=None):
    """The detection stage over a clip ``depth (T, H, W)`` (raw camera frames): the list of
    :class:`Selection`. The first frame has no previous frame, so its E is empty; frame k is
    compared with the reference frame :func:`reference_frame` ``(k, dp)``.

    ``pcnn`` may pass precomputed ``(times, segs)`` of the gated frames
    (``golden.pcnn.literal`` + ``segments``) to save time when sweeping selection parameters.
    """
    from .pcnn import literal, segments, stimulus

    gated = gate(depth, dp)
    out = []
    prev_mask = prev_seg = None
    for k in range(len(gated)):
        s = stimulus(gated[k], params)
        if pcnn is not None:
            t, seg = pcnn[0][k], pcnn[1][k]
        else:
            t = literal(s, params)
            seg = segments(t, s, params)
        ref = reference_frame(k, dp)
        td = tempdiff(gated[k], None if ref is None else gated[ref], dp)
        if dp.rule == "paper":
            sel = select_paper(seg, prev_seg, td, params, dp)
        else:
            sel = select(seg, t, td, prev_mask, params, dp, s)
        out.append(sel)
        prev_mask, prev_seg = sel.mask, seg
    return out


def reference_frame(k, dp=DETECT_DEFAULT):
    """The frame (index since reset) that frame ``k``'s temporal difference compares with: the
    last frame before it whose index is a multiple of ``dp.ref_every``, or None for frame 0
    (the paper's rule: always the previous frame)."""
    if k < 1:
        return None
    n = 1 if dp.rule == "paper" else dp.ref_every
    return n * ((k - 1) // n)


def select_cycles(params=DEFAULT, passes=1):
    """Busy cycles of the hardware's selection stage per frame (``d_cycles - d_stalls``): one
    pixel per cycle collected, 6 pipeline cycles (the segment table's read is registered
    before its read-modify-write) and a 1-cycle hand-over of the PCNN summary, then ``passes``
    times one pixel per cycle emitted after a 6-cycle read pipeline (the body part top emits
    each frame twice: once to build the part stage's table, once to output)."""
    return params.pixels + 7 + passes * (params.pixels + 6)


def detect_stream(depth, first, last, params=DEFAULT, dp=DETECT_DEFAULT):
    """What the detection top must output for a stream of beats: ``(frames, pcnn, selections)``
    with the frames as ``golden.pcnn.split_stream`` cuts them (the gate is per row of a frame,
    so gating after cutting is the same), the PCNN result of each gated frame
    (``golden.pcnn.ref_pcnn``, its sweep count and cycles included) and the detection result."""
    from .pcnn import ref_pcnn, split_stream

    frames = split_stream(depth, first, last, params)
    if not frames:
        return [], [], []
    raw = np.stack([f.depth for f in frames])
    refs = [ref_pcnn(g, params) for g in gate(raw, dp)]
    sels = detect_clip(raw, params, dp, pcnn=([r.t for r in refs], [r.seg for r in refs]))
    return frames, refs, sels
