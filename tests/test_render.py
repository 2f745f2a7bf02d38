"""Ray casting: exact geometry against analytic answers, culling, determinism, clip content."""

import numpy as np
import pytest
from scenes import needs_mocap

from sim.body import Primitive
from sim.camera import Camera, Intrinsics
from sim.render import Renderer, bench_render, intersect
from sim.scene import ClipSpec, render_clip

SMALL = Intrinsics.from_fov(64, 52)


def plane_at(y):
    return Primitive("plane", (np.array([0.0, y, 0.0]), np.array([0.0, -1.0, 0.0])), 4, 0.8)


def test_wall_at_z_renders_z():
    cam = Camera(intrinsics=SMALL, height_m=1.2, pitch_deg=0.0)
    r = Renderer(cam)
    for z in (0.8, 2.0, 3.333):
        hits = r.cast([plane_at(z)])
        depth, _ = cam.measure(hits.t, hits.albedo, hits.cosi, None, ideal=True)
        assert (depth == round(z * 1000)).all()
        assert (hits.obj == 4).all()


def test_box_face_renders_its_depth():
    cam = Camera(intrinsics=SMALL, height_m=1.0, pitch_deg=0.0)
    box = Primitive("box", (np.array([0.0, 2.25, 1.0]), np.eye(3), np.array([2.0, 0.25, 2.0])),
                    9, 0.5)
    hits = Renderer(cam).cast([box])
    depth, _ = cam.measure(hits.t, hits.albedo, hits.cosi, None, ideal=True)
    assert (depth == 2000).all()


def _capsule_truth(cam, a, b, radius, n=4000):
    """Front-surface range of a capsule as the nearest of many swept spheres (no IQ formula)."""
    d = cam.intrinsics.ray_directions().reshape(-1, 3)
    centres = cam.world_to_camera(a + np.linspace(0, 1, n)[:, None] * (b - a))
    proj = d @ centres.T
    disc = proj ** 2 - (centres ** 2).sum(1)[None] + radius ** 2
    t = np.where(disc >= 0, proj - np.sqrt(np.maximum(disc, 0)), np.inf)
    # Perpendicular distance from each ray to the axis, to skip pixels on the silhouette edge.
    miss = np.sqrt(np.maximum((centres ** 2).sum(1)[None] - proj ** 2, 0)).min(1)
    return t.min(1).reshape(cam.intrinsics.height, -1), miss.reshape(cam.intrinsics.height, -1)


def test_capsule_silhouette_and_depth_match_analytic():
    cam = Camera(intrinsics=SMALL, height_m=1.0, pitch_deg=5.0)
    a, b, radius = np.array([-0.3, 2.0, 0.6]), np.array([0.25, 2.6, 1.3]), 0.12
    caps = Primitive("capsule", (a, b, radius), 1, 0.5, (1,))
    hits = Renderer(cam).cast([plane_at(4.0), caps])
    t_true, miss = _capsule_truth(cam, a, b, radius)
    inside, outside = miss < radius * 0.98, miss > radius * 1.02
    assert inside.sum() > 100
    assert (hits.obj[inside] == 1).all() and (hits.obj[outside] == 4).all()
    depth, _ = cam.measure(hits.t, hits.albedo, hits.cosi, None, ideal=True)
    z_true = t_true * cam.intrinsics.ray_directions()[..., 2] * 1000
    assert np.abs(depth[inside] - z_true[inside]).max() <= 1.0


def test_ellipsoid_sphere_depth():
    cam = Camera(intrinsics=SMALL, height_m=1.0, pitch_deg=0.0)
    c = np.array([0.0, 2.0, 1.0])
    sph = Primitive("ellipsoid", (c, np.eye(3), np.array([0.3, 0.3, 0.3])), 3, 0.5)
    hits = Renderer(cam).cast([sph])
    # The pixel ray through the centre meets the sphere 0.3 m before it.
    assert hits.t[26, 32] == pytest.approx(1.7, abs=2e-3)


