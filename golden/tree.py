"""The hierarchical body-part tree (DESIGN.md 3.4, paper eqs. 6-8): the model file and the
bit-exact classification the hardware (``hw/parts.py``) implements.

A pixel's leaf address is its node indices chained, layer 1 in the most significant bits:
``H = h1 h2 ... hL`` (2 bits each, ``4**L`` leaves). The leaf ROM holds ``(part, weight)``:
``part = argmax_b P(b|n)`` with ``P(b|n) = N_b(n) / N_b`` (eqs. 7, 8) and ``weight`` that class's
share of ``sum_b P(b|n)``, quantised to ``WEIGHT_BITS`` (the key points' weight, issue 6).

Model file (JSON, ``pcnnpose train``)::

    {"format": "pcnnpose-parts-tree", "version": 1, "layers": [Layer...],
     "parts": [4**L ints], "weights": [4**L ints], "part_names": [...], "training": {...}}
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .features import (
    SCALES,
    Layer,
    bin_geometry,
    box_sums,
    nearness,
    sat,
    scale_bucket,
)
from .params import DEFAULT, PcnnParams

__all__ = ["PART_NAMES", "N_PARTS", "WEIGHT_BITS", "MAX_LAYERS", "FORMAT", "ModelError", "Model",
           "Tables", "PartsResult", "classify", "leaf_tables", "default_model_path",
           "FRAME_CYCLES", "PIPE_CYCLES", "READ_AHEAD", "SCAN_QUEUE", "steps_per_pixel",
           "scan_schedule", "scan_cycles", "bbox_roi", "parts_cycles"]

PART_NAMES = ("head", "neck", "torso", "l_shoulder", "r_shoulder", "l_elbow", "r_elbow",
              "l_hand", "r_hand", "l_hip", "r_hip", "l_knee", "r_knee", "l_foot", "r_foot")
N_PARTS = len(PART_NAMES)
WEIGHT_BITS = 8
MAX_LAYERS = 6
FORMAT = "pcnnpose-parts-tree"


class ModelError(ValueError):
    """A model file that cannot be used (missing, malformed, inconsistent)."""


def default_model_path():
    """The model that ships with the repository (trained on the paper preset's training
    split, docs/parts.md)."""
    return Path(__file__).resolve().parent / "models" / "parts.json"


@dataclass
class Model:
    layers: list
    parts: np.ndarray          # (4**L,) uint8, 1..N_PARTS
    weights: np.ndarray        # (4**L,) uint8
    training: dict = field(default_factory=dict)

    def __post_init__(self):
        L = len(self.layers)
        if not 1 <= L <= MAX_LAYERS:
            raise ModelError(f"a tree has 1..{MAX_LAYERS} layers, not {L}")
        self.parts = np.asarray(self.parts, dtype=np.uint8)
        self.weights = np.asarray(self.weights, dtype=np.uint8)
        if self.parts.shape != (4 ** L,) or self.weights.shape != (4 ** L,):
            raise ModelError(f"{L} layers need {4 ** L} leaves, the model has "
                             f"{self.parts.shape} parts and {self.weights.shape} weights")
        if self.parts.min() < 1 or self.parts.max() > N_PARTS:
            raise ModelError(f"leaf parts must be 1..{N_PARTS}")

    @property
    def n_layers(self):
        return len(self.layers)

    def bins(self):
        """The model's bins in hardware order: layer 1 bin 1, layer 1 bin 2, layer 2 bin 1..."""
        return [b for layer in self.layers for b in layer.bins]

    def to_json(self):
        return {"format": FORMAT, "version": 1,
                "layers": [layer.to_dict() for layer in self.layers],
                "parts": [int(v) for v in self.parts], "weights": [int(v) for v in self.weights],
                "part_names": list(PART_NAMES), "training": self.training}

    def save(self, path):
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.to_json(), indent=1) + "\n")
        return path

    @classmethod
    def from_json(cls, obj, where="model"):
        if not isinstance(obj, dict) or obj.get("format") != FORMAT:
            raise ModelError(f"{where}: not a {FORMAT} file")
        if obj.get("version") != 1:
            raise ModelError(f"{where}: unsupported version {obj.get('version')!r}")
        if list(obj.get("part_names", PART_NAMES)) != list(PART_NAMES):
            raise ModelError(f"{where}: part names differ from DESIGN.md 2")
        try:
            layers = [Layer.from_dict(d) for d in obj["layers"]]
            return cls(layers, obj["parts"], obj["weights"], obj.get("training", {}))
        except (KeyError, TypeError) as e:
            raise ModelError(f"{where}: malformed ({e!r})") from None
        except ValueError as e:
            raise ModelError(f"{where}: {e}") from None

    @classmethod
    def load(cls, path=None):
        path = Path(path) if path is not None else default_model_path()
        if not path.is_file():
            raise ModelError(f"{path}: no such model file (pcnnpose train writes one)")
        try:
            obj = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise ModelError(f"{path}: not JSON ({e})") from None
        return cls.from_json(obj, str(path))

    def tables(self, fx, fy, params: PcnnParams = DEFAULT):
        return Tables.build(self, fx, fy, params)


