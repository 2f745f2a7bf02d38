"""Motion for the body: procedural keyframed sequences and BVH clips, with posture labels.

A motion is a joint trajectory (T, 15, 3) in a body-local ground frame: Z up, floor at Z = 0,
the person starting near the origin facing +Y. The scene places and turns it in the room.

Posture labels come from rules on the skeleton (``posture_labels``), the same rules for procedural
and motion-capture frames, so a label always means the same thing. See docs/camera.md.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .body import JOINT_NAMES, PROPORTIONS, BodyShape
from .body import J as JI

POSTURES = ("standing", "walking", "sitting", "bending", "lying", "arms_raised", "falling")

# Labels look this far before and after each frame (a fall is only a fall if it ends low).
LABEL_CONTEXT_S = 1.0

PROCEDURAL = ("stand", "walk", "taiji", "two_arm", "arm_raise", "bend", "sit_down", "sit_chair",
              "lie_floor", "lie_down_slow", "fall")


@dataclass
class Motion:
    """Joint positions (T, 15, 3) metres, sampled at ``fps``, plus what the scene must provide."""

    joints: np.ndarray
    fps: float
    source: str
    # Posture label per frame, computed with LABEL_CONTEXT_S of motion on either side.
    posture: np.ndarray
    # (x, y, yaw, seat_height) of a chair the person sits on, in the motion's frame, or None.
    seat: tuple | None = None


# ---------------------------------------------------------------------------------------------
# Procedural skeleton


def _rot(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    x, y, z = axis
    c, s = math.cos(angle), math.sin(angle)
    k = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    return np.eye(3) + s * k + (1 - c) * (k @ k)


def _unit(v, fallback):
    n = np.linalg.norm(v)
    return v / n if n > 1e-9 else np.asarray(fallback, float)


# Distance from each joint to the lowest point of the flesh around it, used to put the body on
# the floor: head, neck, torso, shoulders, elbows, hands, hips, knees, feet (ankle height).
_GROUND_RADIUS = np.array([0.10, 0.05, 0.11, 0.05, 0.05, 0.045, 0.045, 0.035, 0.035,
                           0.07, 0.07, 0.05, 0.05, 0.068, 0.068])

DEFAULT_PARAMS = {
    "x": 0.0, "y": 0.0, "yaw": 0.0, "trunk": 0.0, "lean": 0.0, "twist": 0.0, "lie": 0.0,
    "roll": 0.0, "lift": 0.0,
    "l_sh_flex": 0.0, "l_sh_abd": 8.0, "l_el": 10.0, "r_sh_flex": 0.0, "r_sh_abd": 8.0,
    "r_el": 10.0, "l_hip_flex": 0.0, "l_hip_abd": 3.0, "l_knee": 0.0, "r_hip_flex": 0.0,
    "r_hip_abd": 3.0, "r_knee": 0.0,
}


def pose_from_params(params: dict, shape: BodyShape, ground: bool = True) -> np.ndarray:
    """Joint positions (15, 3) of the procedural skeleton for a dict of angles in degrees.

    Arm angles are relative to the trunk, leg angles to the pelvis: ``*_flex`` raises the segment
    forward, ``*_abd`` sideways, ``*_el`` / ``*_knee`` bend the joint; ``trunk`` bends forward,
    ``lean`` sideways, ``twist`` turns the chest; ``lie`` tips the whole body backwards (90 =
    lying on the back), ``roll`` onto the side. ``ground`` puts the lowest flesh on the floor.
    """
    p = dict(DEFAULT_PARAMS)
    unknown = set(params) - set(p)
    if unknown:
        raise ValueError(f"pose: unknown parameters {sorted(unknown)}")
    p.update(params)
    H = shape.height_m
    pr = PROPORTIONS
    rad = math.radians
    U0, F0, L0 = np.array([0, 0, 1.0]), np.array([0, 1.0, 0]), np.array([-1.0, 0, 0])
    body = _rot(F0, rad(p["roll"])) @ _rot(L0, -rad(p["lie"]))
    U, F, L = body @ U0, body @ F0, body @ L0
    bend = _rot(F, -rad(p["lean"])) @ _rot(L, -rad(p["trunk"]))
    Ut = bend @ U
    twist = _rot(Ut, rad(p["twist"]))
    Ft, Lt = twist @ bend @ F, twist @ bend @ L
    pelvis = np.zeros(3)
    out = np.zeros((15, 3))
    out[JI["neck"]] = pelvis + Ut * (pr["neck_z"] - pr["hip_z"]) * H
    out[JI["torso"]] = pelvis + Ut * (pr["torso_z"] - pr["hip_z"]) * H
    out[JI["head"]] = out[JI["neck"]] + Ut * pr["head_above_neck"] * H
    for side, sign in (("l", 1.0), ("r", -1.0)):
        sh = out[JI["neck"]] + sign * Lt * pr["shoulder_half"] * H
        d_up = (-math.cos(rad(p[f"{side}_sh_flex"])) * Ut
                + math.sin(rad(p[f"{side}_sh_flex"])) * Ft)
        d_up = _rot(Ft, sign * rad(p[f"{side}_sh_abd"])) @ d_up
        el = sh + d_up * pr["upper_arm"] * H
        axis = _unit(np.cross(d_up, Ft), -Lt)
        d_fo = _rot(axis, rad(p[f"{side}_el"])) @ d_up
        out[JI[f"{side}_shoulder"]] = sh
        out[JI[f"{side}_elbow"]] = el
        out[JI[f"{side}_hand"]] = el + d_fo * pr["forearm"] * H
        hip = pelvis + sign * L * pr["hip_half"] * H
        d_th = _rot(L, -rad(p[f"{side}_hip_flex"])) @ -U
        d_th = _rot(F, sign * rad(p[f"{side}_hip_abd"])) @ d_th
        kn = hip + d_th * (pr["hip_z"] - pr["knee_z"]) * H
        d_sh = _rot(L, rad(p[f"{side}_knee"])) @ d_th
        out[JI[f"{side}_hip"]] = hip
        out[JI[f"{side}_knee"]] = kn
        out[JI[f"{side}_foot"]] = kn + d_sh * (pr["knee_z"] - pr["ankle_z"]) * H
    yaw = _rot(U0, rad(p["yaw"]))
    out = out @ yaw.T + np.array([p["x"], p["y"], 0.0])
    if ground:
        out[:, 2] -= (out[:, 2] - _GROUND_RADIUS * shape.scale).min()
    out[:, 2] += p["lift"]
    return out


# ---------------------------------------------------------------------------------------------
# Keyframed sequences. Each returns keyframes [(time_s, partial params)], the interval worth
# sampling most (the event), and the seat it needs. Unspecified parameters carry over from the
# previous keyframe, so each keyframe says only what changes.


def _u(rng, lo, hi):
    return float(rng.uniform(lo, hi))


def _both(prefix_values: dict) -> dict:
    out = {}
    for k, v in prefix_values.items():
        out[f"l_{k}"] = v
        out[f"r_{k}"] = v
    return out


def _seq_stand(rng, shape):
    keys = [(0.0, {})]
    t = 0.0
    for _ in range(4):
        t += _u(rng, 0.8, 1.6)
        keys.append((t, {"lean": _u(rng, -3, 3), "trunk": _u(rng, -2, 5), "l_el": _u(rng, 5, 40),
                         "r_el": _u(rng, 5, 40), "twist": _u(rng, -10, 10)}))
    return keys, None, None


def _seq_taiji(rng, shape):
    # Forms after Yang-style Taiji: commencing, ward-off, single whip, white crane spreads its
    # wings, wave hands like clouds; knees kept bent as in the paper's Fig. 5 examples.
    low = {**_both({"hip_flex": 25.0, "knee": 40.0}), "trunk": 5.0}
    forms = [
        {**_both({"sh_flex": 80.0, "sh_abd": 10.0, "el": 15.0})},
        {**_both({"sh_flex": 40.0, "sh_abd": 10.0, "el": 60.0}), **low},
        {"l_sh_flex": 70.0, "l_el": 90.0, "r_sh_flex": 30.0, "r_el": 70.0, "twist": 25.0, **low},
        {"l_sh_flex": 10.0, "l_sh_abd": 85.0, "l_el": 20.0, "r_sh_flex": 80.0, "r_sh_abd": 40.0,
         "r_el": 60.0, "twist": -20.0, **low},
        {"r_sh_flex": 150.0, "r_sh_abd": 30.0, "r_el": 30.0, "l_sh_flex": 20.0, "l_sh_abd": 20.0,
         "l_el": 30.0, "l_hip_flex": 35.0, "l_knee": 50.0, "r_hip_flex": 10.0, "r_knee": 15.0},
        {"l_sh_flex": 90.0, "l_sh_abd": 30.0, "l_el": 70.0, "r_sh_flex": 40.0, "r_el": 80.0,
         "twist": 30.0, **low},
        {"l_sh_flex": 40.0, "l_el": 80.0, "r_sh_flex": 90.0, "r_sh_abd": 30.0, "r_el": 70.0,
         "twist": -30.0, **low},
    ]
    order = rng.permutation(len(forms))
    keys, t = [(0.0, {})], 0.0
    for i in order:
        t += _u(rng, 1.0, 1.8)
        keys.append((t, forms[i]))
    return keys, None, None


def _seq_two_arm(rng, shape):
    # Static two-arm poses held for about a second, as the second subject in the paper's Fig. 5.
    poses = [
        _both({"sh_abd": 90.0, "el": 0.0}),
        _both({"sh_abd": 150.0, "el": 5.0}),
        _both({"sh_flex": 90.0, "el": 0.0}),
        _both({"sh_flex": 170.0, "sh_abd": 10.0, "el": 0.0}),
        {"l_sh_abd": 150.0, "l_el": 0.0, "r_sh_abd": 20.0, "r_el": 10.0},
        {"r_sh_abd": 90.0, "r_el": 0.0, "l_sh_flex": 90.0, "l_el": 0.0},
        _both({"sh_abd": 30.0, "sh_flex": 10.0, "el": 110.0}),
        _both({"sh_abd": 90.0, "el": 90.0}),
    ]
    keys, t = [(0.0, {})], 0.0
    for i in rng.permutation(len(poses))[:5]:
        t += _u(rng, 0.5, 0.9)
        keys.append((t, poses[i]))
        t += _u(rng, 0.6, 1.2)
        keys.append((t, poses[i]))
    return keys, None, None


def _seq_arm_raise(rng, shape):
    side = rng.choice(["l_", "r_", "both"])
    flex_or_abd = rng.choice(["sh_flex", "sh_abd"])
    top = _u(rng, 140, 175)
    raised = (_both({flex_or_abd: top, "el": 5.0}) if side == "both"
              else {f"{side}{flex_or_abd}": top, f"{side}el": 5.0})
    rest = {k: DEFAULT_PARAMS[k] for k in raised}
    t1 = _u(rng, 0.3, 0.8)
    t2 = t1 + _u(rng, 0.8, 1.4)
    t3 = t2 + _u(rng, 0.8, 1.5)
    return [(0.0, {}), (t1, rest), (t2, raised), (t3, raised), (t3 + 1.0, rest)], (t1, t3), None


def _seq_bend(rng, shape):
    angle = _u(rng, 60, 105)
    hang = {"trunk": angle, **_both({"sh_flex": angle * 0.9, "el": 10.0}),
            **_both({"hip_flex": -5.0, "knee": _u(rng, 0, 20)})}
    t1 = _u(rng, 0.3, 0.8)
    t2 = t1 + _u(rng, 1.0, 1.6)
    t3 = t2 + _u(rng, 0.8, 1.5)
    return [(0.0, {}), (t1, {}), (t2, hang), (t3, hang), (t3 + 1.3, {"trunk": 0.0,
            **_both({"sh_flex": 0.0, "hip_flex": 0.0, "knee": 0.0})})], (t1, t3 + 1.3), None


_SEATED = {"trunk": -5.0, **_both({"hip_flex": 90.0, "knee": 90.0, "hip_abd": 6.0,
                                   "sh_flex": 30.0, "el": 60.0})}


def _seat_for(shape, x=0.0, y=0.0, yaw=0.0):
    # Seat top just under the thighs: pelvis height when seated minus the thigh radius.
    pose = pose_from_params({**_SEATED, "x": x, "y": y, "yaw": yaw}, shape)
    hips = 0.5 * (pose[JI["l_hip"]] + pose[JI["r_hip"]])
    back = np.array([-math.sin(math.radians(yaw)), -math.cos(math.radians(yaw))])
    return (float(hips[0] + 0.1 * back[0]), float(hips[1] + 0.1 * back[1]), yaw,
            float(hips[2] - 0.07 * shape.scale * shape.limb))


def _seq_sit_down(rng, shape):
    # Standing in front of the chair, lowering onto it, staying seated.
    t1 = _u(rng, 0.3, 0.8)
    mid = {"trunk": 35.0, **_both({"hip_flex": 55.0, "knee": 60.0, "sh_flex": 35.0, "el": 40.0}),
           "y": -0.08}
    t2 = t1 + _u(rng, 0.6, 0.9)
    t3 = t2 + _u(rng, 0.5, 0.8)
    seated = {**_SEATED, "y": -0.15}
    keys = [(0.0, {}), (t1, {}), (t2, mid), (t3, seated), (t3 + 2.0, seated)]
    return keys, (t1, t3 + 0.5), _seat_for(shape, y=-0.15)


def _seq_sit_chair(rng, shape):
    keys, t = [(0.0, _SEATED)], 0.0
    for _ in range(4):
        t += _u(rng, 0.8, 1.5)
        keys.append((t, {"trunk": _u(rng, -10, 25), "l_sh_flex": _u(rng, 0, 90),
                         "r_sh_flex": _u(rng, 0, 90), "l_el": _u(rng, 20, 100),
                         "r_el": _u(rng, 20, 100), "twist": _u(rng, -15, 15)}))
    return keys, None, _seat_for(shape)


def _lying(rng, mode=None):
    mode = mode or rng.choice(["back", "back", "front", "side"])
    if mode == "side":
        # On the side the arms lie in front of the chest; abducted they would go through the floor.
        return {"lie": _u(rng, 0, 20), "roll": float(rng.choice([-85.0, 85.0])),
                **_both({"sh_flex": _u(rng, 30, 80), "sh_abd": 0.0, "el": _u(rng, 10, 70),
                         "hip_flex": _u(rng, 10, 40), "knee": _u(rng, 10, 50)})}
    return {"lie": 90.0 if mode == "back" else -90.0,
            **_both({"sh_abd": _u(rng, 10, 60), "el": _u(rng, 5, 40),
                     "hip_flex": _u(rng, 0, 15), "knee": _u(rng, 0, 25)})}


def _seq_lie_floor(rng, shape):
    pose = _lying(rng)
    keys, t = [(0.0, pose)], 0.0
    for _ in range(3):
        t += _u(rng, 1.0, 2.0)
        keys.append((t, {**pose, "l_el": _u(rng, 5, 60), "r_el": _u(rng, 5, 60)}))
    return keys, None, None


def _seq_lie_down_slow(rng, shape):
    # Sit on the floor first, then lie back over a few seconds: slow, so never "falling".
    t1 = _u(rng, 0.3, 0.8)
    squat = {"trunk": 40.0, **_both({"hip_flex": 100.0, "knee": 120.0, "sh_flex": 40.0})}
    floor_sit = {"trunk": 0.0, **_both({"hip_flex": 85.0, "knee": 30.0, "sh_flex": 20.0,
                                        "sh_abd": 30.0, "el": 20.0})}
    t2 = t1 + _u(rng, 1.5, 2.0)
    t3 = t2 + _u(rng, 1.2, 1.8)
    t4 = t3 + _u(rng, 2.5, 3.5)
    return ([(0.0, {}), (t1, {}), (t2, squat), (t3, floor_sit), (t4, _lying(rng, "back")),
             (t4 + 1.0, {})], (t1, t4), None)


def _seq_fall(rng, shape):
    # A fall takes about 0.5-0.9 s from losing balance to the floor, with peak vertical speeds
    # of 2-3 m/s at the hip (fall-detection literature, e.g. Bourke et al. 2007).
    t1 = _u(rng, 0.4, 1.0)
    duration = _u(rng, 0.55, 0.9)
    end = _lying(rng)
    # No keyframe between standing and the floor: smoothstep stops at every keyframe, and a fall
    # does not pause halfway.
    keys = [(0.0, {}), (t1, {}), (t1 + duration, end), (t1 + duration + 2.0, end)]
    return keys, (t1 - 0.1, t1 + duration + 0.3), None


_SEQUENCES = {
    "stand": _seq_stand, "taiji": _seq_taiji, "two_arm": _seq_two_arm,
    "arm_raise": _seq_arm_raise, "bend": _seq_bend, "sit_down": _seq_sit_down,
    "sit_chair": _seq_sit_chair, "lie_floor": _seq_lie_floor,
    "lie_down_slow": _seq_lie_down_slow, "fall": _seq_fall,
}


def _smooth(x):
    return x * x * (3 - 2 * x)


def interpolate_keyframes(keys: list, times: np.ndarray) -> list[dict]:
    """Parameter dicts at ``times``: carry-forward keyframes, smoothstep between them."""
    full, cur = [], dict(DEFAULT_PARAMS)
    for t, kp in keys:
        cur = {**cur, **kp}
        full.append((t, cur))
    kt = np.array([t for t, _ in full])
    out = []
    for t in times:
        i = int(np.searchsorted(kt, t, side="right")) - 1
        if i < 0:
            out.append(full[0][1])
            continue
        if i >= len(full) - 1:
            out.append(full[-1][1])
            continue
        a, b = full[i][1], full[i + 1][1]
        w = _smooth((t - kt[i]) / (kt[i + 1] - kt[i]))
        out.append({k: a[k] + w * (b[k] - a[k]) for k in a})
    return out


def _walk_params(rng, shape, times):
    # Sinusoidal gait: stride frequency and speed from height (Froude-similar walking), arms
    # swinging against the legs, an optional gentle turn.
    speed = _u(rng, 0.8, 1.3) * math.sqrt(shape.scale)
    freq = speed / (1.45 * shape.height_m * 0.45 * 2)
    turn = _u(rng, -25, 25) if rng.random() < 0.5 else 0.0
    phase0 = _u(rng, 0, 2 * math.pi)
    out = []
    x = y = 0.0
    last_t = times[0]
    for t in times:
        yaw = turn * t
        dt = t - last_t
        last_t = t
        x += -math.sin(math.radians(yaw)) * speed * dt
        y += math.cos(math.radians(yaw)) * speed * dt
        ph = 2 * math.pi * freq * t + phase0
        s = math.sin(ph)
        c = math.cos(ph)
        out.append({
            "x": x, "y": y, "yaw": yaw, "trunk": 4.0,
            "l_hip_flex": 22 * s, "r_hip_flex": -22 * s,
            "l_knee": 8 + 30 * max(0.0, c), "r_knee": 8 + 30 * max(0.0, -c),
            "l_sh_flex": -18 * s, "r_sh_flex": 18 * s,
            "l_el": 20 + 10 * max(0.0, -s), "r_el": 20 + 10 * max(0.0, s),
        })
    return out


def procedural_motion(kind: str, shape: BodyShape, n_frames: int, fps: float,
                      rng: np.random.Generator) -> Motion:
    """``n_frames`` of a procedural sequence (one of PROCEDURAL) at ``fps``."""
    if kind not in PROCEDURAL:
        raise ValueError(f"motion: unknown procedural motion {kind!r}; known: "
                         + ", ".join(PROCEDURAL))
    if n_frames < 1:
        raise ValueError("motion: need at least one frame")
    window = (n_frames - 1) / fps
    ctx = int(round(LABEL_CONTEXT_S * fps))
    offsets = np.arange(-ctx, n_frames + ctx) / fps
    if kind == "walk":
        params = _walk_params(rng, shape, offsets)
        seat = None
    else:
        keys, focus, seat = _SEQUENCES[kind](rng, shape)
        total = keys[-1][0]
        if focus is not None and rng.random() < 0.7:
            lo = max(0.0, focus[0] - 0.5 * window)
            hi = max(lo, min(focus[1] - 0.5 * window, total - window))
        else:
            lo, hi = 0.0, max(0.0, total - window)
        start = _u(rng, lo, hi) if hi > lo else lo
        params = interpolate_keyframes(keys, start + offsets)
    joints = np.stack([pose_from_params(p, shape) for p in params])
    posture = posture_labels(joints, fps)[ctx:ctx + n_frames]
    return Motion(joints=joints[ctx:ctx + n_frames], fps=fps, source=f"procedural:{kind}",
                  posture=posture, seat=seat)


# ---------------------------------------------------------------------------------------------
# Posture rules

RULES = {
    # Downward speed of the torso joint (m/s) over about 0.1 s beyond which the person is falling.
    "fall_speed": 1.0,
    # Trunk (mid-hip -> neck) tilt from vertical, degrees.
    "lying_tilt": 60.0, "bending_tilt": 35.0,
    # Torso, head and mid-hip heights below which a tilted body is lying, as fractions of the
    # standing hip height (a deep bend keeps the hips high, a crouch the head).
    "lying_torso_frac": 0.6, "lying_hip_frac": 0.5,
    # A fast drop is a fall only if the torso gets this low (fraction of standing hip height)
    # within fall_window_s afterwards.
    "fall_low_frac": 0.45, "fall_window_s": 1.0,
    # Sitting: upright trunk, thighs tilted beyond this from vertical, hips lowered below this
    # fraction of the standing hip height.
    "sitting_thigh": 50.0, "sitting_hip_frac": 0.8,
    # Walking: horizontal mid-hip speed over 0.25 s (m/s) with the trunk within walk_tilt of
    # vertical (hips also shift when a bend starts).
    "walk_speed": 0.3, "walk_tilt": 20.0,
    # Arms raised: a hand above the shoulder line by this fraction of height.
    "arms_above": 0.03,
}


def _tilt(v):
    return np.degrees(np.arccos(np.clip(v[..., 2] / np.maximum(
        np.linalg.norm(v, axis=-1), 1e-9), -1, 1)))


def posture_labels(joints: np.ndarray, fps: float) -> np.ndarray:
    """Posture name per frame from the 3D skeleton (T, 15, 3), Z up, floor at 0. Rules in order:
    falling, lying, sitting, bending, walking, arms_raised, standing (thresholds in RULES).
    Frames near the ends see less context, so label a longer stretch and crop."""
    p = np.asarray(joints, float)
    T = p.shape[0]
    mid_hip = 0.5 * (p[:, JI["l_hip"]] + p[:, JI["r_hip"]])
    tilt = _tilt(p[:, JI["neck"]] - mid_hip)
    leg = (np.linalg.norm(p[:, JI["l_hip"]] - p[:, JI["l_knee"]], axis=1)
           + np.linalg.norm(p[:, JI["l_knee"]] - p[:, JI["l_foot"]], axis=1))
    height = np.median(np.linalg.norm(p[:, JI["head"]] - p[:, JI["neck"]], axis=1)
                       + np.linalg.norm(p[:, JI["neck"]] - mid_hip, axis=1) + leg)
    hip_stand = float(np.median(leg)) + PROPORTIONS["ankle_z"] * height
    thigh = 0.5 * (_tilt(p[:, JI["l_knee"]] - p[:, JI["l_hip"]])
                   + _tilt(p[:, JI["r_knee"]] - p[:, JI["r_hip"]]))

    def rate(x, span_s):
        k = max(1, int(round(span_s * fps)))
        idx = np.arange(T)
        lo, hi = np.maximum(idx - k, 0), np.minimum(idx + k, T - 1)
        span = np.maximum(hi - lo, 1) / fps
        return (x[hi] - x[lo]) / span[:, None] if x.ndim == 2 else (x[hi] - x[lo]) / span

    vz = rate(p[:, JI["torso"], 2], 0.05) if T > 1 else np.zeros(T)
    vxy = (np.linalg.norm(rate(mid_hip[:, :2], 0.125), axis=1) if T > 1 else np.zeros(T))
    hands = np.maximum(p[:, JI["l_hand"], 2], p[:, JI["r_hand"], 2])
    shoulders = 0.5 * (p[:, JI["l_shoulder"], 2] + p[:, JI["r_shoulder"], 2])
    r = RULES
    labels = np.full(T, "standing", dtype="<U12")
    labels[hands > shoulders + r["arms_above"] * height] = "arms_raised"
    labels[(vxy > r["walk_speed"]) & (tilt < r["walk_tilt"])] = "walking"
    labels[tilt >= r["bending_tilt"]] = "bending"
    labels[(tilt < r["bending_tilt"]) & (thigh > r["sitting_thigh"])
           & (mid_hip[:, 2] < r["sitting_hip_frac"] * hip_stand)] = "sitting"
    labels[(tilt >= r["lying_tilt"])
           & (p[:, JI["torso"], 2] < r["lying_torso_frac"] * hip_stand)
           & (mid_hip[:, 2] < r["lying_hip_frac"] * hip_stand)
           & (p[:, JI["head"], 2] < r["lying_torso_frac"] * hip_stand)] = "lying"
    low = p[:, JI["torso"], 2] < r["fall_low_frac"] * hip_stand
    k = max(1, int(round(r["fall_window_s"] * fps)))
    # ends_low[i]: the torso is low at some frame in i..i+k.
    ends_low = np.array([low[i:i + k + 1].any() for i in range(T)])
    labels[(vz < -r["fall_speed"]) & ends_low] = "falling"
    return labels


@functools.lru_cache(maxsize=32)
def _bvh_joints(path: str):
    # Datasets draw many windows from the same few files; parse and solve each file once.
    from .bvh import load_bvh

    clip = load_bvh(path)
    joints = clip.joints15()
    joints.setflags(write=False)
    return clip.name, joints, clip.frame_time, clip.standing_height()


def bvh_motion(path, shape: BodyShape, n_frames: int, fps: float, rng: np.random.Generator,
               start: float | None = None, lead_in: int = 0) -> Motion:
    """``n_frames`` at ``fps`` from a BVH clip, scaled to the subject's height, starting at a
    random time (or ``start`` seconds), moved so the first frame's hips are above the origin.

    The first ``lead_in`` of the frames come before ``start``; where the BVH clip has no motion
    that early, they hold its first pose (the clip itself must cover the other frames)."""
    name, joints_all, frame_time, stand_height = _bvh_joints(str(Path(path).resolve()))
    n_src = joints_all.shape[0]
    lead_in = max(0, min(int(lead_in), n_frames - 1))
    window = (n_frames - lead_in - 1) / fps
    duration = (n_src - 1) * frame_time
    if window > duration:
        raise ValueError(f"{name}: clip has {duration:.2f} s, {window:.2f} s requested")
    if start is None:
        start = _u(rng, 0.0, duration - window) if duration > window else 0.0
    ctx = int(round(LABEL_CONTEXT_S * fps))
    t = np.clip(start + np.arange(-ctx - lead_in, n_frames - lead_in + ctx) / fps, 0.0,
                duration)
    f = t / frame_time
    i0 = np.clip(np.floor(f).astype(int), 0, n_src - 1)
    i1 = np.minimum(i0 + 1, n_src - 1)
    w = (f - i0)[:, None, None]
    joints = (1 - w) * joints_all[i0] + w * joints_all[i1]
    ratio = shape.height_m / stand_height
    joints = joints * ratio
    # Mocap ankles float 10-15 cm above the capture floor; put the lowest ankle of the whole clip
    # at the body model's ankle height (jumps stay jumps).
    ankles = np.minimum(joints_all[:, JI["l_foot"], 2], joints_all[:, JI["r_foot"], 2]) * ratio
    joints[:, :, 2] -= np.percentile(ankles, 2) - PROPORTIONS["ankle_z"] * shape.height_m
    # Turn the clip so the person faces +Y in its first frame, like the procedural motions.
    left = joints[0, JI["l_hip"]] - joints[0, JI["r_hip"]]
    fwd = np.cross(left, (0.0, 0.0, 1.0))
    heading = math.atan2(-fwd[0], fwd[1])
    joints = joints @ _rot((0, 0, 1.0), -heading).T
    mid = 0.5 * (joints[0, JI["l_hip"]] + joints[0, JI["r_hip"]])
    joints[:, :, :2] -= mid[:2]
    posture = posture_labels(joints, fps)[ctx:ctx + n_frames]
    return Motion(joints=joints[ctx:ctx + n_frames], fps=fps,
                  source=f"bvh:{name}@{start:.3f}s", posture=posture)


__all__ = ["JOINT_NAMES", "POSTURES", "PROCEDURAL", "Motion", "pose_from_params",
           "procedural_motion", "bvh_motion", "posture_labels", "interpolate_keyframes"]
