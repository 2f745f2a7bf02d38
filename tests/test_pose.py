"""Key points in metres, the joints metric, posture and the fall alarm (issue 6)."""

import json

import numpy as np
import pytest

from golden.keypoints import SURFACE_OFFSET_MM, KeySums, key_points, nearness_mm
from golden.params import DEFAULT
from golden.pcnn import stimulus
from golden.tree import N_PARTS, PART_NAMES
from sim.body import J
from sim.camera import Camera, Intrinsics
from sim.pose_eval import _ap, joints_eval
from sim.posture import (
    BASE_FEATURES,
    FEATURES,
    POSTURES,
    UPPER_BODY,
    FallAlarm,
    PostureModel,
    PostureModelError,
    cut_by_edge,
    mask_at_edge,
    mask_range,
    mask_top,
    postures,
    train_posture,
)

INTR = Intrinsics()


def test_nearness_inverts_the_stimulus_within_half_a_step():
    d = np.arange(600, 8000, 7, dtype=np.uint16)
    s = stimulus(d.reshape(1, -1)).ravel()
    ok = s > 1                                   # 1 = at or beyond the far end
    assert np.abs(nearness_mm(s[ok]) - d[ok]).max() <= 16


def _sums(u, v, s, w=255, part=0):
    z = np.zeros(N_PARTS, dtype=np.int64)
    ks = KeySums(z.copy(), z.copy(), z.copy(), z.copy())
    ks.w[part], ks.wu[part], ks.wv[part], ks.ws[part] = 2 * w, 2 * w * u, 2 * w * v, 2 * w * s
    return ks


def test_key_points_back_project_the_centroid_with_the_surface_offset():
    ks = _sums(120, 30, 100, part=2)             # torso
    z_mm = nearness_mm(100) + SURFACE_OFFSET_MM[2]
    kp = key_points(ks, INTR.fx, INTR.fy, INTR.cx, INTR.cy)
    assert np.allclose(kp[2], INTR.backproject(120, 30, z_mm))
    assert np.isnan(kp[0]).all() and np.isnan(kp[14]).all()
    plain = key_points(ks, INTR.fx, INTR.fy, INTR.cx, INTR.cy, offsets_mm=np.zeros(N_PARTS))
    assert plain[2, 2] == pytest.approx(nearness_mm(100) / 1000)
    assert SURFACE_OFFSET_MM[2] > 30             # the torso's joint lies well behind its skin
    # below one full-weight pixel there is no key point
    assert np.isnan(key_points(_sums(5, 5, 50, w=100), INTR.fx, INTR.fy, INTR.cx,
                               INTR.cy)[0]).all()


class _Clip:
    def __init__(self, joints, parts, depth):
        self.joints, self.parts, self.depth = joints, parts, depth
        self.frames = len(joints)


class _Pose:
    def __init__(self, kp, conf):
        self.kp, self.conf, self.lead_in = kp, conf, 0


def _joint_case(shift):
    T = 4
    joints = np.random.default_rng(0).uniform(-1, 3, (T, N_PARTS, 3))
    parts = np.zeros((T, 20, 20), dtype=np.uint8)
    for j in range(N_PARTS - 1):                 # r_foot (part 15) is never visible
        parts[:, j, :] = j + 1
    depth = np.full((T, 20, 20), 2000, dtype=np.uint16)
    kp = joints + np.array([shift, 0, 0])
    return _Clip(joints, parts, depth), _Pose(kp, np.full((T, N_PARTS), 1000.0))


def test_joints_metric_on_hand_made_cases():
    r = joints_eval([_joint_case(0.0)])
    assert r["map_10cm"] == 1.0 and r["mean_error_m"] == 0 and r["visible_joints"] == 4 * 14
    assert r["per_joint"]["r_foot"] is None      # invisible: neither scored nor a miss
    r = joints_eval([_joint_case(0.05)])
    assert r["map_10cm"] == 1.0 and r["mean_error_m"] == pytest.approx(0.05)
    r = joints_eval([_joint_case(0.2)])
    assert r["map_10cm"] == 0.0 and r["accuracy_10cm"] == 0.0
    # a visible joint without a key point is a miss
    clip, pose = _joint_case(0.0)
    pose.kp[:2, 0] = np.nan
    r = joints_eval([(clip, pose)])
    assert r["per_joint_map"]["head"] == 0.5 and r["per_joint"]["head"] == 0.0


def test_average_precision_ranks_by_confidence():
    # two hits, one miss; the miss ranked first halves the precision of the hits
    assert _ap(np.array([3.0, 2, 1]), np.array([True, True, False]), 2) == 1.0
    assert _ap(np.array([1.0, 2, 3]), np.array([True, True, False]), 2) == pytest.approx(
        (1 / 2 + 2 / 3) / 2)
    assert _ap(np.array([1.0]), np.array([True]), 4) == 0.25


# --- fall alarm on synthetic key-point tracks --------------------------------------------

def _track(upper, fps=30.0, x=0.0):
    """World key points whose head, neck, torso and shoulders are at height ``upper`` (T,),
    arms and legs below."""
    upper = np.asarray(upper, dtype=np.float64)
    T = len(upper)
    w = np.zeros((T, N_PARTS, 3))
    w[:, :, 0] = x
    w[:, :, 1] = 3.0
    top = [J[name] for name in UPPER_BODY]
    for name in UPPER_BODY:
        w[:, J[name], 2] = upper + 0.1 * (name == "head")
    for j in range(N_PARTS):
        if j not in top:
            w[:, j, 2] = 0.5 * upper
    return w, np.full((T, N_PARTS), 2000.0)


def _ramp(start, end, seconds, before=30, after=60, fps=30):
    n = max(1, int(seconds * fps))
    return np.concatenate([np.full(before, start), np.linspace(start, end, n),
                           np.full(after, end)])


def test_fall_alarm_fires_for_a_fast_drop_to_the_floor():
    w, c = _track(_ramp(1.3, 0.2, 0.5))
    fired = FallAlarm().run(w, c, 30.0)
    assert len(fired) == 1 and 30 + 15 <= fired[0] <= 30 + 15 + 31


def test_fall_alarm_fires_for_a_fall_that_ends_with_the_upper_body_half_a_metre_up():
    """A person lying on their side can keep the upper body's key points (on the body's
    surface) 0.55 m up (a detected development clip's missed fall, docs/keypoints.md 4): that
    is lying low. Sitting down fast stays above it (test_fall_alarm_stays_quiet)."""
    w, c = _track(_ramp(1.3, 0.56, 0.4))
    assert len(FallAlarm().run(w, c, 30.0)) == 1
    assert FallAlarm(lying_m=0.5).run(w, c, 30.0) == []


def test_fall_alarm_fires_when_the_person_drops_out_of_sight():
    w, c = _track(_ramp(1.3, 0.6, 0.25, after=40))
    c[30 + 8:] = 0                                   # lying below the field of view
    assert len(FallAlarm().run(w, c, 30.0)) == 1


