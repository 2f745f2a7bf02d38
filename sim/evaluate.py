"""``pcnnpose eval``: accuracy of the pipeline's stages on rendered clips with ground truth.

Detection (``--task detection``, docs/detection.md): the golden PCNN + detection stages run over
every clip of the chosen split; the person mask of each frame is compared with the renderer's
``person`` map.

* Truth: the renderer's person pixels *with a valid depth* (an invalid pixel carries nothing any
  depth-based stage can use; about 11 % of the person's pixels in the paper preset, mostly mixed
  pixels on its outline and dark or oblique surfaces).
* Pixel level: precision, recall and F1 over all evaluated pixels (micro-averaged).
* Frame level: a frame is *found* when IoU(mask, truth) >= ``IOU_FOUND``. Frame precision =
  found / frames with a non-empty mask; frame recall = found / frames with a person (at least
  ``MIN_PERSON`` true pixels).
* Every frame of a clip runs through the stages in order, but the clip's lead-in frames
  (``meta["lead_in"]``: the paper preset renders 2 s before each clip's 10 scored frames, so the
  detector starts from a camera that has been running) are not scored, and neither is a clip's
  first frame (it has no previous frame); they are counted in ``warmup_frames``.
* ``conditions``: the same figures for the frames of clips with each scene condition
  (``moved_furniture``, ``second_mover``, ``still_person``, ``plain`` = none of those) and for
  distance bands of the person's median depth.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from golden.floor import FLOOR_MM

__all__ = ["IOU_FOUND", "MIN_PERSON", "DISTANCE_BANDS", "clip_paths", "ClipSet", "Counts",
           "detection_eval", "segmentations"]

IOU_FOUND = 0.5
MIN_PERSON = 50
DISTANCE_BANDS = (("<2.5m", 0, 2500), ("2.5-3.5m", 2500, 3500), (">=3.5m", 3500, 1 << 16))


class ClipSet(Sequence):
    """The clips of :func:`clip_paths`: ``(path, Clip)`` items, each clip read from its file when
    it is reached, so a folder of thousands of clips never has to fit in memory at once."""

    def __init__(self, paths):
        self.paths = list(paths)

    def __len__(self):
        return len(self.paths)

    def __getitem__(self, i):
        if isinstance(i, slice):
            return ClipSet(self.paths[i])
        from .dataset import load_clip
        p = self.paths[i]
        clip = load_clip(p)
        if clip.person is None:
            raise ValueError(f"{p} has no ground truth (person map); render it with "
                             "pcnnpose render")
        return p, clip


def clip_paths(data: str | Path, split: str | None) -> ClipSet:
    """The clips of folder ``data`` (or one clip file) whose meta split is ``split`` (None: all),
    as a :class:`ClipSet` (the split and the ground truth are checked from each file's meta and
    field names; the frames are read only when a clip is reached)."""
    from .dataset import clip_header
    data = Path(data)
    if data.is_file():
        paths = [data]
    elif data.is_dir():
        paths = sorted(data.glob("*.npz"))
        if not paths:
            raise ValueError(f"no .npz clips in {data}")
    else:
        raise ValueError(f"{data} is neither a clip file nor a folder")
    out = []
    for p in paths:
        meta, fields = clip_header(p)
        if "person" not in fields:
            raise ValueError(f"{p} has no ground truth (person map); render it with "
                             "pcnnpose render")
        if split is None or meta.get("split") == split:
            out.append(p)
    if not out:
        raise ValueError(f"no clips of split {split!r} in {data}")
    return ClipSet(out)


class Counts:
    """Pixel and frame tallies of one group of frames."""

    def __init__(self):
        self.tp = self.fp = self.fn = 0
        self.frames = self.found = self.detected = self.present = 0

    def add(self, mask, truth):
        tp = int((mask & truth).sum())
        fp = int(mask.sum()) - tp
        fn = int(truth.sum()) - tp
        self.tp += tp
        self.fp += fp
        self.fn += fn
        self.frames += 1
        union = tp + fp + fn
        has = truth.sum() >= MIN_PERSON
        self.present += int(has)
        self.detected += int(mask.any())
        self.found += int(has and union > 0 and tp / union >= IOU_FOUND)

    @staticmethod
    def _ratio(a, b):
        return round(a / b, 4) if b else None

    def to_json(self):
        p = self._ratio(self.tp, self.tp + self.fp)
        r = self._ratio(self.tp, self.tp + self.fn)
        f1 = round(2 * p * r / (p + r), 4) if p and r else 0.0
        return {"pixel": {"precision": p, "recall": r, "f1": f1},
                "frame": {"precision": self._ratio(self.found, self.detected),
                          "recall": self._ratio(self.found, self.present)},
                "frames": self.frames}


def segmentations(depth, params):
    """Golden PCNN ``(firing times, segment maps)`` of a clip (the literal network, which the
    hardware equals)."""
    from golden.pcnn import literal, segments, stimulus
    times, segs = [], []
    for d in depth:
        s = stimulus(d, params)
        t = literal(s, params)
        times.append(t)
        segs.append(segments(t, s, params))
    return times, segs


def clip_detect_params(clip, dp, params=None):
    """``dp`` with the clip's floor and tall tables (from its recorded camera mounting; the tall
    one at ``dp.tall_mm``, in the stimulus of the PCNN ``params``), where it records one."""
    from golden.floor import clip_floor_rows, clip_tall_rows
    from golden.params import DEFAULT
    rows = clip_floor_rows(clip.meta, clip.intrinsics)
    if rows is not None:
        dp = dp.replace(floor=tuple(int(x) for x in rows))
    return dp.replace(tall=clip_tall_rows(clip.meta, clip.intrinsics, dp.tall_mm,
                                          DEFAULT if params is None else params))


def detection_eval(clips, params, dp, segs=None, progress=False, floor=True):
    """Detection figures over ``clips`` [(path, Clip)]; ``segs`` optional {path: the
    :func:`segmentations` of that clip's gated frames}. Each clip gets its own floor table
    (``floor=False``: none)."""
    from golden.select import detect_clip
    t0 = time.perf_counter()
    total = Counts()
    groups: dict[str, Counts] = {}
    warm = 0
    it = clips
    if progress:
        from tqdm import tqdm
        it = tqdm(clips, desc="eval detection", unit="clip")
    for path, clip in it:
        if clip.depth.shape[1:] != (params.height, params.width):
            raise ValueError(f"{path} has frames {clip.depth.shape[2]}x"
                             f"{clip.depth.shape[1]}, parameters say {params.width}x"
                             f"{params.height}")
        cdp = clip_detect_params(clip, dp, params)
        if not floor:
            cdp = cdp.replace(floor=())
        sel = detect_clip(clip.depth, params, cdp, pcnn=(segs or {}).get(path))
        cond = clip.meta.get("conditions", {})
        names = [k for k in ("moved_furniture", "second_mover", "still_person") if cond.get(k)]
        names = names or ["plain"]
        lead = max(1, int(clip.meta.get("lead_in", 0)))
        for k, s in enumerate(sel):
            if k < lead:
                warm += 1
                continue
            # The paper's rule may pick frame t-1: its mask is judged against that frame's truth.
            j = k - 1 if dp.rule == "paper" and not s.foreground_current else k
            truth = clip.person[j] & (clip.depth[j] > 0)  # camera frames, before the gate
            mask = s.mask
            total.add(mask, truth)
            band = _band(clip.depth[k], truth)
            for g in names + ([band] if band else []):
                groups.setdefault(g, Counts()).add(mask, truth)
    out = total.to_json()
    out["warmup_frames"] = warm
    out["clips"] = len(clips)
    out["conditions"] = {g: c.to_json() for g, c in sorted(groups.items())}
    out["rules"] = {"iou_found": IOU_FOUND, "min_person_pixels": MIN_PERSON,
                    "not_scored": "each clip's lead-in frames and its first frame"}
    out["parameters"] = {"pcnn": params.to_dict(),
                         "detect": {**dp.to_dict(), "floor": "per clip, from its camera "
                                    f"mounting, {FLOOR_MM} mm" if floor else "off",
                                    "tall": "per clip, from its camera mounting, "
                                    f"{dp.tall_mm} mm" if dp.tall_mm else "off"}}
    out["seconds"] = round(time.perf_counter() - t0, 2)
    return out


def _band(depth, truth):
    d = depth[truth & (depth > 0)]
    if d.size < MIN_PERSON:
        return None
    med = float(np.median(d))
    for name, lo, hi in DISTANCE_BANDS:
        if lo <= med < hi:
            return name
    return None
