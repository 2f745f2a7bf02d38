"""Offline training of the body-part tree (DESIGN.md 3.4; paper section III.A), reproducible
from a seed.

Layer by layer (one bin pair, quantiser and thresholds per layer, shared by all its nodes, as in
the paper) the choice that maximises the information gain of the node index over the training
pixels. Pixels are weighted by ``1 / N_b`` (the paper's eq. 7 normalises each part by its pixel
count, so the small parts, hands and feet, count as much as the torso). Candidates:

* ``sil``: each candidate bin with each of ``SIL_THRESHOLDS`` alone first; the best
  ``SIL_KEEP`` (bin, threshold) pairs are then tried two by two.
* ``depth``: every pair of equal-size candidate bins, thresholds at the 25/50/75 % points of
  their difference over the training pixels, and two symmetric sets.

Leaves: ``N_b(n)`` counted over the training pixels; an empty leaf takes its parent's counts.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from .features import (
    CANDIDATES,
    Layer,
    bin_geometry,
    box_sums,
    layer_index,
    nearness,
    sat,
    scale_bucket,
)
from .params import DEFAULT, PcnnParams
from .tree import MAX_LAYERS, N_PARTS, WEIGHT_BITS, Model

__all__ = ["FrameData", "PixelSet", "pixel_set", "bin_responses", "train", "leaves",
           "SIL_THRESHOLDS", "SIL_KEEP"]

SIL_THRESHOLDS = (1, 2, 4, 8, 16, 32, 64, 100)
SIL_KEEP = 12


@dataclass
class FrameData:
    """One labelled frame: camera depth, ground-truth part map (0 = not the person), the ROI
    the features see (the truth person mask with a valid depth when training) and the focal
    lengths."""

    depth: np.ndarray
    parts: np.ndarray
    roi: np.ndarray
    fx: float
    fy: float


@dataclass
class PixelSet:
    """Sampled ROI pixels: frame index ``f``, position ``(y, x)``, true part ``label``
    (1..15)."""

    frames: list
    f: np.ndarray
    y: np.ndarray
    x: np.ndarray
    label: np.ndarray

    def __len__(self):
        return len(self.f)


def pixel_set(frames, per_frame=None, seed=0):
    """ROI pixels with a part label, at most ``per_frame`` of each frame (None: all), drawn
    with ``numpy.random.default_rng([seed, frame index])``."""
    fs, ys, xs, ls = [], [], [], []
    for i, fr in enumerate(frames):
        ok = fr.roi & (fr.parts > 0) & (fr.depth > 0)
        y, x = np.nonzero(ok)
        if per_frame is not None and len(y) > per_frame:
            pick = np.sort(np.random.default_rng([seed, i]).choice(len(y), per_frame,
                                                                   replace=False))
            y, x = y[pick], x[pick]
        fs.append(np.full(len(y), i, dtype=np.int32))
        ys.append(y.astype(np.int32))
        xs.append(x.astype(np.int32))
        ls.append(fr.parts[y, x].astype(np.int32))
    cat = lambda a: np.concatenate(a) if a else np.zeros(0, np.int32)  # noqa: E731
    return PixelSet(list(frames), cat(fs), cat(ys), cat(xs), cat(ls))


def bin_responses(ps: PixelSet, bins, params: PcnnParams = DEFAULT):
    """``(n_x, N, A)``: each pixel's nearness, and for each bin its sum (bins x pixels) and
    area at the pixel's frame scale, exactly as the hardware computes them."""
    nb = len(bins)
    n_x = np.zeros(len(ps), dtype=np.int64)
    N = np.zeros((nb, len(ps)), dtype=np.int64)
    A = np.zeros((nb, len(ps)), dtype=np.int64)
    for i, fr in enumerate(ps.frames):
        sel = np.nonzero(ps.f == i)[0]
        if not len(sel):
            continue
        n = nearness(fr.depth, fr.roi, params)
        k = scale_bucket(n)
        I = sat(n)
        ys, xs = ps.y[sel], ps.x[sel]
        n_x[sel] = n[ys, xs]
        for j, b in enumerate(bins):
            g = bin_geometry(b, k, fr.fx, fr.fy, params)
            N[j, sel] = box_sums(I, ys, xs, g)
            A[j, sel] = g[4]
    return n_x, N, A