def test_fall_alarm_counts_its_hold_from_the_start_of_the_drop():
    # the upper body reaches 0.5 m 0.8 s before the clip ends: the alarm must fire in time
    # (a hold counted from the frame the person gets low runs past the clip's end)
    upper = _ramp(1.3, 0.2, 0.5, after=18)
    w, c = _track(upper)
    low = int(np.argmax(upper <= 0.5))
    assert len(upper) - low < 30                     # less than 1 s of lying in the clip
    fired = FallAlarm().run(w, c, 30.0)
    assert len(fired) == 1 and fired[0] < len(upper)


def test_fall_alarm_cancels_a_drop_that_stops_above_the_floor():
    # a fast bend to 0.8 m, held, then the person leaves the view (not seen well): the drop
    # ended at the bend, so the frames out of view are no fall
    w, c = _track(_ramp(1.3, 0.8, 0.3, after=60))
    c[30 + 9 + 15:] = 0
    assert FallAlarm().run(w, c, 30.0) == []
    # and the same bend still falling when the person is lost is an alarm
    c2 = np.full_like(c, 2000.0)
    c2[30 + 9:] = 0
    assert len(FallAlarm().run(w, c2, 30.0)) == 1


@pytest.mark.parametrize("what, upper", [
    ("lying down slowly", _ramp(1.3, 0.2, 4.0)),
    ("sitting down fast", _ramp(1.3, 0.85, 0.3)),
    ("bending", _ramp(1.3, 0.95, 0.4)),
    ("standing", np.full(120, 1.3)),
])
def test_fall_alarm_stays_quiet(what, upper):
    w, c = _track(upper)
    assert FallAlarm().run(w, c, 30.0) == [], what


def test_fall_alarm_is_not_pulled_down_by_two_wrong_key_points():
    """A slow lie-down whose head and torso key points (wrong labels) jump to the floor in a
    few frames, as the tree's did on a test clip (docs/keypoints.md 4): the median of the
    five upper-body key points stays with the body; the median of head, neck and torso alone
    would see a fast drop to the floor."""
    upper = _ramp(1.3, 0.75, 2.0, after=60)
    w, c = _track(upper)
    k0 = 30 + 40
    wrong = np.full(len(w) - k0, 0.2)
    wrong[:8] = np.linspace(upper[k0], 0.2, 8)       # to the floor in 8 frames
    for name in ("head", "torso"):
        w[k0:, J[name], 2] = np.minimum(w[k0:, J[name], 2], wrong)
    assert FallAlarm().run(w, c, 30.0) == []
    three = np.median(w[:, [J["head"], J["neck"], J["torso"]], 2], axis=1)
    assert three[k0 - 1] - three[k0 + 8] > FallAlarm.drop_m and three[-1] < FallAlarm.lying_m


def _edge(top, value=False):
    return np.full(len(top), value)


def test_fall_alarm_needs_the_mask_top_to_drop_too():
    """Key points that fall fast while the body lies down slowly (the tree mislabelling its
    parts as it turns, a development clip's false alarm, docs/keypoints.md 4): the mask's top
    drops slowly, so no alarm; the same key points with a fast-dropping top are a fall."""
    upper = _ramp(1.3, 0.2, 0.5)
    w, c = _track(upper)
    assert len(FallAlarm().run(w, c, 30.0)) == 1
    slow = np.concatenate([np.full(30, 1.5), np.linspace(1.5, 0.4, 4 * 30)])[:len(upper)]
    assert FallAlarm().run(w, c, 30.0, top=slow, top_edge=_edge(slow)) == []
    fast = upper + 0.2
    assert len(FallAlarm().run(w, c, 30.0, top=fast, top_edge=_edge(fast))) == 1
    # a drop of the top after the hold (e.g. an arm lowered while lying) does not revive it
    late = slow.copy()
    late[30 + 15 + 30:] -= 0.5
    assert FallAlarm().run(w, c, 30.0, top=late, top_edge=_edge(late)) == []
    # a top missing in the frames of the drop: no evidence, no alarm
    gap = fast.copy()
    gap[25:30 + 15 + 24] = np.nan
    assert FallAlarm().run(w, c, 30.0, top=gap, top_edge=_edge(gap)) == []
    with pytest.raises(ValueError, match="frames"):
        FallAlarm().run(w, c, 30.0, top=fast[:-1], top_edge=_edge(fast[:-1]))
    with pytest.raises(ValueError, match="together"):
        FallAlarm().run(w, c, 30.0, top=fast)


def test_fall_alarm_sees_a_fall_in_the_mask_top_when_the_key_points_lose_the_person():
    """A fall during which the key points stop seeing the person well (the body reaches the
    image edge, the part labels go) before the upper body is 0.4 m lower: the mask top still
    shows the drop. A person walking out of the side of the view leaves a low sliver of mask
    at the edge: no alarm."""
    upper = _ramp(1.3, 0.2, 0.5)
    w, c = _track(upper)
    k_lost = 30 + 4                                  # 0.3 m into the fall
    assert upper[30] - upper[k_lost] < FallAlarm.drop_m
    c[k_lost:] = 0
    assert FallAlarm().run(w, c, 30.0) == []
    top = upper + 0.2
    fired = FallAlarm().run(w, c, 30.0, top=top, top_edge=_edge(top))
    assert len(fired) == 1 and fired[0] >= k_lost
    assert FallAlarm().run(w, c, 30.0, top=top, top_edge=_edge(top, True)) == []
    # a top that does not drop far enough is no fall
    shallow = np.maximum(top, top[30] - 0.3)
    assert FallAlarm().run(w, c, 30.0, top=shallow, top_edge=_edge(top)) == []


def test_fall_alarm_ignores_a_top_sinking_at_the_range_limit():
    """A person walking away past the camera's 5 m range fades out head first: the mask's top
    sinks and then there is no mask, the key points not seeing them well (a fresh render's
    false alarm, docs/keypoints.md 4). At the range limit that is no fall; the same top away
    from it is one."""
    upper = np.full(120, 1.3)
    w, c = _track(upper)
    k_lost = 30
    c[k_lost:] = 0
    top = np.full(120, 1.6)
    top[k_lost:k_lost + 5] = np.linspace(1.6, 0.3, 5)
    top[k_lost + 5:] = np.nan
    near = np.where(np.isfinite(top), 3.0, np.nan)
    far = np.where(np.isfinite(top), 4.6, np.nan)   # median range 0.4 m short of 5 m
    def run(rng, **kw):
        return FallAlarm(**kw).run(w, c, 30.0, top=top, top_edge=_edge(top), top_range=rng,
                                   max_range_m=5.0)
    assert len(FallAlarm().run(w, c, 30.0, top=top, top_edge=_edge(top))) == 1
    assert len(run(near)) == 1
    assert run(far) == []
    assert len(run(far, range_margin_m=0.3)) == 1
    # only where the mask is at the range limit: far before the top sinks, near while it does
    early = far.copy()
    early[k_lost - 1:] = np.where(np.isfinite(top[k_lost - 1:]), 4.2, np.nan)
    assert len(run(early)) == 1
    with pytest.raises(ValueError, match="frames"):
        run(far[:-1])
    with pytest.raises(ValueError, match="together"):
        FallAlarm().run(w, c, 30.0, top=top, top_edge=_edge(top), top_range=far)
    with pytest.raises(ValueError, match="mask top"):
        FallAlarm().run(w, c, 30.0, top_range=far, max_range_m=5.0)
    with pytest.raises(ValueError, match="max_range_m"):
        FallAlarm().run(w, c, 30.0, top=top, top_edge=_edge(top), top_range=far,
                        max_range_m=0.0)


