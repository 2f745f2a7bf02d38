"""``pcnnpose train`` and ``pcnnpose eval --task parts`` (docs/parts.md).

* Frames: each clip's scored frames (from ``meta["lead_in"]`` on: 10 per paper-preset clip,
  1200 training / 300 test frames), the clip's split from its meta (test subjects are not in the
  training split).
* ROI: by default the ground-truth person pixels with a valid depth, so the figures are those of
  the classifier alone, as in the paper (its frames were labelled by hand); ``roi="detected"``
  runs the golden PCNN + detection first and classifies its mask (then truth pixels the mask
  misses count as wrong, and mask pixels off the person are not scored).
* Per-part accuracy: the fraction of a part's true pixels given that part; ``mean``: over the
  15 parts; ``confusion[i][j]``: pixels of true part i+1 labelled j+1 (0 = not labelled, only
  with the detected ROI, in column 0 of ``confusion_unlabelled``).
* Baseline (``baseline=True``): the Shotton-style forest of ``golden.forest`` trained on the
  same training pixels and scored on the same test pixels.
"""

from __future__ import annotations

import time

import numpy as np

from golden.params import DEFAULT
from golden.train import FrameData, pixel_set
from golden.tree import MAX_LAYERS, N_PARTS, PART_NAMES, Model, classify, steps_per_pixel

__all__ = ["TRAIN_PER_FRAME", "part_frames", "train_model", "parts_eval", "confusion_json",
           "model_memory", "layer_sweep"]

#: Training pixels drawn per frame (seeded): ~330k over the paper preset's 1200 frames.
TRAIN_PER_FRAME = 300


def part_frames(clips, roi="truth", params=None, dp=None, progress=False):
    """:class:`golden.train.FrameData` of the scored frames of ``clips`` [(path, Clip)]."""
    from golden.params import DEFAULT, DETECT_DEFAULT
    params = DEFAULT if params is None else params
    out = []
    it = clips
    if progress:
        from tqdm import tqdm
        it = tqdm(clips, desc=f"frames ({roi} ROI)", unit="clip")
    for path, clip in it:
        if clip.parts is None:
            raise ValueError(f"{path} has no body-part ground truth (parts map)")
        if clip.depth.shape[1:] != (params.height, params.width):
            raise ValueError(f"{path} has frames {clip.depth.shape[2]}x{clip.depth.shape[1]}, "
                             f"parameters say {params.width}x{params.height}")
        lead = int(clip.meta.get("lead_in", 0))
        masks = None
        if roi == "detected":
            from golden.select import detect_clip

            from .evaluate import clip_detect_params
            cdp = clip_detect_params(clip, DETECT_DEFAULT if dp is None else dp)
            masks = [s.mask for s in detect_clip(clip.depth, params, cdp)]
        elif roi != "truth":
            raise ValueError(f"roi must be 'truth' or 'detected', not {roi!r}")
        for k in range(max(lead, 1 if roi == "detected" else 0), clip.frames):
            truth = clip.person[k] & (clip.depth[k] > 0)
            out.append(FrameData(clip.depth[k], clip.parts[k],
                                 truth if masks is None else masks[k],
                                 clip.intrinsics.fx, clip.intrinsics.fy))
    return out


def train_model(frames, layers=MAX_LAYERS, seed=0, per_frame=TRAIN_PER_FRAME, log=None,
                progress=None):
    ps = pixel_set(frames, per_frame=per_frame, seed=seed)
    from golden.train import train
    model = train(ps, layers=layers, log=log, progress=progress)
    model.training.update({"seed": seed, "per_frame": per_frame})
    return model


def _score(truth_parts, pred, conf):
    np.add.at(conf, (truth_parts, pred), 1)


def confusion_json(conf):
    """Figures from a (16, 16) count matrix (row: truth 0..15, column: label 0..15)."""
    rows = conf[1:, :]
    tot = rows.sum(1)
    acc = np.where(tot > 0, rows[np.arange(N_PARTS), np.arange(1, N_PARTS + 1)]
                   / np.where(tot > 0, tot, 1), np.nan)
    per = {name: (None if np.isnan(a) else round(float(a), 4))
           for name, a in zip(PART_NAMES, acc)}
    valid = acc[~np.isnan(acc)]
    return {"per_part": per, "mean": round(float(valid.mean()), 4) if valid.size else None,
            "pixel_accuracy": round(float(rows[:, 1:].trace() / max(1, tot.sum())), 4),
            "confusion": rows[:, 1:].astype(int).tolist(),
            "unlabelled": rows[:, 0].astype(int).tolist(), "pixels": int(tot.sum())}


def model_memory(model: Model, width=DEFAULT.width):
    """Bits the hardware holds for a model at a frame ``width`` (the geometry ROM's row offsets
    are multiples of it): the leaf ROM, the per-scale bin geometry and threshold ROMs
    (``hw/parts.py``), beside the per-pixel work."""
    from golden.features import SCALES
    from hw.parts import _geom_layout
    L = model.n_layers
    leaf_bits = 4 ** L * 12
    geom_bits = SCALES * (2 * L + 1) * _geom_layout(width).size
    thr_bits = SCALES * L * 3 * 32
    return {"leaf_rom_bits": leaf_bits, "geometry_rom_bits": geom_bits,
            "threshold_rom_bits": thr_bits, "total_bytes": (leaf_bits + geom_bits + thr_bits) // 8,
            "leaves": 4 ** L,
            "ops_per_pixel": {"layers": L, "table_reads": 4 * steps_per_pixel(L),
                              "rom_lookups": 1, "compares": 3 * L,
                              "nodes_visited": 4 * L}}