def _node_entropy(node, label, w, n_nodes):
    """Per node, the weighted entropy of ``label`` among its pixels (nats x node weight)."""
    h = np.bincount(node * (N_PARTS + 1) + label, weights=w,
                    minlength=n_nodes * (N_PARTS + 1)).reshape(n_nodes, N_PARTS + 1)
    tot = h.sum(1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        p = np.where(h > 0, h / np.where(tot > 0, tot, 1), 1.0)
        return -(h * np.log(p)).sum(1)


def _sil_bit(n_x, N, A, t):
    return (N < (n_x - t) * A).astype(np.int64)


def _depth_thresholds(N1, N2, A):
    """Threshold triples to try for a depth pair: quartiles of the mean difference, and two
    symmetric sets."""
    q = np.percentile((N1 - N2) / A, [25, 50, 75])
    out = []
    for ts in (tuple(int(round(v)) for v in q), (-2, 0, 2), (-6, 0, 6)):
        ts = sorted(set(max(-255, min(255, t)) for t in ts))
        while len(ts) < 3:
            ts.append(ts[-1] + 1)
        ts = tuple(ts)
        if ts not in out:
            out.append(ts)
    return out


def train(ps: PixelSet, layers=MAX_LAYERS, params: PcnnParams = DEFAULT, bins=CANDIDATES,
          progress=None, log=None, per_node=False):
    """Train an ``layers``-layer tree on ``ps``. ``progress(layer, layers)`` is called per layer;
    ``log(str)`` gets one line per layer."""
    if not 1 <= layers <= MAX_LAYERS:
        raise ValueError(f"layers must be 1..{MAX_LAYERS}, not {layers}")
    if len(ps) == 0:
        raise ValueError("no training pixels")
    t0 = time.perf_counter()
    n_x, N, A = bin_responses(ps, bins, params)
    label = ps.label.astype(np.int64)
    cnt = np.bincount(label, minlength=N_PARTS + 1).astype(np.float64)
    w = 1.0 / np.where(cnt > 0, cnt, 1)[label]
    node = np.zeros(len(ps), dtype=np.int64)
    chosen, history = [], []
    by_size = {}
    index = {b: j for j, b in enumerate(bins)}
    for j, b in enumerate(bins):
        by_size.setdefault(b.size, []).append(j)
    for li in range(layers):
        n_nodes = 4 ** li
        base = _node_entropy(node, label, w, n_nodes)
        cands = []
        singles = []
        for j in range(len(bins)):
            for t in SIL_THRESHOLDS:
                b1 = _sil_bit(n_x, N[j], A[j], t)
                singles.append((_node_entropy(node * 2 + b1, label, w, n_nodes * 2).sum(), j, t))
        singles.sort()
        keep = []
        for _, j, t in singles:
            if all(j != k for k, _ in keep):
                keep.append((j, t))
            if len(keep) == SIL_KEEP:
                break
        for a in range(len(keep)):
            for c in range(a + 1, len(keep)):
                (j1, t1), (j2, t2) = keep[a], keep[c]
                cands.append(Layer("sil", (bins[j1], bins[j2]), (t1, t2)))
        for group in by_size.values():
            for a in range(len(group)):
                for c in range(a + 1, len(group)):
                    j1, j2 = group[a], group[c]
                    for ts in _depth_thresholds(N[j1], N[j2], A[j1]):
                        cands.append(Layer("depth", (bins[j1], bins[j2]), ts))

        def index_of(layer):
            j1, j2 = (index[b] for b in layer.bins)
            return layer_index(layer.kind, layer.thresholds, n_x, (N[j1], N[j2]), (A[j1], A[j2]))

        # Entropy left per node for every candidate: the shared choice minimises the sum,
        # the per-node choice (option) each node's own.
        ent = np.stack([_node_entropy(node * 4 + index_of(c), label, w, n_nodes * 4)
                        .reshape(n_nodes, 4).sum(1) for c in cands])
        if per_node:
            pick = ent.argmin(0)
            e = float(ent[pick, np.arange(n_nodes)].sum())
            layer_nodes = [cands[c] for c in pick]
            h = np.zeros_like(node)
            for c in np.unique(pick):
                sel = pick[node] == c
                h[sel] = index_of(cands[c])[sel]
            chosen.append(layer_nodes)
            layer = max(set(layer_nodes), key=layer_nodes.count)   # the commonest, for the log
        else:
            c = int(ent.sum(1).argmin())
            e = float(ent[c].sum())
            layer = cands[c]
            h = index_of(layer)
            chosen.append(layer)
        node = node * 4 + h
        total_w = float(w.sum())
        history.append({"layer": li + 1, "kind": layer.kind,
                        "bins": [b.name for b in layer.bins],
                        "thresholds": list(layer.thresholds),
                        "gain_nats": round((float(base.sum()) - e) / total_w, 4),
                        "entropy_nats": round(e / total_w, 4)})
        if per_node:
            history[-1]["distinct_choices"] = len(set(chosen[-1]))
        if log:
            hst = history[-1]
            log(f"layer {li + 1}: {hst['kind']} {hst['bins']} {hst['thresholds']} "
                f"gain {hst['gain_nats']:.3f} nats, left {hst['entropy_nats']:.3f}")
        if progress:
            progress(li + 1, layers)
    parts, weights, counts = leaves(node, label, layers)
    training = {"pixels": int(len(ps)), "frames": len(ps.frames), "layers": history,
                "leaves_empty": int((counts.sum(1) == 0).sum()),
                "seconds": round(time.perf_counter() - t0, 1)}
    if per_node:
        return chosen, node, parts, weights, training
    return Model(chosen, parts, weights, training)


def leaves(leaf, label, layers):
    """``(parts, weights, counts)`` of a tree's leaves from the training pixels' leaf
    addresses: ``counts[n, b] = N_b(n)``; an empty leaf inherits its parent's counts."""
    n_leaves = 4 ** layers
    counts = np.bincount(leaf * (N_PARTS + 1) + label,
                         minlength=n_leaves * (N_PARTS + 1)).reshape(n_leaves, N_PARTS + 1)
    counts = counts[:, 1:].astype(np.float64)
    filled = counts.copy()
    level = counts
    for up in range(1, layers + 1):
        parent = level.reshape(-1, 4, N_PARTS).sum(1)        # counts one layer up
        rep = np.repeat(parent, 4 ** up, axis=0)
        empty = filled.sum(1) == 0
        filled[empty] = rep[empty]
        level = parent
    nb = counts.sum(0)
    prob = filled / np.where(nb > 0, nb, 1)                    # P(b|n) = N_b(n) / N_b
    part = prob.argmax(1) + 1
    tot = prob.sum(1)
    share = np.where(tot > 0, prob.max(1) / np.where(tot > 0, tot, 1), 0)
    weights = np.clip(np.round(share * ((1 << WEIGHT_BITS) - 1)), 0, (1 << WEIGHT_BITS) - 1)
    return part.astype(np.uint8), weights.astype(np.uint8), counts