def test_fall_alarm_does_not_join_two_masks_across_a_jump_in_range():
    """The detected mask hands over from a person near the camera to an object 2.6 m behind
    them with no frame between, and the key points on the object are low (a development
    clip's false alarm with the detected mask, docs/keypoints.md 4): no drop across the jump.
    The same heights at one range are a fall."""
    # most of the drop comes at the jump (frame 30), the rest (0.3 m) after it
    upper = np.concatenate([np.full(30, 1.2), [0.65], np.linspace(0.6, 0.3, 3), np.full(56, 0.3)])
    w, c = _track(upper)
    top = upper + 0.2
    assert np.max(top[:-1] - top[1:]) < FallAlarm.top_step_m
    same = np.full(len(upper), 1.0)
    jumped = same.copy()
    jumped[30:] = 3.6
    def run(rng, **kw):
        return FallAlarm(**kw).run(w, c, 30.0, top=top, top_edge=_edge(top), top_range=rng,
                                   max_range_m=5.0)
    assert len(run(same)) == 1
    assert run(jumped) == []
    assert len(run(jumped, jump_m=3.0)) == 1
    # a range unknown at the frame before the jump is no jump to measure
    gap = jumped.copy()
    gap[29] = np.nan
    assert len(run(gap)) == 1


def test_fall_alarm_does_not_take_a_mask_that_lets_go_of_a_still_person_for_a_fall():
    """The detected mask of a person sitting still collapses in one frame to a low piece (top
    1.30 -> 0.37 m), and the key points on it are low (a fresh render's false alarm with the
    detected mask, docs/keypoints.md 4): no top falls 0.9 m in a frame, so it is no drop.
    A fall's top sinks over several frames and still fires."""
    upper = np.concatenate([np.full(40, 0.95), [0.6], np.full(60, 0.25)])
    w, c = _track(upper)
    top = np.concatenate([np.full(40, 1.30), np.full(61, 0.37)])
    assert top[39] - top[40] > FallAlarm.top_step_m
    assert FallAlarm().run(w, c, 30.0, top=top, top_edge=_edge(top)) == []
    assert len(FallAlarm(top_step_m=np.inf).run(w, c, 30.0, top=top, top_edge=_edge(top))) == 1
    fall = _ramp(1.3, 0.2, 0.4)
    wf, cf = _track(fall)
    ftop = fall + 0.2
    assert np.max(ftop[:-1] - ftop[1:]) < FallAlarm.top_step_m
    assert len(FallAlarm().run(wf, cf, 30.0, top=ftop, top_edge=_edge(ftop))) == 1


def test_mask_range_is_the_median_radial_range():
    # a wall at z = 4.6 m: at the image centre the radial range is 4.6 m, off it more
    depth = np.full((3, INTR.height, INTR.width), 4600, dtype=np.uint16)
    mask = np.zeros(depth.shape, dtype=bool)
    cy, cx = int(round(INTR.cy)), int(round(INTR.cx))
    mask[0, cy - 5:cy + 5, cx - 5:cx + 5] = True    # 100 pixels near the centre
    mask[1, cy, cx - 5:cx + 5] = True               # 10 pixels: too few
    mask[2, cy - 5:cy + 5, cx - 5:cx + 5] = True
    depth[2, cy - 5:cy + 5, cx - 5:cx + 1] = 0      # 60 invalid pixels do not count
    r = mask_range(depth, mask, INTR)
    assert np.isnan(r[1])
    assert 4.6 <= r[0] < 4.601 and 4.6 <= r[2] < 4.601
    # 60 px off the centre the ray is longer than z
    side = np.zeros(depth.shape, dtype=bool)
    side[:, cy - 5:cy + 5, cx + 55:cx + 65] = True
    expect = 4.6 * np.sqrt(1 + (60 / INTR.fx) ** 2)
    assert abs(mask_range(depth, side, INTR)[0] - expect) < 0.01
    with pytest.raises(ValueError, match="same"):
        mask_range(depth, mask[:, 1:], INTR)
    with pytest.raises(ValueError, match="intrinsics"):
        mask_range(depth[:, 1:], mask[:, 1:], INTR)


def test_mask_at_edge():
    mask = np.zeros((4, 20, 30), dtype=bool)
    mask[0, 10, 10] = True                          # inside
    mask[1, 10, 2] = True                           # left
    mask[2, 2, 15] = True                           # top
    mask[3, 19, 15] = True                          # bottom: the floor is not the edge here
    assert mask_at_edge(mask).tolist() == [False, True, True, False]
    depth = np.ones(mask.shape, dtype=np.uint16)
    depth[1, 10, 2] = 0                             # an invalid pixel is no person
    assert mask_at_edge(mask, depth).tolist() == [False, False, True, False]


def test_mask_top_is_the_height_of_the_person_masks_top():
    # a camera 1.2 m up looking level at a wall 3 m away: pixel row v is at height
    # 1.2 - (v - cy) / fy * 3; the mask covers rows 20..59 of columns 30..39
    cam = Camera(intrinsics=INTR, height_m=1.2, pitch_deg=0.0)
    depth = np.full((2, INTR.height, INTR.width), 3000, dtype=np.uint16)
    mask = np.zeros(depth.shape, dtype=bool)
    mask[0, 20:60, 30:40] = True
    mask[1, 20:21, 30:40] = True                    # 10 pixels: too few
    top = mask_top(depth, mask, INTR, cam)
    row = lambda v: 1.2 - (v - INTR.cy) / INTR.fy * 3.0      # noqa: E731
    assert row(21) < top[0] <= row(20) and np.isnan(top[1])
    # invalid pixels are not the person (back-projected they would sit at the camera, 1.2 m)
    mask[0] = False
    mask[0, 100:140, 30:40] = True
    depth[0, 100:102] = 0
    assert row(103) < mask_top(depth, mask, INTR, cam)[0] <= row(102) < 1.2
    with pytest.raises(ValueError, match="same"):
        mask_top(depth, mask[:, 1:], INTR, cam)


