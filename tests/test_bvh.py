"""BVH reader: channel orders, offsets, units, name mappings, the shared clips, clear errors."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sim.body import JOINT_NAMES, BodyShape, J, body_primitives
from sim.bvh import CMU, BVHError, UnknownSkeletonError, load_bvh, parse_bvh
from sim.dataset import default_mocap_dir
from sim.motion import bvh_motion

MOCAP = default_mocap_dir()
SHARED = sorted(MOCAP.glob("*.bvh")) if MOCAP.is_dir() else []


def chain_bvh(order: str, frames: np.ndarray, offset=(0.0, 10.0, 0.0)) -> str:
    """Root with position + rotation channels in ``order`` (e.g. "ZXY") and one child."""
    rot = " ".join(f"{a}rotation" for a in order)
    return (f"HIERARCHY\nROOT A\n{{\n OFFSET 1 2 3\n CHANNELS 6 Xposition Yposition Zposition "
            f"{rot}\n JOINT B\n {{\n  OFFSET {offset[0]} {offset[1]} {offset[2]}\n"
            f"  CHANNELS 3 {rot}\n  End Site\n  {{\n   OFFSET 0 5 0\n  }}\n }}\n}}\n"
            f"MOTION\nFrames: {len(frames)}\nFrame Time: 0.0333333\n"
            + "\n".join(" ".join(f"{v:.6f}" for v in row) for row in frames) + "\n")


@pytest.mark.parametrize("order", ["XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX"])
def test_channel_orders_and_offsets(order):
    rng = np.random.default_rng(sum(map(ord, order)))
    frames = np.hstack([rng.uniform(-5, 5, (4, 3)), rng.uniform(-170, 170, (4, 6))])
    clip = parse_bvh(chain_bvh(order, frames), "chain")
    clip.up = "z"
    pos = clip.positions(["A", "B"])
    frames = clip.motion  # the values as written to 6 decimals
    # BVH channels are intrinsic rotations in the listed order: scipy's upper-case convention.
    r_root = Rotation.from_euler(order, frames[:, 3:6], degrees=True).as_matrix()
    expect_a = np.array([1.0, 2, 3]) + frames[:, :3]
    expect_b = expect_a + np.einsum("fij,j->fi", r_root, [0.0, 10.0, 0.0])
    np.testing.assert_allclose(pos["A"], expect_a, atol=1e-9)
    np.testing.assert_allclose(pos["B"], expect_b, atol=1e-9)


def test_y_up_becomes_z_up():
    frames = np.zeros((1, 9))
    clip = parse_bvh(chain_bvh("ZYX", frames), "chain")
    b = clip.positions(["B"])["B"][0]
    # File (x, y, z) with y up -> world (x, -z, y).
    np.testing.assert_allclose(b, [1.0, -3.0, 12.0])


CMU_SKELETON = [
    ("Hips", None, (0, 0, 0)), ("LeftUpLeg", "Hips", (9, 0, 0)),
    ("LeftLeg", "LeftUpLeg", (0, -43, 0)),
    ("LeftFoot", "LeftLeg", (0, -42, 0)), ("RightUpLeg", "Hips", (-9, 0, 0)),
    ("RightLeg", "RightUpLeg", (0, -43, 0)), ("RightFoot", "RightLeg", (0, -42, 0)),
    ("Spine", "Hips", (0, 20, 0)), ("Neck", "Spine", (0, 30, 0)), ("Head", "Neck", (0, 10, 0)),
    ("LeftArm", "Neck", (18, -2, 0)), ("LeftForeArm", "LeftArm", (0, -30, 0)),
    ("LeftHand", "LeftForeArm", (0, -25, 0)), ("RightArm", "Neck", (-18, -2, 0)),
    ("RightForeArm", "RightArm", (0, -30, 0)), ("RightHand", "RightForeArm", (0, -25, 0)),
]


def skeleton_bvh(joints, root_height=93.0, rename=None) -> str:
    rename = rename or {}
    children = {}
    for name, parent, _ in joints:
        children.setdefault(parent, []).append(name)
    offsets = {n: o for n, _, o in joints}
    out = ["HIERARCHY"]
    n_ch = 0

    def emit(name, depth):
        nonlocal n_ch
        pad = " " * depth
        kw = "ROOT" if depth == 0 else "JOINT"
        out.append(f"{pad}{kw} {rename.get(name, name)}\n{pad}{{")
        o = offsets[name] if depth else (0, root_height, 0)
        out.append(f"{pad} OFFSET {o[0]} {o[1]} {o[2]}")
        chans = "6 Xposition Yposition Zposition Zrotation Xrotation Yrotation" if depth == 0 \
            else "3 Zrotation Xrotation Yrotation"
        n_ch += 6 if depth == 0 else 3
        out.append(f"{pad} CHANNELS {chans}")
        for c in children.get(name, []):
            emit(c, depth + 1)
        if name not in children:
            out.append(f"{pad} End Site\n{pad} {{\n{pad}  OFFSET 0 1 0\n{pad} }}")
        out.append(f"{pad}}}")

    emit("Hips", 0)
    out.append("MOTION\nFrames: 2\nFrame Time: 0.008333\n" + "\n".join(
        " ".join(["0"] * n_ch) for _ in range(2)))
    return "\n".join(out) + "\n"


def test_cmu_names_map_and_units_are_inferred(tmp_path):
    path = tmp_path / "cmu.bvh"
    path.write_text(skeleton_bvh(CMU_SKELETON))
    clip = load_bvh(path)
    assert clip.mapping() is CMU and clip.scale == 0.01
    j = clip.joints15()[0]
    assert j[J["head"], 2] == pytest.approx(0.93 + 0.6 + 0.08)
    assert j[J["l_foot"], 2] == pytest.approx(0.93 - 0.85)
    # The person's left is +x in a BVH rest pose facing +z; in our world that stays +x.
    assert j[J["l_hand"], 0] > j[J["r_hand"], 0]
    assert load_bvh(path, units="m").scale == 1.0


def test_unknown_skeleton_names_the_missing_joints(tmp_path):
    path = tmp_path / "odd.bvh"
    path.write_text(skeleton_bvh(CMU_SKELETON, rename={"LeftForeArm": "L_Elbow",
                                                        "Head": "Skull"}))
    with pytest.raises(UnknownSkeletonError) as e:
        load_bvh(path)
    assert isinstance(e.value, ValueError)
    msg = str(e.value)
    assert "head" in msg and "l_elbow" in msg and "r_elbow" not in msg and "\n" not in msg


GOOD = chain_bvh("ZYX", np.zeros((2, 9)))


@pytest.mark.parametrize("text, match", [
    ("", "MOTION"),
    (GOOD.replace("HIERARCHY", "HIERARCH"), "HIERARCHY"),
    (GOOD.replace("OFFSET 1 2 3", "OFFSET 1 x 3"), "number"),
    (GOOD.replace("Zrotation", "Wrotation", 1), "channel"),
    (GOOD.replace("Frames: 2", "Frames: 3"), "expected 3 frames"),
    (GOOD.split("MOTION")[0][:60] + "\nMOTION\nFrames: 1\nFrame Time: 0.1\n0", "ends early"),
    (GOOD.replace("Frame Time: 0.0333333", "Frame Time: -1"), "positive frame time"),
    (GOOD.replace("0.000000", "nan", 1), "non-finite"),
])
def test_malformed_bvh_gives_one_line_error(tmp_path, text, match):
    path = tmp_path / "bad.bvh"
    path.write_text(text)
    with pytest.raises(BVHError, match=match) as e:
        load_bvh(path)
    assert "\n" not in str(e.value)


def test_unreadable_bvh_files(tmp_path):
    with pytest.raises(BVHError, match="cannot read"):
        load_bvh(tmp_path / "missing.bvh")
    binary = tmp_path / "bin.bvh"
    binary.write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe" * 10)
    with pytest.raises(BVHError, match="not a text BVH"):
        load_bvh(binary)
    with pytest.raises(BVHError, match="cannot read"):
        load_bvh(tmp_path)


@pytest.mark.skipif(not SHARED, reason="shared mocap folder not present")
@pytest.mark.parametrize("path", SHARED, ids=lambda p: p.name)
def test_shared_clip_parses_and_drives_the_body(path):
    clip = load_bvh(path)
    assert clip.mapping()["l_hip"] == "CC_Base_L_Thigh"
    assert clip.scale == 0.01 and clip.fps == pytest.approx(60, abs=0.01)
    shape = BodyShape(height_m=1.75)
    rng = np.random.default_rng(0)
    j = bvh_motion(path, shape, 2, 30.0, rng, start=0.0).joints[0]
    # CMU clips begin standing (the converter added a T-pose): head centre at about 0.9 of
    # height, ankles a few centimetres up, hips at about half height.
    assert 1.45 < j[J["head"], 2] < 1.75
    assert -0.01 < j[[J["l_foot"], J["r_foot"]], 2].min() < 0.2
    assert 0.75 < j[[J["l_hip"], J["r_hip"]], 2].mean() < 1.05
    assert len(body_primitives(j, shape)) == 18
    whole = clip.joints15() * (shape.height_m / clip.standing_height())
    assert (whole[:, J["head"], 2] > whole[:, J["l_foot"], 2]).mean() > 0.9
    assert set(JOINT_NAMES) == set(clip.mapping())


@pytest.mark.skipif(not SHARED, reason="shared mocap folder not present")
def test_lead_in_holds_the_first_pose_of_a_short_clip():
    """A 2 s lead-in before a clip that is shorter than that: the frames before the BVH clip's
    start repeat its first pose; the scored frames are the clip's own."""
    path = min(SHARED, key=lambda p: p.stat().st_size)
    shape = BodyShape(height_m=1.75)
    plain = bvh_motion(path, shape, 10, 30.0, np.random.default_rng(0), start=0.0)
    led = bvh_motion(path, shape, 70, 30.0, np.random.default_rng(0), start=0.0, lead_in=60)
    assert led.joints.shape[0] == 70
    assert np.allclose(led.joints[0], led.joints[59])
    assert np.allclose(led.joints[60:], plain.joints, atol=1e-9)