@dataclass(frozen=True)
class Tables:
    """Everything the hardware holds, as integers, for one camera (focal lengths):

    * ``geometry[k][j]``: bin j's box ``(x0, x1, y0, y1, area)`` at scale bucket k, bins in
      :meth:`Model.bins` order;
    * ``thr_area[k][l]``: layer l's thresholds times area at bucket k: ``(t1*A1, t2*A2, 0)``
      for ``sil``, ``(T1*A, T2*A, T3*A)`` for ``depth`` (the comparisons need no divider and,
      per pixel, one multiply ``n(x) * A`` for a ``sil`` bin);
    * the layers' kinds, thresholds and the leaf ROM.
    """

    geometry: tuple
    thr_area: tuple
    kinds: tuple
    thresholds: tuple
    parts: tuple
    weights: tuple

    @classmethod
    def build(cls, model: Model, fx, fy, params: PcnnParams = DEFAULT):
        geom = tuple(tuple(bin_geometry(b, k, fx, fy, params) for b in model.bins())
                     for k in range(SCALES))
        thr = []
        for k in range(SCALES):
            row = []
            for li, layer in enumerate(model.layers):
                a1, a2 = geom[k][2 * li][4], geom[k][2 * li + 1][4]
                if layer.kind == "sil":
                    row.append((layer.thresholds[0] * a1, layer.thresholds[1] * a2, 0))
                else:
                    row.append(tuple(t * a1 for t in layer.thresholds))
            thr.append(tuple(row))
        return cls(geom, tuple(thr), tuple(la.kind for la in model.layers),
                   tuple(tuple(la.thresholds) for la in model.layers),
                   tuple(int(v) for v in model.parts), tuple(int(v) for v in model.weights))

    @property
    def n_layers(self):
        return len(self.kinds)

    def max_area(self):
        return max(g[4] for row in self.geometry for g in row)


@dataclass
class PartsResult:
    """One frame: ``part`` (H, W) uint8 (0 off the ROI), ``weight`` (H, W) uint8, ``leaf``
    (H, W) int32 (-1 off the ROI), the scale bucket (None: empty ROI), ROI pixel count and
    the nearness sum the bucket came from."""

    part: np.ndarray
    weight: np.ndarray
    leaf: np.ndarray
    bucket: int | None
    roi_pixels: int
    near_sum: int


def leaf_tables(model_or_tables):
    t = model_or_tables
    return np.asarray(t.parts, dtype=np.uint8), np.asarray(t.weights, dtype=np.uint8)


def leaf_addresses(n, tables: Tables, ys, xs, k):
    """Leaf address of the pixels ``(ys, xs)`` of nearness map ``n`` at scale bucket ``k``,
    with the hardware's integer comparisons (``golden.features.layer_index`` is the same rule
    written with the thresholds unscaled)."""
    I = sat(n)
    n_x = n[ys, xs].astype(np.int64)
    addr = np.zeros(len(ys), dtype=np.int64)
    geom = tables.geometry[k]
    for li, kind in enumerate(tables.kinds):
        g1, g2 = geom[2 * li], geom[2 * li + 1]
        s1, s2 = box_sums(I, ys, xs, g1), box_sums(I, ys, xs, g2)
        ta = tables.thr_area[k][li]
        if kind == "sil":
            h = ((s1 < n_x * g1[4] - ta[0]).astype(np.int64) << 1) | (s2 < n_x * g2[4] - ta[1])
        else:
            d = s1 - s2
            h = sum((d > t).astype(np.int64) for t in ta)
        addr = (addr << 2) | h
    return addr