def test_fall_alarm_does_not_join_two_masks_across_a_frame_without_one():
    """A person walks out of the view and, a few frames later, the detection picks up a piece
    of furniture whose pixels the tree labels as a body lying low (a development clip's false
    alarm, docs/keypoints.md 4): across the frames without a mask top it is no drop. The
    same heights with the top seen all the way down are a fall."""
    upper = np.concatenate([np.full(30, 1.3), np.full(4, 1.3), np.full(40, 0.3)])
    w, c = _track(upper)
    c[30:34] = 0                                    # out of view
    top = upper + 0.15
    top[30:34] = np.linspace(1.45, 0.45, 6)[1:5]     # seen sinking through the frames
    assert np.max(top[:-1] - top[1:]) < FallAlarm.top_step_m
    gone = top.copy()
    gone[30:34] = np.nan
    assert FallAlarm().run(w, c, 30.0, top=gone, top_edge=_edge(top)) == []
    assert len(FallAlarm().run(w, c, 30.0, top=top, top_edge=_edge(top))) == 1


def test_fall_alarm_keeps_a_drop_under_way_across_a_frame_without_a_mask_top():
    """The detected mask can flicker in the frames of a fast fall (a fresh render's clip with
    the detected mask, docs/keypoints.md 4): one frame without a top must not cancel the drop
    that started before it, though no drop can start across it."""
    upper = _ramp(1.3, 0.3, 0.5)
    w, c = _track(upper)
    top = upper + 0.2
    flicker = top.copy()
    flicker[30 + 8] = np.nan                        # after the drop's start, above lying_m after
    assert upper[30 + 9] > FallAlarm.lying_m
    assert upper[30 + 9] - upper[-1] < FallAlarm.drop_m   # too little left for a new drop
    assert len(FallAlarm().run(w, c, 30.0, top=top, top_edge=_edge(top))) == 1
    assert len(FallAlarm().run(w, c, 30.0, top=flicker, top_edge=_edge(top))) == 1


def test_fall_alarm_counts_a_high_mask_top_as_the_person_seen_high():
    """A person whose upper body drops 0.5 m while standing (a deep step), after which the key
    points no longer see them well though the mask stays 1.5 m tall (a development clip's
    false alarm with the detected mask): not lying, so no alarm. With the mask top low, the
    same key points are a fall out of sight."""
    upper = np.concatenate([np.full(30, 1.8), np.linspace(1.8, 1.2, 10), np.full(40, 1.2)])
    w, c = _track(upper)
    c[42:] = 0
    top = np.concatenate([np.full(30, 2.0), np.linspace(2.0, 1.5, 10), np.full(40, 1.5)])
    assert FallAlarm().run(w, c, 30.0, top=top, top_edge=_edge(top)) == []
    assert FallAlarm.high_m == 1.0
    assert len(FallAlarm(high_m=np.inf).run(w, c, 30.0, top=top, top_edge=_edge(top))) == 1
    low = top.copy()
    low[42:] = 0.4
    assert len(FallAlarm().run(w, c, 30.0, top=low, top_edge=_edge(top))) == 1


def test_fall_alarm_ignores_a_person_cut_by_the_image_edge():
    # walking out of the side of the view: the visible key points sink as the body leaves
    w, c = _track(_ramp(1.3, 0.6, 0.3, after=40))
    c[30 + 9:] = 0
    cam = Camera(intrinsics=INTR)
    kp = cam.world_to_camera(w)
    uv = INTR.project(kp)
    assert not cut_by_edge(kp, c, INTR).any() and np.isfinite(uv).all()
    assert len(FallAlarm().run(w, c, 30.0)) == 1
    edge = np.zeros(len(w), dtype=bool)
    edge[30:] = True
    assert FallAlarm().run(w, c, 30.0, cut=edge) == []
    # and cut_by_edge sees key points at the border
    kp2 = kp.copy()
    kp2[:, 0, 0] = (1 - INTR.cx) / INTR.fx * kp2[:, 0, 2]       # head at column 1
    assert cut_by_edge(kp2, c, INTR)[:39].all() and not cut_by_edge(kp2, c, INTR)[39:].any()


# --- posture tree -------------------------------------------------------------------------

def _stump(f, thr, lo, hi):
    counts = np.zeros((3, len(POSTURES)), dtype=int)
    counts[1, POSTURES.index(lo)] = counts[2, POSTURES.index(hi)] = 1
    return PostureModel([f, -1, -1], [thr, 0, 0], [1, -1, -1], [2, -1, -1], counts, [0], {})


def test_posture_tree_predicts_and_round_trips(tmp_path):
    m = _stump(FEATURES.index("upper_z"), 0.5, "lying", "standing")
    X = np.zeros((2, len(FEATURES)))
    X[1, FEATURES.index("upper_z")] = 1.2
    assert list(m.predict(X)) == ["lying", "standing"]
    p = m.save(tmp_path / "p.npz")
    assert list(PostureModel.load(p).predict(X)) == ["lying", "standing"]


def test_posture_tree_learns_a_separable_rule():
    rng = np.random.default_rng(1)
    X = rng.uniform(0, 2, (400, len(FEATURES)))
    y = np.where(X[:, FEATURES.index("upper_z")] < 0.6, "lying", "standing")
    for trees in (1, 7):
        m = train_posture(X, y, trees=trees, max_depth=2, min_leaf=5)
        assert m.trees == trees and (m.predict(X) == y).mean() > 0.97
    with pytest.raises(ValueError, match="not in"):
        train_posture(X, np.full(400, "dancing"))


def test_posture_forest_votes_as_scikit_learn_does(tmp_path):
    """The forest's vote (the sum of each tree's leaf fractions) gives scikit-learn's
    predictions exactly, before and after a save and load, and differs from one tree's."""
    from sklearn.ensemble import RandomForestClassifier
    rng = np.random.default_rng(2)
    X = rng.normal(0, 1, (3000, len(FEATURES)))
    cls = np.array(POSTURES[:5])
    noisy = np.abs(X[:, :3] + 0.8 * rng.normal(0, 1, (3000, 3)))
    y = cls[(noisy.argmax(1) + (X[:, 3] > 0.5) * 2) % 5]
    m = train_posture(X[:2000], y[:2000], trees=15, min_leaf=10, seed=4)
    ref = RandomForestClassifier(15, min_samples_leaf=10, random_state=4).fit(
        X[:2000], [POSTURES.index(v) for v in y[:2000]])
    want = np.asarray(POSTURES)[ref.classes_[ref.predict_proba(X[2000:]).argmax(1)]]
    assert (m.predict(X[2000:]) == want).all()
    back = PostureModel.load(m.save(tmp_path / "f.npz"))
    assert (back.predict(X[2000:]) == want).all() and back.trees == 15
    one = train_posture(X[:2000], y[:2000], trees=1, min_leaf=10)
    assert (one.predict(X[2000:]) != want).mean() > 0.02
    assert (m.predict(X[2000:]) == y[2000:]).mean() > (one.predict(X[2000:]) == y[2000:]).mean()


