"""Golden body-part stage: feature bins, the tree model file, training (docs/parts.md)."""

import json

import numpy as np
import pytest

from golden.features import (
    CANDIDATES,
    SCALES,
    Bin,
    Layer,
    bin_geometry,
    box_sums,
    bucket_depth_mm,
    nearness,
    nominal_focal,
    sat,
    scale_bucket,
)
from golden.params import DEFAULT
from golden.train import FrameData, bin_responses, leaves, pixel_set, train
from golden.tree import (
    PIPE_CYCLES,
    READ_AHEAD,
    SCAN_QUEUE,
    Model,
    ModelError,
    classify,
    default_model_path,
    parts_cycles,
    scan_cycles,
)


def brute_box(n, y, x, geom):
    """Sum of ``n`` over the box ``geom`` at (y, x), pixels outside the frame counting 0."""
    x0, x1, y0, y1 = geom[:4]
    h, w = n.shape
    tot = 0
    for yy in range(y + y0, y + y1 + 1):
        for xx in range(x + x0, x + x1 + 1):
            if 0 <= yy < h and 0 <= xx < w:
                tot += int(n[yy, xx])
    return tot


def test_box_sums_match_brute_force_across_the_frame_edges():
    rng = np.random.default_rng(0)
    n = rng.integers(0, 256, (13, 17))
    I = sat(n)
    for _ in range(300):
        x0, y0 = rng.integers(-30, 20, 2)
        geom = (x0, x0 + rng.integers(0, 25), y0, y0 + rng.integers(0, 25))
        y, x = rng.integers(0, 13), rng.integers(0, 17)
        assert box_sums(I, [y], [x], geom)[0] == brute_box(n, y, x, geom)


def test_nearness_is_the_stimulus_on_the_roi_only():
    depth = np.array([[0, 1000, 2000], [3000, 500, 9000]], np.uint16)
    mask = np.array([[1, 1, 0], [1, 1, 1]], bool)
    n = nearness(depth, mask)
    # stimulus: 255 - (d - 500) >> 5, at least 1; invalid 0
    assert n.tolist() == [[0, 255 - 15, 0], [255 - 78, 255, 1]]


def test_scale_bucket_is_the_mean_nearness_over_four():
    n = np.zeros((4, 4), np.int32)
    assert scale_bucket(n) is None
    n[0, :3] = (100, 101, 110)          # mean 103.67 -> 103 -> bucket 25
    assert scale_bucket(n) == 25
    n[:] = 255
    assert scale_bucket(n) == SCALES - 1
    # the bucket's depth: nearness 4k + 1.5 back to mm (>= 1 m)
    assert bucket_depth_mm(25) == 500 + 32 * (255 - 101.5)
    assert bucket_depth_mm(SCALES - 1) == 1000


def test_bins_scale_with_the_inverse_of_depth():
    fx, fy = nominal_focal()
    b = Bin(0, -300, 100, 100)
    near, far = 50, 36                   # ~2 m and ~4 m
    g2, g4 = bin_geometry(b, near, fx, fy), bin_geometry(b, far, fx, fy)
    z2, z4 = bucket_depth_mm(near), bucket_depth_mm(far)
    # centre and half size are rounded separately: within a pixel of -400 mm * f / z
    assert abs(g2[2] + 400 * fy / z2) <= 1 and abs(g4[2] + 400 * fy / z4) <= 1
    assert g2[3] - g2[2] == 2 * round(100 * fy / z2)
    assert g2[4] > 3 * g4[4]             # area ~ (z4 / z2) ** 2
    assert bin_geometry(Bin(0, 0, 0, 0), 10, fx, fy) == (0, 0, 0, 0, 1)


def random_model(layers, rng, sizes=(90, 90)):
    """A model with alternating ``sil`` and ``depth`` layers and random leaves."""
    same = [c for c in CANDIDATES if c.size == sizes]
    out = []
    for li in range(layers):
        if li % 2 == 0:
            a, b = rng.choice(len(CANDIDATES), 2, replace=False)
            out.append(Layer("sil", (CANDIDATES[a], CANDIDATES[b]),
                             (int(rng.integers(-3, 20)), int(rng.integers(-3, 40)))))
        else:
            a, b = rng.choice(len(same), 2, replace=False)
            t = sorted(int(v) for v in rng.choice(np.arange(-20, 20), 3, replace=False))
            out.append(Layer("depth", (same[a], same[b]), tuple(t)))
    n = 4 ** layers
    return Model(out, rng.integers(1, 16, n), rng.integers(0, 256, n))


