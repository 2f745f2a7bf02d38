"""The baseline our body-part tree is compared against: a randomised decision forest on depth
comparison features, after Shotton et al., "Real-Time Human Pose Recognition in Parts from
Single Depth Images" (CVPR 2011). Trained on the same pixels as our tree
(:func:`golden.train.pixel_set`) and scored the same way (labels 1..15,
:data:`golden.tree.PART_NAMES`).

What is Shotton's method here
-----------------------------
* The feature (their eq. 1): ``f(x; u, v) = d(x + u / d(x)) - d(x + v / d(x))``, ``d`` the
  camera depth in mm on the ROI pixels (``FrameData.roi & depth > 0``) and the large constant
  :data:`BACKGROUND` on every other pixel and outside the frame. Dividing the offsets by the
  pixel's own depth makes the feature depth invariant.
* A forest of a few (default 3) deep (default 20) trees, each split a single feature against a
  threshold (``f <= t`` goes left), chosen by information gain (Shannon entropy criterion);
  a leaf stores a distribution over the parts and a pixel's label is the argmax of the
  distributions summed over the trees.

Offsets. A candidate's ``u = (u_x, u_y)`` is stored in mm (int16): the displacement on the body
at the pixel's depth. The probe is ``(x + fx * u_x / d(x), y + fy * u_y / d(x))`` rounded to the
nearest pixel (``floor(. + 0.5)``), so Shotton's pixel x mm offset is ``(fx * u_x, fy * u_y)``
(the paper preset's two focal lengths differ by 5 %). Offsets are drawn uniformly over the disc
``|u| <= max_offset_mm`` (default 1000 mm, i.e. up to ~220 px x 1 m = 220 pixel metres in
Shotton's units), rounded to whole mm; with probability ``unary_prob`` (default 0.5)
``v = 0``, making the feature ``d(x + u / d(x)) - d(x)``, a depth relative to the pixel's own.

What is not
-----------
* Candidates. Shotton draws a fresh random set of (u, v, threshold) candidates at every node.
  Here one pool of ``candidates`` (u, v) pairs is drawn once (seeded), its responses computed
  for all training pixels (an ``n x candidates`` float32 matrix), and scikit-learn's per-split
  feature subsampling (``max_features`` of the pool at each split; scikit-learn keeps drawing
  past ``max_features`` if all drawn ones are constant at the node) stands in for the per-node
  draw. With ``kind="random"`` (``RandomForestClassifier``) each drawn feature's threshold is the
  best one; with ``kind="extra"`` (``ExtraTreesClassifier``, the default) one threshold per
  drawn feature, uniform between its minimum and maximum over the node's pixels: nearer
  Shotton's random threshold candidates, but one per feature instead of many.
* Data. Shotton trains each tree on its own random 2000 pixels per image of hundreds of
  thousands of synthetic images; here all trees share the pixel set of our tree (~300 pixels
  of each of ~1200 frames; per tree a bootstrap resample when ``bootstrap=True``), and pixels
  are weighted by ``1 / N_b`` (``class_weight="balanced"``, as our tree's eq. 7
  normalisation), which the CVPR paper's training objective does not do.
* Leaves hold ``round(255 * P(b | leaf))`` as 15 x uint8 (the stored model,
  :meth:`Forest.memory_report`), and :meth:`Forest.predict` sums exactly these quantised
  distributions (ties: the lower label), not scikit-learn's float ones. No mean-shift joint
  proposals: this is the body-part stage only.

Storage model (:meth:`Forest.memory_report`), per tree an internal-node table and a leaf table:
an internal node is u, v as 4 x int16 (8 B), the threshold as int16 (2 B; features are whole mm
in [-BACKGROUND, BACKGROUND], so ``floor(t)`` is exact) and two child references (a flag bit
for leaf / internal plus an index into that table, 2 B each if that fits in 16 bits, else 4 B);
a leaf is 15 x uint8 (15 B). Threshold tests, depth reads and the rest per pixel:
:meth:`Forest.ops_per_pixel`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from .train import PixelSet
from .tree import N_PARTS

__all__ = ["BACKGROUND", "DEFAULT_CANDIDATES", "Forest", "draw_offsets", "masked_depth",
           "depth_feature", "feature_matrix", "train_forest"]

BACKGROUND = 10000          # mm: d() off the ROI and outside the frame
DEFAULT_CANDIDATES = 1500
LEAF_SCALE = 255            # leaf distributions as round(255 * P), uint8
_CHUNK = 2048               # pixel rows per block when computing feature matrices


def draw_offsets(candidates, seed=0, max_offset_mm=1000, unary_prob=0.5):
    """``(candidates, 4)`` int16 ``(u_x, u_y, v_x, v_y)`` in mm: ``u`` and ``v`` uniform over
    the disc of radius ``max_offset_mm``, ``v = 0`` with probability ``unary_prob``. Drawn
    with ``numpy.random.default_rng([seed, 1])``."""
    rng = np.random.default_rng([seed, 1])
    r = max_offset_mm * np.sqrt(rng.random((candidates, 2)))
    a = 2 * np.pi * rng.random((candidates, 2))
    off = np.stack([r[:, 0] * np.cos(a[:, 0]), r[:, 0] * np.sin(a[:, 0]),
                    r[:, 1] * np.cos(a[:, 1]), r[:, 1] * np.sin(a[:, 1])], axis=1)
    off[rng.random(candidates) < unary_prob, 2:] = 0
    return np.rint(off).astype(np.int16)


def masked_depth(frame):
    """``d`` of one frame, int32 (H, W): the depth (mm) on ``roi & depth > 0``, BACKGROUND
    elsewhere."""
    on = frame.roi & (frame.depth > 0)
    return np.where(on, frame.depth.astype(np.int32), BACKGROUND).astype(np.int32)


def _volume(frames):
    """Every frame's ``d`` stacked (F, Hmax, Wmax), padded with BACKGROUND, and the focal
    lengths (F,)."""
    if not frames:
        return np.full((0, 1, 1), BACKGROUND, np.int32), np.zeros(0), np.zeros(0)
    hmax = max(fr.depth.shape[0] for fr in frames)
    wmax = max(fr.depth.shape[1] for fr in frames)
    vol = np.full((len(frames), hmax, wmax), BACKGROUND, dtype=np.int32)
    for i, fr in enumerate(frames):
        h, w = fr.depth.shape
        vol[i, :h, :w] = masked_depth(fr)
    fx = np.array([float(fr.fx) for fr in frames])
    fy = np.array([float(fr.fy) for fr in frames])
    return vol, fx, fy


def _probe(vol, f, y, x, sx, sy, ox, oy):
    """``d`` at ``(x + ox * sx, y + oy * sy)`` rounded to the nearest pixel, BACKGROUND
    outside the frame; ``sx = fx / d(x)``, ``sy = fy / d(x)``. All arguments broadcast."""
    _, h, w = vol.shape
    py = np.floor(y + oy * sy + 0.5).astype(np.int64)
    px = np.floor(x + ox * sx + 0.5).astype(np.int64)
    inside = (py >= 0) & (py < h) & (px >= 0) & (px < w)
    val = vol[f, np.clip(py, 0, h - 1), np.clip(px, 0, w - 1)]
    return np.where(inside, val, BACKGROUND)


def _pixel_terms(vol, fx, fy, f, y, x):
    d0 = vol[f, y, x].astype(np.float64)
    return d0, fx[f] / d0, fy[f] / d0


def depth_feature(frame, y, x, u, v):
    """Shotton's ``f(x; u, v)`` (int32) at pixels ``(y, x)`` of one FrameData, ``u = (u_x,
    u_y)`` and ``v`` in mm (see the module docstring). Arguments broadcast: ``y, x`` of shape
    (n,) with ``u, v`` of shape (2,) give (n,). The pixels are meant to be on the ROI (as
    :func:`golden.train.pixel_set` draws them); off it ``d(x)`` is BACKGROUND too."""
    vol, fx, fy = _volume([frame])
    y = np.asarray(y, dtype=np.int64)
    x = np.asarray(x, dtype=np.int64)
    u = np.asarray(u, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    f = np.zeros_like(y)
    _, sx, sy = _pixel_terms(vol, fx, fy, f, y, x)
    return (_probe(vol, f, y, x, sx, sy, u[..., 0], u[..., 1])
            - _probe(vol, f, y, x, sx, sy, v[..., 0], v[..., 1])).astype(np.int32)


def feature_matrix(ps: PixelSet, offsets, dtype=np.float32):
    """``(len(ps), len(offsets))`` responses of every candidate at every pixel of ``ps``
    (Fortran order, as scikit-learn's splitter reads a column at a time)."""
    off = np.asarray(offsets, dtype=np.float64)
    out = np.empty((len(ps), len(off)), dtype=dtype, order="F")
    vol, fx, fy = _volume(ps.frames)
    unary = (off[:, 2] == 0) & (off[:, 3] == 0)
    cu, cb = np.nonzero(unary)[0], np.nonzero(~unary)[0]
    for r0 in range(0, len(ps), _CHUNK):
        r1 = min(r0 + _CHUNK, len(ps))
        f = ps.f[r0:r1, None].astype(np.int64)
        y = ps.y[r0:r1, None].astype(np.int64)
        x = ps.x[r0:r1, None].astype(np.int64)
        d0, sx, sy = _pixel_terms(vol, fx, fy, f, y, x)
        if len(cu):
            out[r0:r1, cu] = _probe(vol, f, y, x, sx, sy, off[cu, 0], off[cu, 1]) - d0
        if len(cb):
            out[r0:r1, cb] = (_probe(vol, f, y, x, sx, sy, off[cb, 0], off[cb, 1])
                              - _probe(vol, f, y, x, sx, sy, off[cb, 2], off[cb, 3]))
    return out


@dataclass
class _Tree:
    """One tree as the hardware would hold it: per node the candidate index (-1: leaf), the
    int16 threshold, the children, (leaves) the quantised distribution (n_nodes, 15), and the
    depth reached."""

    feature: np.ndarray
    threshold: np.ndarray
    left: np.ndarray
    right: np.ndarray
    leaf: np.ndarray
    depth: int

    @property
    def n_internal(self):
        return int((self.feature >= 0).sum())

    @property
    def n_leaves(self):
        return int((self.feature < 0).sum())


def _convert(est, classes):
    t = est.tree_
    feature = t.feature.astype(np.int64)
    internal = feature >= 0
    feature[~internal] = -1
    thr = np.where(internal, np.floor(t.threshold), 0)
    if np.abs(thr).max(initial=0) > np.iinfo(np.int16).max:
        raise ValueError("a threshold does not fit int16")
    val = t.value[:, 0, :].astype(np.float64)
    tot = val.sum(1, keepdims=True)
    p = val / np.where(tot > 0, tot, 1)
    leaf = np.zeros((t.node_count, N_PARTS), dtype=np.uint8)
    leaf[:, classes - 1] = np.rint(p * LEAF_SCALE).astype(np.uint8)
    leaf[internal] = 0
    return _Tree(feature, thr.astype(np.int16), t.children_left.astype(np.int64),
                 t.children_right.astype(np.int64), leaf, int(t.max_depth))


@dataclass
class Forest:
    """A trained forest: the candidate pool ``offsets`` ((K, 4) int16 mm), the trees in their
    stored form, the fitted scikit-learn estimator (``estimator``) and the training record."""

    offsets: np.ndarray
    trees: list
    estimator: object = None
    training: dict = field(default_factory=dict)

    def _walk(self, ps: PixelSet, count=False):
        """Leaf index per tree ``(trees, n)`` and, with ``count``, the internal nodes visited
        and those of them unary ``(trees, n)``; evaluates only the features on each pixel's
        path, as the hardware would."""
        n = len(ps)
        vol, fx, fy = _volume(ps.frames)
        f = ps.f.astype(np.int64)
        y = ps.y.astype(np.int64)
        x = ps.x.astype(np.int64)
        _, sx, sy = _pixel_terms(vol, fx, fy, f, y, x) if n else (None, None, None)
        off = self.offsets.astype(np.float64)
        unary = (off[:, 2] == 0) & (off[:, 3] == 0)
        leaves = np.zeros((len(self.trees), n), dtype=np.int64)
        visits = np.zeros((len(self.trees), n), dtype=np.int64)
        unary_visits = np.zeros((len(self.trees), n), dtype=np.int64)
        for t, tree in enumerate(self.trees):
            node = np.zeros(n, dtype=np.int64)
            act = np.arange(n)
            while True:
                act = act[tree.feature[node[act]] >= 0]
                if not len(act):
                    break
                nd = node[act]
                k = tree.feature[nd]
                o = off[k]
                fa, ya, xa, sxa, sya = f[act], y[act], x[act], sx[act], sy[act]
                val = (_probe(vol, fa, ya, xa, sxa, sya, o[:, 0], o[:, 1])
                       - _probe(vol, fa, ya, xa, sxa, sya, o[:, 2], o[:, 3]))
                node[act] = np.where(val <= tree.threshold[nd], tree.left[nd], tree.right[nd])
                if count:
                    visits[t, act] += 1
                    unary_visits[t, act] += unary[k]
            leaves[t] = node
        return leaves, visits, unary_visits

    def scores(self, ps: PixelSet):
        """``(n, 15)`` int: the quantised leaf distributions summed over the trees."""
        leaves, _, _ = self._walk(ps)
        s = np.zeros((len(ps), N_PARTS), dtype=np.int64)
        for t, tree in enumerate(self.trees):
            s += tree.leaf[leaves[t]]
        return s

    def predict(self, ps: PixelSet) -> np.ndarray:
        """The part label (1..15, int32) of each pixel of ``ps``, features computed on ps's
        own frames."""
        return (self.scores(ps).argmax(1) + 1).astype(np.int32)

    def memory_report(self) -> dict:
        """Stored size of the model (the layout of the module docstring), summed over trees."""
        per_tree = []
        for tree in self.trees:
            ni, nl = tree.n_internal, tree.n_leaves
            ref_bits = 1 + max(1, math.ceil(math.log2(max(ni, nl, 2))))
            ref_bytes = 2 if ref_bits <= 16 else 4
            node_bytes = 4 * 2 + 2 + 2 * ref_bytes
            leaf_bytes = N_PARTS * 1
            per_tree.append({"internal_nodes": ni, "leaves": nl, "depth": tree.depth,
                             "bytes_per_node": node_bytes, "bytes_per_leaf": leaf_bytes,
                             "bytes": ni * node_bytes + nl * leaf_bytes})
        return {"trees": len(self.trees),
                "internal_nodes": sum(p["internal_nodes"] for p in per_tree),
                "leaves": sum(p["leaves"] for p in per_tree),
                "node_layout": "u,v 4 x int16 + threshold int16 + 2 child refs "
                               "(flag bit + index; 2 B if <= 16 bits else 4 B)",
                "leaf_layout": f"{N_PARTS} x uint8 round(255 * P(part | leaf))",
                "per_tree": per_tree,
                "total_bytes": sum(p["bytes"] for p in per_tree)}

    def memory_bytes(self) -> int:
        return self.memory_report()["total_bytes"]

    def ops_per_pixel(self, ps: PixelSet) -> dict:
        """Mean work per pixel of ``ps``, summed over the trees: nodes visited (the threshold
        tests plus one leaf per tree), depth reads (``d(x)`` once, then 2 per test; a unary
        test's second read is ``d(x)`` again, so ``depth_reads_distinct`` drops it),
        comparisons (threshold tests), leaf reads, and the final 15-way vote."""
        _, visits, unary_visits = self._walk(ps, count=True)
        tests = visits.sum(0)
        uv = unary_visits.sum(0)
        trees = len(self.trees)
        mean = lambda a: float(np.mean(a)) if len(a) else 0.0  # noqa: E731
        return {"pixels": len(ps), "trees": trees,
                "nodes_visited": mean(tests) + trees,
                "internal_nodes_visited": mean(tests),
                "max_internal_nodes_visited": int(tests.max(initial=0)),
                "depth_reads": 2 * mean(tests) + 1,
                "depth_reads_distinct": 2 * mean(tests) - mean(uv) + 1,
                "comparisons": mean(tests),
                "reciprocals": 1,
                "multiplies": 4 * mean(tests),
                "leaf_reads": trees,
                "vote_adds": N_PARTS * (trees - 1),
                "vote_comparisons": N_PARTS - 1}

    def describe(self) -> dict:
        return dict(self.training)


def train_forest(ps: PixelSet, trees=3, max_depth=20, candidates=DEFAULT_CANDIDATES, seed=0,
                 log=None, kind="extra", max_features=1 / 3, bootstrap=False,
                 max_offset_mm=1000, unary_prob=0.5, n_jobs=1) -> Forest:
    """Fit a ``trees``-tree forest of depth at most ``max_depth`` on ``ps`` over a pool of
    ``candidates`` random (u, v) pairs (all seeded by ``seed``). ``kind``: "extra"
    (ExtraTreesClassifier, one random threshold per drawn feature) or "random"
    (RandomForestClassifier, the best threshold); ``max_features``, ``bootstrap`` as
    scikit-learn's (a float is a fraction of the pool). The feature matrix takes
    ``4 * len(ps) * candidates`` bytes (float32; ~2 GB for the paper preset's 330k pixels at
    the default 1500). ``log(str)`` gets a few progress lines.

    The defaults (1500 candidates, extra trees, a third of the pool per split, no bootstrap)
    scored best (with 1000 candidates and all of them per split, within the seed-to-seed
    spread, and faster) on a validation split of the paper preset's training clips (subjects
    S04 and S06 held out), among 500/1000/1500 candidates, random/extra trees, sqrt/100/300/
    500/all candidates per split, with and without bootstrap."""
    from sklearn.ensemble import ExtraTreesClassifier, RandomForestClassifier

    if len(ps) == 0:
        raise ValueError("no training pixels")
    if kind not in ("random", "extra"):
        raise ValueError(f"kind must be 'random' or 'extra', not {kind!r}")
    say = log or (lambda s: None)
    t0 = time.perf_counter()
    offsets = draw_offsets(candidates, seed, max_offset_mm, unary_prob)
    X = feature_matrix(ps, offsets)
    t1 = time.perf_counter()
    say(f"features: {X.shape[0]} pixels x {X.shape[1]} candidates, "
        f"{X.nbytes / 2**20:.0f} MiB, {t1 - t0:.1f} s")
    cls = RandomForestClassifier if kind == "random" else ExtraTreesClassifier
    est = cls(n_estimators=trees, criterion="entropy", max_depth=max_depth,
              max_features=max_features, bootstrap=bootstrap, class_weight="balanced",
              random_state=seed, n_jobs=n_jobs)
    est.fit(X, ps.label)
    del X
    t2 = time.perf_counter()
    classes = est.classes_.astype(np.int64)
    forest = Forest(offsets, [_convert(e, classes) for e in est.estimators_], est)
    mem = forest.memory_report()
    say(f"fit: {mem['internal_nodes']} internal nodes, {mem['leaves']} leaves, "
        f"{mem['total_bytes']} B, {t2 - t1:.1f} s")
    forest.training = {"trees": trees, "max_depth": max_depth, "candidates": candidates,
                       "seed": seed, "kind": kind, "max_features": max_features,
                       "bootstrap": bootstrap, "max_offset_mm": max_offset_mm,
                       "unary_prob": unary_prob, "unary_candidates": int(
                           ((offsets[:, 2] == 0) & (offsets[:, 3] == 0)).sum()),
                       "background_mm": BACKGROUND,
                       "pixels": int(len(ps)), "frames": len(ps.frames),
                       "depth_reached": max(t.depth for t in forest.trees),
                       "feature_seconds": round(t1 - t0, 1), "fit_seconds": round(t2 - t1, 1),
                       "seconds": round(t2 - t0, 1)}
    return forest