def classify(depth, mask, tables: Tables, params: PcnnParams = DEFAULT, bucket=None):
    """Label the ROI pixels of one frame (``mask``: the person mask; pixels without a valid
    depth are not in the ROI). ``bucket`` forces a scale bucket (for experiments: the hardware
    always uses the frame's own)."""
    n = nearness(depth, mask, params)
    h, w = n.shape
    part = np.zeros((h, w), dtype=np.uint8)
    weight = np.zeros((h, w), dtype=np.uint8)
    leaf = np.full((h, w), -1, dtype=np.int32)
    k = scale_bucket(n)
    roi = n > 0
    if k is not None and bucket is not None:
        k = int(bucket)
    if k is None:
        return PartsResult(part, weight, leaf, None, 0, 0)
    ys, xs = np.nonzero(roi)
    addr = leaf_addresses(n, tables, ys, xs, k)
    parts, weights = leaf_tables(tables)
    part[ys, xs] = parts[addr]
    weight[ys, xs] = weights[addr]
    leaf[ys, xs] = addr
    return PartsResult(part, weight, leaf, k, int(roi.sum()), int(n.sum()))


#: The part stage's fixed cycles per frame: after the last table entry, 5 to drain the build
#: pipeline (the table's read latency) and 1 to leave it, 8 divider steps, 1 to load the
#: scale's ROM bases, 1 to find the scan done. (15 before session 41 registered the table's
#: bank multiplexer in two levels.)
FRAME_CYCLES = 16
#: A ROI pixel's results (geometry ROM, corners, table reads, the box's two differences, its
#: sum, the quantisers' differences, their compares, leaf ROM, into the output FIFO) arrive
#: this many cycles after its last read step. (12 before session 16 split the differences from
#: their compares, 13 before session 41 split the box sum and added a table read stage.)
PIPE_CYCLES = 15
#: The ROI map's read pipeline: a pixel's bit is decided three cycles after its read is
#: issued, so the scan's first pixel is decided in its fourth cycle.
READ_AHEAD = 3
#: The coordinates of ROI pixels the scan may find ahead of the stepper (a queue between them).
SCAN_QUEUE = 8


def steps_per_pixel(n_layers):
    """Table-read steps of one ROI pixel: one box per step (its four corners read at once from
    the table's four read ports), the pixel's own box and two bins per layer."""
    return 2 * n_layers + 1


def scan_schedule(box, steps):
    """The part stage's scan for the bounding box's ROI bits ``box`` in scan order (raster
    order within the box), as ``(scan_end, results_end)``: the cycle in which its last pixel
    has left the ROI map's read pipeline, and the cycle in which the last ROI pixel's results
    are in. Cycle 1 issues the first ROI-map read; the scan and the stepper run side by side
    (``hw.parts.Parts``).

    The box's pixel ``i`` is decided in cycle ``READ_AHEAD + 1 + i`` unless the scan has
    waited. The ``k``-th ROI pixel goes into the queue in the first cycle from its decision on
    in which the queue has room (the ``k - SCAN_QUEUE``-th has left it: its ``take + 1``), and
    the pixels behind it wait with it. The stepper takes it in the cycle after (``push + 1``)
    or in the previous pixel's last step (``take + steps``), whichever is later, and reads in
    the ``steps`` cycles that follow; the results are in :data:`PIPE_CYCLES` later."""
    box = np.asarray(box, dtype=bool).ravel()
    idx = np.flatnonzero(box).tolist()
    if not idx:
        return READ_AHEAD + 1 + box.size, 0
    push, take = [], []
    for k, i in enumerate(idx):
        p = READ_AHEAD + 1 + i if k == 0 else push[k - 1] + i - idx[k - 1]
        if k >= SCAN_QUEUE:
            p = max(p, take[k - SCAN_QUEUE] + 1)
        push.append(p)
        take.append(p + 1 if k == 0 else max(p + 1, take[k - 1] + steps))
    return push[-1] + box.size - idx[-1], take[-1] + steps + PIPE_CYCLES


def scan_cycles(box, steps):
    """Busy cycles of the scan (:func:`scan_schedule`) before the cycle that finds it done."""
    return max(scan_schedule(box, steps)) - 1


def bbox_roi(res: PartsResult):
    """The ROI's bits within its bounding box (the part stage's scan), from a frame's result."""
    roi = res.leaf >= 0
    ys, xs = np.nonzero(roi)
    return roi[ys.min():ys.max() + 1, xs.min():xs.max() + 1]


def parts_cycles(res: PartsResult, n_layers, params: PcnnParams = DEFAULT):
    """Busy cycles of the hardware's part stage for one frame (``p_cycles - p_stalls``): one
    per pixel while building the table, :data:`FRAME_CYCLES`, and the scan of the ROI's
    bounding box with every ROI pixel's read steps (:func:`scan_cycles`: about
    ``steps_per_pixel`` per ROI pixel, the box's other pixels scanned meanwhile)."""
    c = params.pixels + FRAME_CYCLES
    if res.roi_pixels:
        c += scan_cycles(bbox_roi(res), steps_per_pixel(n_layers))
    return c