def blob_frame(rng, h=144, w=176, z=3000):
    """A person-like blob (two stacked ellipses) of random depth texture."""
    yy, xx = np.mgrid[:h, :w]
    cx = rng.integers(60, 110)
    head = ((yy - 30) / 12) ** 2 + ((xx - cx) / 9) ** 2 < 1
    body = ((yy - 85) / 50) ** 2 + ((xx - cx) / 22) ** 2 < 1
    mask = head | body
    depth = np.where(mask, z + rng.integers(-150, 150, (h, w)), 0).astype(np.uint16)
    parts = np.where(head, 1, np.where(body & (yy < 85), 3, np.where(body, 10, 0)))
    return FrameData(depth, parts.astype(np.uint8), mask, *nominal_focal())


def test_classify_equals_the_training_form_of_the_rule():
    """The hardware's comparisons (thresholds x area, n(x) * A) give the same node indices as
    training's (``bin_responses`` + the per-kind rule): the trained model is the run model."""
    rng = np.random.default_rng(3)
    model = random_model(4, rng)
    frames = [blob_frame(rng) for _ in range(3)]
    ps = pixel_set(frames)
    n_x, N, A = bin_responses(ps, model.bins())
    node = np.zeros(len(ps), np.int64)
    for li, layer in enumerate(model.layers):
        j1, j2 = 2 * li, 2 * li + 1
        if layer.kind == "sil":
            t1, t2 = layer.thresholds
            h = ((N[j1] < (n_x - t1) * A[j1]).astype(np.int64) << 1) | (N[j2] < (n_x - t2)
                                                                         * A[j2])
        else:
            h = sum((N[j1] - N[j2] > t * A[j1]).astype(np.int64) for t in layer.thresholds)
        node = node * 4 + h
    leaf = np.concatenate([classify(f.depth, f.roi, model.tables(f.fx, f.fy)).leaf[
        ps.y[ps.f == i], ps.x[ps.f == i]] for i, f in enumerate(frames)])
    assert np.array_equal(leaf, node)
    assert len(np.unique(node)) > 20


def test_leaves_follow_eq7_and_empty_leaves_take_their_parent():
    # one layer: leaf 0 has 8 of part 3 (of 80) and 1 of part 1 (of 2): P(1|0) = 1/2 wins
    leaf = np.array([0] * 8 + [0] + [1] * 72 + [1] + [2] * 0, np.int64)
    label = np.array([3] * 8 + [1] + [3] * 72 + [1], np.int64)
    parts, weights, counts = leaves(leaf, label, 1)
    assert parts[0] == 1 and parts[1] == 3
    assert counts[0, 0] == 1 and counts[0, 2] == 8
    # leaves 2, 3 are empty: their parent is the root (all pixels): P(1) = 1, P(3) = 1
    assert parts[2] in (1, 3) and parts[3] == parts[2]
    share = (1 / 2) / (1 / 2 + 8 / 80)
    assert weights[0] == round(255 * share)


def test_model_file_round_trip_and_bad_files(tmp_path):
    model = random_model(3, np.random.default_rng(1))
    p = model.save(tmp_path / "m.json")
    back = Model.load(p)
    assert back.layers == model.layers
    assert np.array_equal(back.parts, model.parts) and np.array_equal(back.weights,
                                                                      model.weights)
    with pytest.raises(ModelError, match="no such model"):
        Model.load(tmp_path / "missing.json")
    (tmp_path / "junk.json").write_text("{not json")
    with pytest.raises(ModelError, match="not JSON"):
        Model.load(tmp_path / "junk.json")
    obj = json.loads(p.read_text())
    obj["parts"] = obj["parts"][:-1]
    (tmp_path / "short.json").write_text(json.dumps(obj))
    with pytest.raises(ModelError, match="leaves"):
        Model.load(tmp_path / "short.json")
    obj = json.loads(p.read_text())
    obj["layers"][1]["thresholds"] = [5, 1, 3]
    (tmp_path / "thr.json").write_text(json.dumps(obj))
    with pytest.raises(ModelError, match="increasing"):
        Model.load(tmp_path / "thr.json")
    (tmp_path / "other.json").write_text(json.dumps({"format": "something"}))
    with pytest.raises(ModelError, match="not a pcnnpose-parts-tree"):
        Model.load(tmp_path / "other.json")


