"""SR4000 camera model: intrinsics, range limits, quantisation, noise, invalid and flying pixels."""

import math

import numpy as np
import pytest

from sim.camera import SR4000, Camera, Intrinsics, SensorModel


def wall(cam: Camera, z: float, albedo: float = 1.0):
    """True range, albedo and incidence images of a fronto-parallel wall at depth z (pitch 0)."""
    d = cam.intrinsics.ray_directions()
    r = z / d[..., 2]
    return r, np.full(r.shape, albedo), d[..., 2]


def test_sr4000_intrinsics_from_field_of_view():
    assert (SR4000.width, SR4000.height) == (176, 144)
    assert SR4000.fx == pytest.approx(88 / math.tan(math.radians(21.8)))
    assert SR4000.fy == pytest.approx(72 / math.tan(math.radians(17.3)))
    assert (SR4000.cx, SR4000.cy) == (87.5, 71.5)
    # The field of view spans the outer edges of the outer pixels.
    edge = np.array([math.tan(math.radians(21.8)), math.tan(math.radians(17.3)), 1.0])
    assert SR4000.project(edge) == pytest.approx([175.5, 143.5])
    assert SR4000.project(-edge * [1, 1, -1]) == pytest.approx([-0.5, -0.5])


def test_project_backproject_round_trip_and_dict():
    rng = np.random.default_rng(1)
    pts = rng.uniform([-1, -1, 0.5], [1, 1, 5], (50, 3))
    uv = SR4000.project(pts)
    back = SR4000.backproject(uv[:, 0], uv[:, 1], pts[:, 2] * 1000)
    np.testing.assert_allclose(back, pts, atol=1e-12)
    assert np.isnan(SR4000.project([0.0, 0.0, -1.0])).all()
    assert Intrinsics.from_dict(SR4000.to_dict()) == SR4000
    with pytest.raises(ValueError, match="intrinsics"):
        Intrinsics.from_dict({"width": 176})


def test_ideal_wall_reads_its_depth_and_range_limit():
    cam = Camera(height_m=1.0, pitch_deg=0.0)
    for z in (0.5, 1.234, 2.0, 3.7, 4.4):
        depth, _ = cam.measure(*wall(cam, z), rng=None, ideal=True)
        assert (depth == round(z * 1000)).all(), z
    depth, _ = cam.measure(*wall(cam, 4.8), rng=None, ideal=True)
    # The 5 m limit is on the radial range: the centre is valid, the corners are not.
    assert depth[72, 88] == 4800 and depth[0, 0] == 0
    depth, _ = cam.measure(*wall(cam, 5.2), rng=None, ideal=True)
    assert (depth == 0).all()


def test_quantisation_is_14_bits_over_5_m():
    s = SensorModel()
    assert s.range_step_m == pytest.approx(5.0 / 16384)
    assert s.ambiguity_m == pytest.approx(4.9965, abs=1e-3)


@pytest.mark.parametrize("z, albedo", [(2.0, 1.0), (4.0, 1.0), (2.0, 0.2), (3.0, 0.5)])
def test_noise_matches_model(z, albedo):
    cam = Camera(pitch_deg=0.0)
    r, alb, cosi = wall(cam, z, albedo)
    depth, amp = cam.measure(r, alb, cosi, np.random.default_rng(5))
    s = cam.sensor
    expected_amp = s.amp_ref * albedo * cosi * (s.ref_range_m / r) ** 2
    ok = depth > 0
    assert ok.mean() > 0.99
    np.testing.assert_allclose(amp[ok], np.round(expected_amp[ok]), atol=1)
    # z = r * cos, so the z noise is the range noise times cos; add the 1 mm output rounding.
    sigma_z = s.sigma(expected_amp) * cosi * 1000
    err = depth.astype(float) - z * 1000
    zscore = err[ok] / np.sqrt(sigma_z[ok] ** 2 + 1 / 12)
    assert abs(zscore.mean()) < 0.05
    assert zscore.std() == pytest.approx(1.0, abs=0.04)
    # Head-on at the reference range and reflectivity: the 4 mm repeatability of the datasheet.
    if (z, albedo) == (2.0, 1.0):
        assert err[60:84, 76:100].std() == pytest.approx(4.0, rel=0.12)


def test_noise_grows_with_distance_and_darkness():
    s = SensorModel()
    a_near, a_far = s.amplitude(2.0, 1.0, 1.0), s.amplitude(4.0, 1.0, 1.0)
    assert s.sigma(a_far) == pytest.approx(2 * s.sigma(a_near))
    assert s.sigma(s.amplitude(2.0, 0.25, 1.0)) == pytest.approx(2 * s.sigma(a_near))


def test_invalid_pixels():
    cam = Camera(intrinsics=Intrinsics.from_fov(8, 6), pitch_deg=0.0)
    rng = np.random.default_rng(0)
    h, w = 6, 8
    ones = np.ones((h, w))
    # No return at all.
    depth, amp = cam.measure(np.full((h, w), np.inf), ones, ones, rng)
    assert (depth == 0).all() and (amp == 0).all()
    # Too dark: a 2 % target at 4.5 m seen at a grazing angle.
    depth, _ = cam.measure(np.full((h, w), 4.5), ones * 0.02, ones * 0.1, rng)
    assert (depth == 0).all()
    # Saturated: a white target at 0.3 m; the amplitude clips at the saturation level.
    depth, amp = cam.measure(np.full((h, w), 0.3), ones, ones, rng)
    assert (depth == 0).all() and (amp == cam.sensor.amp_sat).all()
    # Nearer than the minimum range.
    depth, _ = cam.measure(np.full((h, w), 0.05), ones * 0.001, ones, rng)
    assert (depth == 0).all()


def test_flying_pixels_only_at_depth_edges():
    intr = Intrinsics.from_fov(40, 400)
    cam = Camera(intrinsics=intr, pitch_deg=0.0)
    r = np.where(np.arange(40)[None, :] < 20, 1.0, 3.0) * np.ones((400, 40))
    ones = np.ones(r.shape)
    depth, _ = cam.measure(r, ones, ones, np.random.default_rng(2))
    rr = depth / intr.ray_directions()[..., 2] / 1000.0
    s = cam.sensor
    tol = 6 * s.sigma(s.amplitude(3.0, 1.0, 1.0))
    between = (rr > 1.0 + tol) & (rr < 3.0 - tol)
    far_from_edge = np.r_[0:18, 22:40]
    assert not between[:, far_from_edge].any()
    # Both columns beside the edge mix; a fraction near flying_prob of their pixels flies.
    frac = between[:, 19:21].mean()
    assert 0.5 * s.flying_prob < frac <= s.flying_prob + 0.05


def test_measurement_is_deterministic_by_seed():
    cam = Camera(pitch_deg=0.0)
    a = cam.measure(*wall(cam, 2.5), rng=np.random.default_rng(9))
    b = cam.measure(*wall(cam, 2.5), rng=np.random.default_rng(9))
    c = cam.measure(*wall(cam, 2.5), rng=np.random.default_rng(10))
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    assert not np.array_equal(a[0], c[0])