def test_boosted_posture_trees_score_as_scikit_learn_does(tmp_path):
    """Boosted trees (``train_posture(kind="boosting")``) give scikit-learn's raw scores bit
    for bit, NaN features included, before and after a save and load; a class the frames do
    not hold never wins; two classes take scikit-learn's one-tree-a-round form."""
    from sklearn.ensemble import HistGradientBoostingClassifier
    rng = np.random.default_rng(5)
    X = rng.normal(0, 1, (3000, len(FEATURES)))
    cls = np.array(POSTURES[:5])
    noisy = np.abs(X[:, :3] + 0.8 * rng.normal(0, 1, (3000, 3)))
    y = cls[(noisy.argmax(1) + (X[:, 3] > 0.5) * 2) % 5]
    X[rng.uniform(size=X.shape) < 0.05] = np.nan
    m = train_posture(X[:2000], y[:2000], kind="boosting", iterations=25, min_leaf=10, seed=3)
    ref = HistGradientBoostingClassifier(max_iter=25, learning_rate=0.1, max_leaf_nodes=31,
                                         min_samples_leaf=10, early_stopping=False,
                                         random_state=3).fit(
        X[:2000], [POSTURES.index(v) for v in y[:2000]])
    raw = ref._raw_predict(X[2000:])
    v = m.votes(X[2000:])
    assert np.array_equal(v[:, ref.classes_], raw) and np.isneginf(v[:, 5:]).all()
    want = np.asarray(POSTURES)[ref.predict(X[2000:])]
    assert (m.predict(X[2000:]) == want).all() and m.trees == 25 * 5 and m.nan_left.any()
    back = PostureModel.load(m.save(tmp_path / "b.npz"))
    assert back.kind == "boosting" and np.array_equal(back.votes(X[2000:]), v)
    # NaN directions matter: all sent right, the scores change
    flipped = PostureModel.load(m.save(tmp_path / "b.npz"))
    flipped.nan_left[:] = False
    assert not np.array_equal(flipped.votes(X[2000:]), v)
    yb = np.where(np.nan_to_num(X[:2000, 0]) > 0, "lying", "standing")
    two = train_posture(X[:2000], yb, kind="boosting", iterations=10, min_leaf=10)
    ref2 = HistGradientBoostingClassifier(max_iter=10, min_samples_leaf=10, early_stopping=False,
                                          random_state=0).fit(
        X[:2000], [POSTURES.index(v) for v in yb])
    assert two.trees == 10 and (two.predict(X[2000:]) == np.asarray(POSTURES)[
        ref2.predict(X[2000:])]).all()
    with pytest.raises(ValueError, match="two classes"):
        train_posture(X[:50], np.full(50, "lying"), kind="boosting")
    with pytest.raises(ValueError, match="kind"):
        train_posture(X[:50], y[:50], kind="svm")


def _boosted_npz(path, **over):
    """A boosted-trees NPZ file (two rounds on a clear rule) with ``over`` replacing arrays."""
    rng = np.random.default_rng(6)
    X = rng.uniform(0, 2, (200, len(FEATURES)))
    y = np.where(X[:, 0] < 1, "lying", "standing")
    train_posture(X, y, kind="boosting", iterations=2, min_leaf=5).save(path)
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays.update({k: v(arrays[k]) if callable(v) else v for k, v in over.items()})
    with open(path, "wb") as f:
        np.savez(f, **arrays)
    return path


def _inf_leaf(v):
    v = v.copy()
    v[-1] = np.inf
    return v


@pytest.mark.parametrize("over, message", [
    ({}, None),
    ({"meta": np.array(json.dumps({"format": "pcnnpose-posture-forest", "kind": "svm"}))},
     "kind 'svm'"),
    ({"bias": np.full(len(POSTURES), -np.inf)}, "inconsistent"),
    ({"bias": np.full(len(POSTURES), np.nan)}, "inconsistent"),
    ({"bias": np.zeros(3)}, "inconsistent"),
    ({"tree_class": np.array([9, 9], np.int8)}, "inconsistent"),
    ({"tree_class": np.array([0], np.int8)}, "inconsistent"),
    ({"leaf_value": np.array([0.5])}, "inconsistent"),
    ({"leaf_value": _inf_leaf}, "inconsistent"),
    ({"left": lambda v: np.where(v > 0, 0, v).astype(np.int32)}, "inconsistent"),
    ({"nan_left": np.array([1, 2])}, "types"),
])
def test_bad_boosted_posture_files(tmp_path, over, message):
    p = _boosted_npz(tmp_path / "b.npz", **over)
    if message is None:
        assert PostureModel.load(p).kind == "boosting"
        return
    with pytest.raises(PostureModelError, match=message):
        PostureModel.load(p)


def test_the_single_trees_json_file_still_loads(tmp_path):
    """The JSON tree shipped until session 23 loads, and predicts by its own rule: the
    feature, unrounded, at most the threshold goes left."""
    d = {"format": "pcnnpose-posture-tree", "version": 1, "features": list(BASE_FEATURES),
         "classes": list(POSTURES), "feature": [0, -1, -1], "threshold": [0.1, -2, -2],
         "left": [1, -1, -1], "right": [2, -1, -1],
         "label": [0, POSTURES.index("lying"), POSTURES.index("sitting")], "training": {}}
    p = tmp_path / "old.json"
    p.write_text(json.dumps(d))
    m = PostureModel.load(p)
    assert m.inputs == BASE_FEATURES
    X = np.zeros((3, len(FEATURES)))
    # just under 0.1, but its float32 (0.1000000015) is above: the old tree's float64 rule
    # sends it left, the forests' float32 rule would not
    X[:, 0] = [0.05, np.nextafter(0.1, 0), np.nextafter(0.1, 1)]
    assert list(m.predict(X)) == ["lying", "lying", "sitting"] and m.trees == 1
    # saved as NPZ and loaded again, it keeps its rule
    assert list(PostureModel.load(m.save(tmp_path / "old.npz")).predict(X)) == [
        "lying", "lying", "sitting"]


def test_the_change_features_are_each_features_change_since_a_few_frames_back():
    from sim.posture import CHANGE_FRAMES, features
    rng = np.random.default_rng(8)
    w, c = _track(1.0 + 0.3 * rng.uniform(size=12))
    F = features(w, c, 30.0)
    n = len(BASE_FEATURES)
    assert F.shape == (12, len(FEATURES)) and FEATURES[:n] == BASE_FEATURES
    k = CHANGE_FRAMES + 2
    assert np.allclose(F[k, n:], F[k, :n] - F[k - CHANGE_FRAMES, :n])
    assert np.allclose(F[2, n:], F[2, :n] - F[0, :n]) and (F[0, n:] == 0).all()
    assert np.abs(F[:, FEATURES.index("upper_z_change")]).max() > 0.01