def test_the_shipped_model_loads_and_has_six_layers():
    m = Model.load(default_model_path())
    assert m.n_layers == 6 and m.training["pixels"] > 100_000
    assert m.training["seed"] == 0


def test_training_learns_a_separable_toy_body_and_is_reproducible():
    """Head, upper and lower body of a blob: two layers separate them well; the same seed gives
    the same model."""
    rng = np.random.default_rng(7)
    frames = [blob_frame(rng) for _ in range(6)]
    test = [blob_frame(rng) for _ in range(2)]
    ps = pixel_set(frames, per_frame=400, seed=1)
    m = train(ps, layers=2)
    m2 = train(pixel_set(frames, per_frame=400, seed=1), layers=2)
    assert m.layers == m2.layers and np.array_equal(m.parts, m2.parts)
    ok = tot = 0
    for f in test:
        r = classify(f.depth, f.roi, m.tables(f.fx, f.fy))
        ok += int((r.part[f.roi] == f.parts[f.roi]).sum())
        tot += int(f.roi.sum())
    assert ok / tot > 0.9


def _scan_by_cycles(box, steps, queue):
    """The part stage's scan and stepper written out cycle by cycle, as the hardware's
    registers move (``hw.parts.Parts``): the ROI map's read pipeline (R1, R2, Q), the queue,
    the stepper, the results in flight. Returns the busy cycles before the one that finds the
    scan done."""
    seq = [bool(v) for v in np.asarray(box, bool).ravel()]
    pos, pipe, q, stepping, j = 0, [None] * READ_AHEAD, 0, False, 0
    results, c = [], 0
    while True:
        c += 1
        seen = pipe[-1] is True
        last = stepping and j == steps - 1
        want = (not stepping or last) and q > 0
        move = not seen or q < queue
        if (pos == len(seq) and all(v is None for v in pipe) and q == 0 and not stepping
                and all(r <= c for r in results)):
            return c - 1
        if stepping:
            if last:
                results.append(c + PIPE_CYCLES)
            j += 1
        if want:
            q, stepping, j = q - 1, True, 0
        elif last:
            stepping = False
        if move:
            q += seen
            pipe = [seq[pos] if pos < len(seq) else None] + pipe[:-1]
            pos = min(pos + 1, len(seq))


def test_parts_cycles_counts_the_schedule():
    """The cycle model against a cycle-by-cycle transcription of the scan: one pixel, a run
    that the stepper sets the pace of, a long tail that the scan does, and random boxes
    (sparse, dense, runs and gaps) at several step counts, where the queue's depth shows."""
    res = classify(np.zeros((144, 176), np.uint16), np.zeros((144, 176), bool),
                   Model.load().tables(*nominal_focal()))
    assert res.bucket is None and parts_cycles(res, 6) == DEFAULT.pixels + 16
    s = 13
    assert scan_cycles([1], s) == READ_AHEAD + 2 + s + PIPE_CYCLES - 1
    assert scan_cycles([1] * 50, s) == READ_AHEAD + 2 + 50 * s + PIPE_CYCLES - 1
    assert scan_cycles([1] + [0] * 60, s) == READ_AHEAD + 1 + 61 - 1
    rng = np.random.default_rng(7)
    depth_seen = 0
    for trial in range(80):
        steps = int(rng.choice([3, 5, 13]))
        if trial % 2:       # scattered pixels
            n = int(rng.integers(1, 400))
            box = rng.random(n) < rng.choice([0.1, 0.5, 0.9])
            box[int(rng.integers(0, n))] = True
        else:               # rows: a run of ROI pixels, then a gap (a limb, the space beside it)
            box = np.concatenate([np.r_[np.ones(int(rng.integers(1, 30)), bool),
                                        np.zeros(int(rng.integers(0, 80)), bool)]
                                  for _ in range(int(rng.integers(1, 12)))])
        want = _scan_by_cycles(box, steps, SCAN_QUEUE)
        assert scan_cycles(box, steps) == want, (trial, steps, box.size)
        depth_seen += want != _scan_by_cycles(box, steps, SCAN_QUEUE + 1)
    assert depth_seen > 5
    # a demo-like row structure: runs of ROI pixels with gaps between them; the scan ahead of
    # the stepper hides the gaps, which the one-pixel-at-a-time scan paid for
    box = np.zeros((40, 60), bool)
    box[:, 20:35] = True
    assert scan_cycles(box, s) < box.size + box.sum() * s
