"""The Shotton-style forest baseline (golden/forest.py): the depth comparison feature by hand,
the forest on a separable toy body, reproducibility, the stored form against scikit-learn's,
and the memory and work accounting."""

import numpy as np
import pytest

from golden.forest import (
    BACKGROUND,
    depth_feature,
    draw_offsets,
    feature_matrix,
    masked_depth,
    train_forest,
)
from golden.train import FrameData, pixel_set


def hand_frame():
    """6 x 8: ROI rows 1..4, cols 1..7 (to the right edge) at ``1000 + 100 r + 10 c`` mm,
    except (2, 2) = 1000, (2, 4) = 1200, (3, 4) = 2000 and (2, 5) = 0 (no depth); a wall at
    3000 mm off the ROI."""
    r, c = np.mgrid[0:6, 0:8]
    depth = np.full((6, 8), 3000, dtype=np.uint16)
    roi = (r >= 1) & (r <= 4) & (c >= 1)
    depth[roi] = (1000 + 100 * r + 10 * c)[roi]
    depth[2, 2], depth[2, 4], depth[3, 4], depth[2, 5] = 1000, 1200, 2000, 0
    return FrameData(depth, roi.astype(np.uint8), roi, fx=2.0, fy=3.0)


def feat(fr, y, x, u, v=(0, 0)):
    return int(depth_feature(fr, np.array([y]), np.array([x]), u, v)[0])


def test_masked_depth():
    d = masked_depth(hand_frame())
    assert d[2, 3] == 1230 and d[2, 2] == 1000
    assert d[2, 5] == BACKGROUND, "ROI pixel without a depth"
    assert d[0, 0] == BACKGROUND and d[5, 2] == BACKGROUND, "the wall is off the ROI"


def test_feature_by_hand():
    fr = hand_frame()
    # at (2, 2) d = 1000 mm, fx = 2, fy = 3: u_x = 500 mm is 2 * 500 / 1000 = 1 px
    assert feat(fr, 2, 2, (500, 0)) == 1230 - 1000                 # unary: v = 0 probes d(x)
    assert feat(fr, 2, 2, (500, 0), (-500, 0)) == 1230 - 1210      # binary: (2, 3) - (2, 1)
    assert feat(fr, 2, 2, (0, 300)) == 1320 - 1000                 # fy: 3 * 300 / 1000 = 0.9
    # off the frame (row -1; col 8 beside the ROI's col 7), on a ROI pixel without depth
    # (2, 5), on the wall (5, 2)
    assert feat(fr, 2, 2, (0, -1000)) == BACKGROUND - 1000
    assert feat(fr, 2, 2, (2500, 0)) == 1270 - 1000
    assert feat(fr, 2, 2, (3000, 0)) == BACKGROUND - 1000
    assert feat(fr, 2, 2, (1500, 0)) == BACKGROUND - 1000
    assert feat(fr, 2, 2, (0, 1000)) == BACKGROUND - 1000
    assert feat(fr, 2, 2, (-5000, 0), (0, -1000)) == 0            # both off: BG - BG
    # rounding to the nearest pixel, halves up: 0.4 -> 0, 0.5 -> 1, 0.7 -> 1, -0.5 -> 0
    assert feat(fr, 2, 2, (200, 0)) == 0
    assert feat(fr, 2, 2, (250, 0)) == 230
    assert feat(fr, 2, 2, (350, 0)) == 230
    assert feat(fr, 2, 2, (-250, 0)) == 0
    assert feat(fr, 2, 4, (0, 200)) == 2000 - 1200                 # rows: 3 * 200 / 1200
    # depth invariance: at (3, 4) d = 2000 mm, so 1000 mm is 1 px
    assert feat(fr, 3, 4, (1000, 0)) == 1350 - 2000


def test_feature_matrix_matches_the_per_frame_feature():
    frames = [hand_frame(), hand_frame()]
    frames[1].depth = frames[1].depth.copy()
    frames[1].depth[frames[1].roi] += 500
    ps = pixel_set(frames)
    off = draw_offsets(40, seed=3, max_offset_mm=4000, unary_prob=0.5)
    assert 5 < ((off[:, 2] == 0) & (off[:, 3] == 0)).sum() < 35
    X = feature_matrix(ps, off)
    assert X.shape == (len(ps), 40) and X.dtype == np.float32
    for i, fr in enumerate(frames):
        sel = ps.f == i
        for k in range(len(off)):
            want = depth_feature(fr, ps.y[sel], ps.x[sel], off[k, :2], off[k, 2:])
            assert (X[sel, k] == want).all(), (i, k)
    assert (X >= BACKGROUND - 2000).any() and (np.abs(X) < 1000).any()  # off and on the ROI


def test_offsets_cover_the_range():
    off = draw_offsets(2000, seed=0).astype(float)
    r = np.hypot(off[:, 0], off[:, 1])
    assert r.max() <= 1000.5 and r.max() > 950
    assert abs(((off[:, 2] == 0) & (off[:, 3] == 0)).mean() - 0.5) < 0.05