def test_culling_matches_brute_force():
    cam = Camera(intrinsics=SMALL, height_m=1.3, pitch_deg=8.0)
    r = Renderer(cam)
    rng = np.random.default_rng(3)
    prims = [plane_at(5.0)]
    for i in range(12):
        a = rng.uniform([-1.5, 1.0, 0.0], [1.5, 4.0, 2.0])
        b = a + rng.uniform(-0.5, 0.5, 3)
        prims.append(Primitive("capsule", (a, b, float(rng.uniform(0.03, 0.2))), 10 + i, 0.5))
        rot, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        prims.append(Primitive("ellipsoid", (a, rot, rng.uniform(0.05, 0.3, 3)), 30 + i, 0.5))
        prims.append(Primitive("box", (b, rot, rng.uniform(0.05, 0.3, 3)), 50 + i, 0.5))
    hits = r.cast(prims)
    d = r.dirs.reshape(-1, 3)
    best = np.full(d.shape[0], np.inf)
    obj = np.zeros(d.shape[0], int)
    for p in prims:
        t, _ = intersect(p, r.origin, d)
        better = t < best
        best[better], obj[better] = t[better], p.obj
    assert np.array_equal(hits.t.reshape(-1), best)
    assert np.array_equal(hits.obj.reshape(-1), obj)


def test_clips_are_deterministic_by_seed():
    spec = ClipSpec(motion="walk", frames=3, seed=11, clutter=4, moved_furniture=True,
                    second_mover=True)
    a = render_clip(spec, None)
    b = render_clip(spec, None)
    c = render_clip(ClipSpec(**{**spec.__dict__, "seed": 12}), None)
    for k in ("depth", "amplitude", "parts", "joints", "objects"):
        assert np.array_equal(a[k], b[k]), k
    assert not np.array_equal(a["depth"], c["depth"])


def test_moved_furniture_and_second_mover_move():
    # Placement is random; take the first seed that puts both movers in view.
    for seed in range(10):
        spec = ClipSpec(motion="stand", frames=24, seed=seed, clutter=6, moved_furniture=True,
                        second_mover=True)
        data = render_clip(spec, None)
        scene, obj = data["scene"], data["objects"]
        moving = scene.pieces[scene.moving_piece].obj
        mover = scene.mover[0][0].obj
        if (obj == moving).any() and (obj == mover).any():
            break
    else:
        pytest.fail("no seed shows both the moved furniture and the second mover")
    assert mover not in (p.obj for p in scene.pieces)
    assert not np.allclose(scene.move_path[0], scene.move_path[-1])
    for o in (moving, mover):
        assert not np.array_equal(obj[0] == o, obj[-1] == o)


def test_bench_render_reports_speed():
    out = bench_render(n_frames=2, seed=1)
    assert out["render_frames_per_s"] > 0 and out["render_frames"] == 2


@needs_mocap
def test_the_person_stays_inside_the_room():
    """Every joint of every frame stays WALL_CLEARANCE_M inside the walls and below the ceiling,
    for the paper preset's 150 scenes (10 of them walked through a wall before the room was
    fitted around the motion: the person vanished into it, like a fall)."""
    from sim.dataset import build_specs
    from sim.scene import WALL_CLEARANCE_M, build_scene
    specs, mocap = build_specs("paper", 0, None, None, None)
    assert len(specs) == 150
    for i, spec in enumerate(specs):
        sc = build_scene(spec, mocap, spec.frames)
        j, room = sc.person_joints, sc.room
        assert np.abs(j[..., 0]).max() <= room.half_width - WALL_CLEARANCE_M + 1e-9, i
        assert j[..., 1].max() <= room.back - WALL_CLEARANCE_M + 1e-9, i
        assert j[..., 1].min() >= WALL_CLEARANCE_M - room.behind - 1e-9, i
        assert j[..., 2].max() < room.ceiling, i