def test_a_model_of_the_base_features_reads_the_first_columns(tmp_path):
    """A forest trained before session 24 reads the 14 base features: it loads, predicts from
    the first columns of today's features, keeps them through a save, and a node on a later
    column is refused."""
    rng = np.random.default_rng(9)
    X = rng.uniform(0, 2, (300, len(FEATURES)))
    y = np.where(X[:, FEATURES.index("upper_z")] < 0.6, "lying", "standing")
    m = train_posture(X[:, :len(BASE_FEATURES)], y, trees=3, min_leaf=5)
    assert m.inputs == BASE_FEATURES
    back = PostureModel.load(m.save(tmp_path / "base.npz"))
    assert back.inputs == BASE_FEATURES and (back.predict(X) == m.predict(X)).all()
    assert (back.predict(X) == y).mean() > 0.97
    X2 = X.copy()
    X2[:, len(BASE_FEATURES):] = -X2[:, len(BASE_FEATURES):]     # later columns: ignored
    assert (back.predict(X2) == back.predict(X)).all()
    full = train_posture(X, y, trees=3, min_leaf=5)
    assert full.inputs == FEATURES
    bad = _stump(len(BASE_FEATURES) + 2, 0.5, "lying", "standing")
    bad.inputs = BASE_FEATURES
    with pytest.raises(PostureModelError, match="inconsistent"):
        PostureModel.load(bad.save(tmp_path / "bad.npz"))
    with pytest.raises(ValueError, match="features"):
        train_posture(X[:, :5], y)


def test_a_posture_model_on_the_joints_reads_them(tmp_path):
    """A model trained on the key points' and the joints' features (``train --task posture
    --joints``) says so in its file, needs the joints, and follows them: here a stump on the
    joints' upper-body height, which the key points put elsewhere."""
    from sim.posture import JOINT_FEATURES, features, joint_features, posture_inputs
    col = len(FEATURES) + JOINT_FEATURES.index("joints_upper_z")
    m = _stump(col, 0.7, "lying", "standing")
    m.inputs = FEATURES + JOINT_FEATURES
    back = PostureModel.load(m.save(tmp_path / "j.npz"))
    assert back.reads_joints and back.inputs == FEATURES + JOINT_FEATURES
    assert not _stump(0, 0.5, "lying", "standing").reads_joints
    w, c = _track(np.full(6, 1.3))                 # the key points: standing tall
    low, _ = _track(np.full(6, 0.3))               # the joints: lying low
    with pytest.raises(ValueError, match="joints"):
        postures(back, w, c, 30.0)
    assert list(postures(back, w, c, 30.0, low)) == ["lying"] * 6
    assert list(postures(back, w, c, 30.0, w)) == ["standing"] * 6
    # the joints' features are the key points' features of joints seen in full; a frame
    # without joints (NaN: too few key points) keeps the previous frame's
    assert np.allclose(joint_features(low, 30.0), features(low, np.full((6, N_PARTS), 255.0),
                                                           30.0))
    gap = low.copy()
    gap[3] = np.nan
    assert np.allclose(joint_features(gap, 30.0), joint_features(low, 30.0))
    assert posture_inputs(w, c, 30.0, low).shape == (6, len(FEATURES) + len(JOINT_FEATURES))
    X = np.random.default_rng(3).uniform(0, 2, (200, len(FEATURES) + len(JOINT_FEATURES)))
    y = np.where(X[:, col] < 0.6, "lying", "standing")
    t = train_posture(X, y, trees=3, min_leaf=5)
    assert t.reads_joints and (t.predict(X) == y).mean() > 0.97


def _ahead_stump(delay, col, thr=0.7):
    from sim.posture import ahead
    counts = np.zeros((3, len(POSTURES)), dtype=int)
    counts[1, POSTURES.index("lying")] = counts[2, POSTURES.index("standing")] = 1
    return PostureModel([col, -1, -1], [thr, 0, 0], [1, -1, -1], [2, -1, -1], counts, [0], {},
                        inputs=FEATURES + ahead(FEATURES), delay=delay)


def test_a_look_ahead_model_reads_the_frame_delay_frames_later(tmp_path):
    """A model with a look-ahead of ``delay`` frames (``train --task posture --delay``) reads
    the features of frame ``k + delay`` after frame ``k``'s (the clip's last frames: its last
    frame's), keeps its delay through its file, and frame ``k``'s posture follows frame
    ``k + delay`` and nothing later."""
    from sim.posture import AHEAD, features, posture_inputs
    rng = np.random.default_rng(5)
    w, c = _track(1.0 + 0.3 * rng.uniform(size=10))
    x = posture_inputs(w, c, 30.0, delay=3)
    F = features(w, c, 30.0)
    n = len(FEATURES)
    assert x.shape == (10, 2 * n) and np.array_equal(x[:, :n], F)
    assert np.array_equal(x[:6, n:], F[3:9]) and np.array_equal(x[7:, n:], F[[9, 9, 9]])
    assert np.array_equal(posture_inputs(w, c, 30.0), F)
    # a stump on the later frame's upper-body height
    col = n + FEATURES.index("upper_z")
    m = PostureModel.load(_ahead_stump(3, col).save(tmp_path / "a.npz"))
    assert m.delay == 3 and m.inputs[n] == FEATURES[0] + AHEAD and not m.reads_joints
    # low from frame 6 on; the 3-frame median sees it from frame 7, which frame 4 reads
    w, c = _track(np.where(np.arange(10) < 6, 1.3, 0.3))
    assert list(postures(m, w, c, 30.0)) == ["standing"] * 4 + ["lying"] * 6
    # frames after k + 3 do not change frame k's posture (from k = 6 on, none is left to
    # change)
    w, c = _track(np.where(np.arange(10) < 7, 1.3, 0.3))
    for k in range(6):
        w2 = w.copy()
        w2[k + 4:, :, 2] = 0.3
        assert list(postures(m, w2, c, 30.0)[:k + 1]) == list(postures(m, w, c, 30.0)[:k + 1])
    # trained on look-ahead features, the model records its delay and reads them
    X = rng.uniform(0, 2, (300, 2 * n))
    y = np.where(X[:, col] < 0.6, "lying", "standing")
    for kind in ("forest", "boosting"):
        t = train_posture(X, y, trees=3, min_leaf=5, kind=kind, iterations=20, delay=2)
        back = PostureModel.load(t.save(tmp_path / f"{kind}.npz"))
        assert back.delay == 2 and back.training["delay"] == 2 and back.kind == kind
        assert (back.predict(X) == y).mean() > 0.97
    with pytest.raises(ValueError, match="features"):
        train_posture(X[:, :n + 3], y, delay=2)      # not twice a feature set
    with pytest.raises(ValueError, match="look-ahead"):
        train_posture(X, y, delay=-1)
    with pytest.raises(ValueError, match="look-ahead"):
        PostureModel([0, -1, -1], [0.5, 0, 0], [1, -1, -1], [2, -1, -1],
                     np.ones((3, len(POSTURES))), [0], {}, delay=2)   # features without it


