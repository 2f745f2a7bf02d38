"""The body model: parts are the regions nearest each joint, on the right side, touching only
their skeleton neighbours; shapes scale as asked."""

import numpy as np
import pytest
from scenes import needs_mocap

from sim.body import JOINT_NAMES, BodyShape, J, body_primitives, joint_radii, part_neighbours
from sim.camera import Camera
from sim.dataset import default_mocap_dir
from sim.motion import bvh_motion, pose_from_params, procedural_motion
from sim.render import Renderer, label_parts

SHAPE = BodyShape(height_m=1.75, girth=1.1, limb=1.0)


def render_person(joints_local, shape=SHAPE, yaw=180.0, depth=3.3):
    """Parts, true z (m) and camera-frame joints of one pose placed in front of the camera."""
    c, s = np.cos(np.radians(yaw)), np.sin(np.radians(yaw))
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    joints = joints_local @ rot.T + np.array([0.0, depth, 0.0])
    cam = Camera(height_m=1.0, pitch_deg=2.0)
    r = Renderer(cam)
    prims = body_primitives(joints, shape)
    hits = r.cast(prims)
    parts = label_parts(r, hits, prims, 0, joints)
    z = np.where(np.isfinite(hits.t), hits.t, 1e3) * cam.intrinsics.ray_directions()[..., 2]
    return parts, z, cam.world_to_camera(joints), cam


POSES = {
    "arms_out": {"l_sh_abd": 35.0, "r_sh_abd": 35.0, "l_hip_abd": 8.0, "r_hip_abd": 8.0},
    "arms_forward": {"l_sh_flex": 90.0, "r_sh_flex": 90.0, "l_hip_abd": 8.0, "r_hip_abd": 8.0},
    "one_up": {"l_sh_flex": 170.0, "r_sh_abd": 40.0, "l_hip_abd": 8.0, "r_hip_abd": 8.0},
}


def visible_joint_errors(parts, z, joints_cam, cam, shape):
    uv = np.round(cam.intrinsics.project(joints_cam)).astype(int)
    checked, wrong = 0, []
    radii = joint_radii(shape)
    for k, (u, v) in enumerate(uv):
        if not (0 <= u < cam.intrinsics.width and 0 <= v < cam.intrinsics.height):
            continue
        # Visible: the surface seen at the joint's pixel is the joint's own flesh (within its
        # radius in front of it, plus the depth the pinhole ray gains off-axis).
        if parts[v, u] == 0 or z[v, u] < joints_cam[k, 2] - radii[k] - 0.01:
            continue
        checked += 1
        if parts[v, u] != k + 1:
            wrong.append(JOINT_NAMES[k])
    return checked, wrong


@pytest.mark.parametrize("pose", sorted(POSES))
@pytest.mark.parametrize("yaw", [180.0, 120.0, 270.0])
def test_visible_joints_project_onto_their_own_part(pose, yaw):
    joints = pose_from_params(POSES[pose], SHAPE)
    parts, z, jc, cam = render_person(joints, yaw=yaw)
    checked, wrong = visible_joint_errors(parts, z, jc, cam, SHAPE)
    assert checked >= 6 and not wrong


def _visible_joint_check(sources, min_checked):
    checked = wrong = 0
    for joints in sources:
        c, w = visible_joint_errors(*render_person(joints), SHAPE)
        checked += c
        wrong += len(w)
    # Limbs crossing in front of each other can make a joint's pixel belong to the part that
    # crosses right there; it must stay rare.
    assert checked >= min_checked and wrong <= 0.05 * checked


def test_visible_joints_in_procedural_motion():
    rng = np.random.default_rng(4)
    _visible_joint_check([procedural_motion(kind, SHAPE, 3, 30.0, rng).joints[1]
                          for kind in ("walk", "taiji", "bend", "sit_chair", "lie_floor",
                                       "two_arm")], 45)


@needs_mocap
def test_visible_joints_in_mocap_motion():
    rng = np.random.default_rng(4)
    _visible_joint_check([bvh_motion(default_mocap_dir() / name, SHAPE, 2, 30.0, rng).joints[0]
                          for name in ("002_01.bvh", "002_06.bvh", "005_12.bvh")], 20)


def touching_pairs(parts, z, max_step=0.02):
    pairs = set()
    for a, b, za, zb in ((parts[:, :-1], parts[:, 1:], z[:, :-1], z[:, 1:]),
                         (parts[:-1], parts[1:], z[:-1], z[1:])):
        m = (a > 0) & (b > 0) & (a != b) & (np.abs(za - zb) < max_step)
        pairs |= {frozenset((int(x), int(y))) for x, y in zip(a[m], b[m], strict=True)}
    return pairs


@pytest.mark.parametrize("pose", sorted(POSES))
@pytest.mark.parametrize("yaw", [180.0, 0.0, 150.0])
def test_parts_touch_only_skeleton_neighbours(pose, yaw):
    parts, z, _, _ = render_person(pose_from_params(POSES[pose], SHAPE), yaw=yaw)
    bad = touching_pairs(parts, z) - part_neighbours()
    assert not bad, sorted(tuple(JOINT_NAMES[i - 1] for i in p) for p in bad)
    # Every part is on the picture facing the camera, in a pose that hides none.
    if yaw == 180.0 and pose == "arms_out":
        assert set(np.unique(parts)) == set(range(16))


def test_left_is_the_persons_own_left():
    joints = pose_from_params(POSES["arms_out"], SHAPE)
    parts, _, jc, cam = render_person(joints, yaw=180.0)
    uv = cam.intrinsics.project(jc)
    # Facing the camera, the person's left hand is on the image's right.
    assert uv[J["l_hand"], 0] > uv[J["r_hand"], 0]
    cols = np.nonzero(parts == J["l_hand"] + 1)[1]
    assert cols.mean() > cam.intrinsics.cx
    parts_back, _, _, _ = render_person(joints, yaw=0.0)
    assert np.nonzero(parts_back == J["l_hand"] + 1)[1].mean() < cam.intrinsics.cx


def test_shape_parameters_scale_the_silhouette():
    def extent(shape):
        parts, _, _, _ = render_person(pose_from_params({}, shape), shape=shape, depth=4.0)
        rows, cols = np.nonzero(parts)
        torso_cols = np.nonzero(parts == J["torso"] + 1)[1]
        return rows.max() - rows.min(), np.ptp(torso_cols), (parts > 0).sum()

    base = extent(BodyShape(height_m=1.6))
    tall = extent(BodyShape(height_m=1.9))
    wide = extent(BodyShape(height_m=1.6, girth=1.4))
    thick = extent(BodyShape(height_m=1.6, limb=1.4))
    assert tall[0] > base[0] * 1.1
    assert wide[1] > base[1] and wide[0] == pytest.approx(base[0], abs=2)
    assert thick[2] > base[2]


def test_bad_joint_array_is_rejected():
    with pytest.raises(ValueError, match="15, 3"):
        body_primitives(np.zeros((14, 3)), SHAPE)
    with pytest.raises(ValueError, match="height"):
        BodyShape(height_m=3.0)