def parts_eval(train_frames, test_frames, model: Model, baseline=False, seed=0, log=print,
               test_ps=None, per_frame=TRAIN_PER_FRAME):
    """Figures of ``model`` on ``test_frames`` (and of the forest baseline, trained on at most
    ``per_frame`` pixels of each of ``train_frames``, drawn with ``seed``: the tree's
    training pixels when these are the tree's training frames and settings)."""
    t0 = time.perf_counter()
    conf = np.zeros((N_PARTS + 1, N_PARTS + 1), dtype=np.int64)
    for fr in test_frames:
        tab = model.tables(fr.fx, fr.fy)
        res = classify(fr.depth, fr.roi, tab)
        truth = (fr.parts > 0) & (fr.depth > 0)
        _score(fr.parts[truth], res.part[truth], conf)
    out = confusion_json(conf)
    out["frames"] = len(test_frames)
    out["layers"] = model.n_layers
    out["memory"] = model_memory(model)
    out["seconds"] = round(time.perf_counter() - t0, 1)
    if baseline:
        from golden.forest import train_forest
        if log:
            log("baseline: training the Shotton-style forest on the same training pixels")
        ps = pixel_set(train_frames, per_frame=per_frame, seed=seed)
        forest = train_forest(ps, seed=seed)
        tp = test_ps if test_ps is not None else pixel_set(test_frames, per_frame=None)
        pred = forest.predict(tp)
        fconf = np.zeros_like(conf)
        _score(tp.label, pred, fconf)
        b = confusion_json(fconf)
        b["training_pixels"] = int(len(ps))
        b["memory"] = forest.memory_report()
        b["ops_per_pixel"] = forest.ops_per_pixel(tp)
        b["forest"] = forest.describe()
        out["baseline"] = b
    return out


def layer_sweep(train_frames, test_frames, model: Model, seed=0, per_frame=TRAIN_PER_FRAME):
    """Fig. 7: for L = 1 .. the model's layers, the tree of its first L layers (leaves
    re-counted on the training pixels) scored on the test frames."""
    from golden.features import layer_index
    from golden.train import bin_responses, leaves
    ps = pixel_set(train_frames, per_frame=per_frame, seed=seed)
    bins = model.bins()
    n_x, N, A = bin_responses(ps, bins)
    node = np.zeros(len(ps), dtype=np.int64)
    rows = []
    for L in range(1, model.n_layers + 1):
        layer = model.layers[L - 1]
        j1, j2 = 2 * (L - 1), 2 * (L - 1) + 1
        node = node * 4 + layer_index(layer.kind, layer.thresholds, n_x, (N[j1], N[j2]),
                                      (A[j1], A[j2]))
        parts, weights, _ = leaves(node, ps.label.astype(np.int64), L)
        sub = Model(model.layers[:L], parts, weights)
        r = parts_eval(None, test_frames, sub, log=None)
        rows.append({"layers": L, "mean_accuracy": r["mean"], "error": round(1 - r["mean"], 4),
                     "pixel_accuracy": r["pixel_accuracy"], "nodes_visited": 4 * L,
                     "leaves": 4 ** L})
    return rows


def plots(out_dir, sweep, result):
    """The paper's Fig. 7 (error and cost against layers) and Fig. 8 (per-part accuracy, ours
    against the baseline) as PNGs; returns the paths."""
    from pathlib import Path

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    L = [r["layers"] for r in sweep]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(L, [100 * r["error"] for r in sweep], "o-", color="tab:red",
            label="error (1 - mean per-part accuracy)")
    ax.set_xlabel("tree layers")
    ax.set_ylabel("error, %", color="tab:red")
    ax2 = ax.twinx()
    ax2.semilogy(L, [r["nodes_visited"] for r in sweep], "s-", color="tab:blue",
                 label="nodes visited (4 per layer)")
    ax2.semilogy(L, [r["leaves"] for r in sweep], "^--", color="tab:gray",
                 label="leaves (templates to match)")
    ax2.set_ylabel("computing cost", color="tab:blue")
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, loc="upper center", fontsize=8)
    ax.set_title("Fig. 7: error and computing cost against tree layers")
    fig.tight_layout()
    p = out / "fig7_layers.png"
    fig.savefig(p, dpi=120)
    plt.close(fig)
    paths.append(p)
    fig, ax = plt.subplots(figsize=(9, 4))
    x = np.arange(N_PARTS)
    ours = [result["per_part"][n] or 0 for n in PART_NAMES]
    ax.bar(x - 0.2, [100 * v for v in ours], 0.4, label=f"hierarchical tree, "
           f"{result['layers']} layers")
    if "baseline" in result:
        base = [result["baseline"]["per_part"][n] or 0 for n in PART_NAMES]
        ax.bar(x + 0.2, [100 * v for v in base], 0.4, label="forest baseline (3 trees, depth 20)")
    ax.set_xticks(x)
    ax.set_xticklabels(PART_NAMES, rotation=45, ha="right", fontsize=8)
    ax.set_ylabel("per-part accuracy, %")
    ax.set_title("Fig. 8: per-part accuracy on the test subjects")
    ax.legend(fontsize=8)
    fig.tight_layout()
    p = out / "fig8_parts.png"
    fig.savefig(p, dpi=120)
    plt.close(fig)
    paths.append(p)
    return paths