@pytest.mark.parametrize("delay, features, message", [
    (-1, "ahead", "delay -1"),
    (2.5, "ahead", "delay 2.5"),
    ("4", "ahead", "delay '4'"),
    (True, "ahead", "delay True"),
    (31, "ahead", "delay 31"),
    (3, "plain", "other features"),          # a delay, but features without the look-ahead
    (0, "ahead", "other features"),          # look-ahead features, but no delay
])
def test_bad_look_ahead_files(tmp_path, delay, features, message):
    from sim.posture import ahead
    p = _ahead_stump(3, len(FEATURES) + 1).save(tmp_path / "a.npz")
    with np.load(p) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(str(arrays["meta"]))
    meta["delay"] = delay
    meta["features"] = list(FEATURES + (ahead(FEATURES) if features == "ahead" else ()))
    arrays["meta"] = np.array(json.dumps(meta))
    with open(p, "wb") as f:
        np.savez(f, **arrays)
    with pytest.raises(PostureModelError, match=message):
        PostureModel.load(p)


def test_a_posture_model_on_the_mask_top_reads_it(tmp_path):
    """A model on the person mask's top too (``train --task posture --joints --boosting
    --mask``) says so, needs the top and the edge flags, and follows them: here a stump on the
    top's height above the joints' higher hand, which tells raised arms from the key points'
    and joints' standing pose."""
    from sim.posture import JOINT_FEATURES, MASK_FEATURES, mask_features, posture_inputs
    now = FEATURES + JOINT_FEATURES + MASK_FEATURES
    col = now.index("mask_top_over_joints_hand")
    counts = np.zeros((3, len(POSTURES)), dtype=int)
    counts[1, POSTURES.index("arms_raised")] = counts[2, POSTURES.index("standing")] = 1
    m = PostureModel([col, -1, -1], [0.3, 0, 0], [1, -1, -1], [2, -1, -1], counts, [0], {},
                     inputs=now)
    back = PostureModel.load(m.save(tmp_path / "m.npz"))
    assert back.reads_mask and back.reads_joints and back.inputs == now
    assert not _stump(0, 0.5, "lying", "standing").reads_mask
    w, c = _track(np.full(6, 1.3))
    top = np.array([2.2, 2.2, 0.8, 0.8, np.nan, 0.8])   # far above the hands (0.65), then not
    edge = np.zeros(6, bool)
    with pytest.raises(ValueError, match="mask's top"):
        postures(back, w, c, 30.0, w)
    got = postures(back, w, c, 30.0, w, top, edge)
    # a NaN top (too small a mask) goes right: this node keeps no NaN direction
    assert list(got) == ["standing"] * 2 + ["arms_raised"] * 2 + ["standing", "arms_raised"]
    x = posture_inputs(w, c, 30.0, w)
    f = mask_features(top, edge, x)
    assert f.shape == (6, len(MASK_FEATURES))
    hand = x[:, len(FEATURES) + FEATURES.index("hand_z")]
    assert np.allclose(f[:4, MASK_FEATURES.index("mask_top_over_joints_hand")],
                       top[:4] - hand[:4])
    assert np.isnan(f[4]).sum() == 8                  # all but the edge flag and its change
    assert f[5, MASK_FEATURES.index("mask_top_change")] == 0.8 - 2.2
    assert posture_inputs(w, c, 30.0, w, 2, top, edge).shape == (6, 2 * len(now))
    with pytest.raises(ValueError, match="need the joints"):
        posture_inputs(w, c, 30.0, None, 0, top, edge)
    with pytest.raises(ValueError, match="one per frame"):
        mask_features(top[:3], edge, x)
    # boosted trees learn from them; a forest, whose file keeps no NaN direction, may not
    X = np.random.default_rng(4).uniform(0, 2, (300, len(now)))
    X[::9, col] = np.nan
    y = np.where(X[:, col] > 0.8, "arms_raised", "standing")
    t = train_posture(X, y, kind="boosting", iterations=20, min_leaf=5)
    assert t.reads_mask and (t.predict(X) == y).mean() > 0.97
    with pytest.raises(ValueError, match="boosted trees"):
        train_posture(X, y, trees=3)


def test_no_key_points_means_no_posture():
    m = _stump(0, 0.5, "lying", "standing")
    w, c = _track(np.full(5, 1.3))
    c[2] = 0
    assert list(postures(m, w, c, 30.0)) == ["standing"] * 2 + ["none"] + ["standing"] * 2


def _npz(path, **over):
    """A posture NPZ file: the stump's arrays with ``over`` replacing some."""
    m = _stump(0, 0.5, "lying", "standing")
    m.save(path)
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays.update(over)
    with open(path, "wb") as f:
        np.savez(f, **arrays)
    return path


@pytest.mark.parametrize("text, message", [
    ("{", "not JSON or NPZ"),
    ('{"format": "x"}', "not a pcnnpose-posture-forest"),
    (json.dumps({"format": "pcnnpose-posture-tree", "features": ["a"],
                 "classes": list(POSTURES)}), "other features"),
])
def test_bad_posture_model_files(tmp_path, text, message):
    p = tmp_path / "bad.json"
    p.write_text(text)
    with pytest.raises(PostureModelError, match=message):
        PostureModel.load(p)


@pytest.mark.parametrize("case, message", [
    ("missing", "cannot read"),
    ("cut", "not a readable NPZ"),
    ("other_format", "not a pcnnpose-posture-forest"),
    ("no_counts", "no counts"),
    ("loop", "inconsistent"),
    ("jump", "inconsistent"),
    ("empty_leaf", "inconsistent"),
    ("nan", "inconsistent"),
    ("roots", "inconsistent"),
    ("features", "other features"),
    ("types", "inconsistent"),
])
def test_bad_posture_npz_files(tmp_path, case, message):
    """Every way a forest file can be wrong is refused with a reason, never used."""
    p = tmp_path / "bad.npz"
    if case == "cut":
        _npz(p)
        p.write_bytes(p.read_bytes()[:60])
    elif case == "other_format":
        np.savez(p, meta=np.array(json.dumps({"format": "pcnnpose-joint-model"})))
    elif case == "no_counts":
        _npz(p)
        with np.load(p) as z:
            arrays = {k: z[k] for k in z.files if k != "counts"}
        np.savez(p, **arrays)
    elif case == "loop":
        _npz(p, left=np.array([0, -1, -1], np.int32))
    elif case == "jump":
        _npz(p, right=np.array([5, -1, -1], np.int32))
    elif case == "empty_leaf":
        _npz(p, counts=np.zeros((3, len(POSTURES)), np.uint32))
    elif case == "nan":
        _npz(p, threshold=np.array([np.nan, 0, 0]))
    elif case == "roots":
        _npz(p, roots=np.array([1], np.int32))
    elif case == "types":
        _npz(p, threshold=np.array(["a", "b", "c"]))
    elif case == "features":
        meta = {"format": "pcnnpose-posture-forest", "features": ["a"], "classes": []}
        _npz(p, meta=np.array(json.dumps(meta)))
    with pytest.raises(PostureModelError, match=message):
        PostureModel.load(p)


