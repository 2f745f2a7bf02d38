"""Scale invariance of the body-part stage (paper III.B): the same pose rendered at 2 m and at
4 m gives matching part maps because the bins scale with the ROI's mean depth. Measured
agreement is reported in docs/parts.md; the test holds it above what the same tree gives with
the scaling switched off (both frames with the 4 m bins)."""

import dataclasses

import numpy as np
import pytest

from golden.tree import Model, classify
from sim.body import body_primitives, random_shape
from sim.camera import Camera
from sim.motion import procedural_motion
from sim.render import Renderer, label_parts


def render_pose(joints, shape, z):
    """The pose facing the camera with its hips ``z`` m away, camera level at the body's
    middle height (so the two distances differ by scale alone), noise-free depth."""
    cam = Camera(height_m=float((joints[:, 2].max() + joints[:, 2].min()) / 2), pitch_deg=0.0)
    hips = 0.5 * (joints[9] + joints[10])
    turn = np.array([[-1.0, 0, 0], [0, -1.0, 0], [0, 0, 1.0]])
    world = (joints - [hips[0], hips[1], 0]) @ turn.T + (0, z, 0)
    r = Renderer(cam)
    body = body_primitives(world, shape, 1)
    hits = r.cast(body)
    parts = label_parts(r, hits, body, 0, world, 1)
    depth, _ = cam.measure(hits.t, hits.albedo, hits.cosi, None, ideal=True)
    return depth, (parts > 0) & (depth > 0), cam.intrinsics


def agreement(kind, frame, scaled=True):
    """Fraction of the 4 m person's pixels whose part equals the 2 m part at the same place on
    the body (twice as far from the principal point)."""
    rng = np.random.default_rng(0)
    # a 1.1 m body: at 2 m it still fits the 144 rows (bins leaving the frame see "far")
    shape = dataclasses.replace(random_shape(rng, "S09"), height_m=1.1)
    joints = procedural_motion(kind, shape, 40, 30.0, rng).joints[frame]
    model = Model.load()
    d4, m4, intr = render_pose(joints, shape, 4.0)
    d2, m2, _ = render_pose(joints, shape, 2.0)
    tables = model.tables(intr.fx, intr.fy)
    r4 = classify(d4, m4, tables)
    r2 = classify(d2, m2, tables, bucket=None if scaled else r4.bucket)
    ys, xs = np.nonzero(m4)
    y2 = np.round(intr.cy + 2 * (ys - intr.cy)).astype(int)
    x2 = np.round(intr.cx + 2 * (xs - intr.cx)).astype(int)
    ok = (y2 >= 0) & (y2 < intr.height) & (x2 >= 0) & (x2 < intr.width)
    ok &= m2[np.clip(y2, 0, intr.height - 1), np.clip(x2, 0, intr.width - 1)]
    assert ok.mean() > 0.85             # the two renders cover the same body
    return float((r4.part[ys[ok], xs[ok]] == r2.part[y2[ok], x2[ok]]).mean()), r2.bucket


@pytest.mark.parametrize("kind,frame", [("stand", 0), ("arm_raise", 30), ("walk", 10)])
def test_part_maps_at_2m_and_4m_agree(kind, frame):
    scaled, k2 = agreement(kind, frame)
    fixed, k4 = agreement(kind, frame, scaled=False)
    assert k2 != k4                      # the 2 m frame has a scale bucket of its own
    # the shipped tree agrees on 0.39-0.48 of the pixels (docs/parts.md 4), so a floor of 0.35
    # catches a tree that ignores the scale; the relative test below is the scaling's own
    assert scaled >= 0.35, scaled
    assert scaled >= fixed + 0.1, (scaled, fixed)