def toy_frames(n, seed):
    """A two-part box "body" (upper label 1, lower label 2) at 1.5..3 m, shifted about a
    40 x 48 frame in front of a 4 m wall that is not in the ROI."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        d = rng.uniform(1500, 3000)
        s = 2000 / d                                   # image size scales as 1 / depth
        h, w = int(round(12 * s)), int(round(8 * s))
        y0 = rng.integers(1, 40 - 2 * h - 1)
        x0 = rng.integers(1, 48 - w - 1)
        depth = np.full((40, 48), 4000, dtype=np.uint16)
        parts = np.zeros((40, 48), dtype=np.uint8)
        parts[y0:y0 + h, x0:x0 + w] = 1
        parts[y0 + h:y0 + 2 * h, x0:x0 + w] = 2
        body = parts > 0
        depth[body] = np.round(d + rng.normal(0, 10, body.sum())).astype(np.uint16)
        out.append(FrameData(depth, parts, body, fx=100.0, fy=100.0))
    return out


# the toy body is ~10 px a part: offsets up to 0.3 m (15 px at 2 m) reach across it
TOY = {"candidates": 200, "seed": 0, "max_offset_mm": 300}


@pytest.fixture(scope="module")
def toy():
    train = pixel_set(toy_frames(24, seed=0))
    test = pixel_set(toy_frames(6, seed=1))
    forest = train_forest(train, trees=3, max_depth=10, **TOY)
    return train, test, forest


def test_forest_learns_a_separable_toy(toy):
    train, test, forest = toy
    pred = forest.predict(test)
    assert pred.dtype == np.int32 and pred.shape == (len(test),)
    assert set(np.unique(pred)) <= {1, 2}
    for b in (1, 2):
        acc = (pred[test.label == b] == b).mean()
        assert acc > 0.97, (b, acc)


@pytest.mark.parametrize("kind", ["extra", "random"])
def test_stored_trees_walk_like_sklearn(toy, kind):
    # "random" thresholds are midpoints of training values, so its training pixels sit right
    # at floor(threshold): the int16 thresholds and "<=" must send them left as sklearn does
    train, test, forest = toy
    if kind == "random":
        forest = train_forest(train, trees=3, max_depth=10, kind=kind, bootstrap=True, **TOY)
    for ps in (train, test):
        X = feature_matrix(ps, forest.offsets)
        leaves, _, _ = forest._walk(ps)
        for t, est in enumerate(forest.estimator.estimators_):
            assert (leaves[t] == est.apply(X)).all(), t
        # the quantised leaves vote as scikit-learn's float ones here
        assert (forest.predict(ps) == forest.estimator.predict(X)).mean() > 0.99
    assert forest.describe()["pixels"] == len(train)
    assert forest.describe()["kind"] == kind


def test_ops_per_pixel_counts_the_paths(toy):
    _, test, forest = toy
    X = feature_matrix(test, forest.offsets)
    ops = forest.ops_per_pixel(test)
    path, _ = forest.estimator.decision_path(X)
    visited = np.asarray(path.sum(1)).ravel()
    assert ops["nodes_visited"] == pytest.approx(visited.mean())
    assert ops["comparisons"] == pytest.approx(visited.mean() - 3)
    assert ops["depth_reads"] == pytest.approx(2 * (visited.mean() - 3) + 1)
    assert ops["depth_reads_distinct"] <= ops["depth_reads"]
    assert ops["max_internal_nodes_visited"] <= 3 * 10


def test_reproducible_for_a_seed(toy):
    train, test, forest = toy
    again = train_forest(train, trees=3, max_depth=10, **TOY)
    assert (again.offsets == forest.offsets).all()
    assert (again.predict(test) == forest.predict(test)).all()
    assert (again.scores(test) == forest.scores(test)).all()
    assert again.memory_bytes() == forest.memory_bytes()
    other = train_forest(train, trees=3, max_depth=10, **{**TOY, "seed": 1})
    assert (other.offsets != forest.offsets).any()


def test_memory_grows_with_depth(toy):
    train, _, forest = toy
    sizes = []
    for depth in (1, 3, 10):
        f = forest if depth == 10 else train_forest(train, trees=3, max_depth=depth, **TOY)
        rep = f.memory_report()
        assert all(t["depth"] <= depth for t in rep["per_tree"])
        assert rep["leaves"] == rep["internal_nodes"] + rep["trees"], "binary trees"
        assert rep["total_bytes"] == sum(t["internal_nodes"] * t["bytes_per_node"]
                                         + t["leaves"] * t["bytes_per_leaf"]
                                         for t in rep["per_tree"])
        assert rep["per_tree"][0]["bytes_per_node"] == 4 * 2 + 2 + 2 * 2
        assert rep["per_tree"][0]["bytes_per_leaf"] == 15
        sizes.append(f.memory_bytes())
    assert sizes[0] == 3 * (14 + 2 * 15), "a stump per tree"
    assert sizes[0] < sizes[1] < sizes[2]