def test_shipped_posture_model_loads():
    """The shipped model (session 29): boosted trees with a look-ahead of 4 frames, reading
    the key points' features, their changes, the same of the joints (learned from
    cross-fitted joints) and the person mask's top, each of frame k and of frame k + 4."""
    from sim.posture import JOINT_FEATURES, MASK_FEATURES, POSTURE_DELAY, ahead
    m = PostureModel.load()
    assert m.kind == "boosting" and m.trees == 200 * len(POSTURES) and m.training["frames"] > 1000
    assert m.delay == POSTURE_DELAY == 4
    now = FEATURES + JOINT_FEATURES + MASK_FEATURES
    assert m.inputs == now + ahead(now) and m.reads_joints and m.reads_mask
    used = m.feature[m.feature >= 0] % len(now)
    assert ((used >= len(BASE_FEATURES)) & (used < len(FEATURES))).any()   # the changes
    assert (used >= len(FEATURES)).any() and (used < len(FEATURES)).any()  # joints, key points
    assert (used >= len(FEATURES) + len(JOINT_FEATURES)).any()             # the mask
    assert (m.feature >= len(now)).any() and ((m.feature >= 0) & (m.feature < len(now))).any()
    assert m.training["joints"]["cross_fit"] == 2 and m.training["joints"]["epochs"] == 30


def test_key_points_of_true_parts_land_near_the_joints():
    """The centroid method itself, fed the true part labels of the demo clip: within a few
    centimetres of the joints, and the surface correction brings them closer."""
    from sim.cli import demo_clip
    from sim.dataset import load_clip
    from sim.pose_eval import clip_pose
    clip = load_clip(demo_clip())
    clip.meta["lead_in"] = 0
    with_off = joints_eval([(clip, clip_pose(clip, None, parts=clip.parts))])
    no_off = joints_eval([(clip, clip_pose(clip, None, parts=clip.parts,
                                           offsets=np.zeros(N_PARTS)))])
    assert with_off["mean_error_m"] < 0.08 and with_off["map_10cm"] > 0.75
    assert with_off["mean_error_m"] < no_off["mean_error_m"]
    assert set(with_off["per_joint"]) == set(PART_NAMES)
    assert DEFAULT.width == clip.depth.shape[2]


def test_speeds_do_not_jump_when_the_person_appears():
    from sim.posture import features
    w, c = _track(np.full(12, 1.3))
    c[:3] = 0                                        # nobody in the first three frames
    w[:3] = np.nan
    F = features(w, c, 30.0)
    assert np.abs(F[:, FEATURES.index("speed_z")]).max() < 1e-9
    assert np.abs(F[:, FEATURES.index("speed_xy")]).max() < 1e-9


def test_fall_recall_lists_the_clips_that_start_mid_fall():
    """``posture_eval``'s fall figures: a fall counts as detected when the alarm fires at or
    after its first ``falling`` frame; a clip already falling in its first frame is listed in
    ``starts_mid_fall`` and left out of ``recall_onset_seen`` (not out of ``recall``)."""
    from sim.pose_eval import ClipPose, ClipTruth, posture_eval
    T, fps = 12, 30.0
    # clip name: (first falling frame or None, the frames the alarm fires at)
    clips = {"late": (4, [6]), "later": (5, [9]), "early": (4, [2]), "mid_caught": (0, [5]),
             "mid_missed": (0, []), "calm": (None, [3])}
    items = []
    for name, (first, _) in clips.items():
        post = np.array(["standing"] * T, dtype="<U12")
        if first is not None:
            post[first:first + 3] = "falling"
            post[first + 3:] = "lying"
        truth = ClipTruth(np.zeros((T, N_PARTS, 3)), None, np.ones(T, bool), post, INTR, T)
        pose = ClipPose(np.full((T, N_PARTS, 3), np.nan), np.zeros((T, N_PARTS)),
                        np.full((T, N_PARTS, 3), np.nan), np.zeros(T), 0, fps, name=name,
                        top=np.full(T, np.nan), top_edge=np.zeros(T, bool))
        items.append((truth, pose))
    order = iter(clips.values())

    class Alarm:                                  # fires where the table says, clip by clip
        def run(self, *args, **kwargs):
            return next(order)[1]

    f = posture_eval(items, PostureModel.load(), alarm=Alarm())["fall"]
    assert (f["fall_clips"], f["detected"]) == (5, 3)           # late, later, mid_caught
    assert f["missed"] == ["early", "mid_missed"] and f["false_alarms"] == 2   # early, calm
    assert f["false_alarm_clips"] == ["calm"] and f["recall"] == 0.6
    assert f["starts_mid_fall"] == ["mid_caught", "mid_missed"]
    assert f["recall_onset_seen"] == 0.6667                      # late, later; not early


def test_clip_pose_gives_the_alarm_the_mask_range_and_the_clips_sensor_range(tmp_path):
    """``clip_pose`` gives the fall alarm the mask's median range and the clip's own sensor
    range, and ``posture_eval`` hands them to the alarm."""
    import argparse

    from sim.cli import _parts_model
    from sim.evaluate import clip_paths
    from sim.pose_eval import ClipTruth, clip_pose, max_range_of, posture_eval
    from sim.render_cmd import render
    data = tmp_path / "clips"
    render(argparse.Namespace(out=str(data), preset="demo", clips=1, frames=4, mocap=None,
                              seed=0, lead_in=0))
    (path, clip), = clip_paths(data, None)
    assert max_range_of(clip) == 5.0
    model = _parts_model(None)
    pose = clip_pose(clip, model)
    seen = np.isfinite(pose.top)
    assert seen.any()
    assert np.array_equal(pose.top_range, mask_range(clip.depth, clip.person,
                                                     clip.intrinsics), equal_nan=True)
    assert np.isfinite(pose.top_range).tolist() == seen.tolist()
    assert pose.max_range_m == 5.0
    clip.meta["sensor"] = dict(clip.meta["sensor"], max_range_m=4.0)
    short = clip_pose(clip, model)
    assert short.max_range_m == 4.0

    class Recorder:
        def run(self, *a, **kw):
            self.kw = kw
            return []
    rec = Recorder()
    posture_eval([(ClipTruth.of(clip), short)], PostureModel.load(), alarm=rec)
    assert rec.kw["top_range"] is short.top_range and rec.kw["max_range_m"] == 4.0
    clip.meta["sensor"] = dict(clip.meta["sensor"], max_range_m="far")
    with pytest.raises(ValueError, match="max_range_m"):
        max_range_of(clip)
    clip.meta["sensor"] = dict(clip.meta["sensor"], max_range_m=-1)
    with pytest.raises(ValueError, match="max_range_m"):
        max_range_of(clip)
    del clip.meta["sensor"]
    assert max_range_of(clip) == 5.0
