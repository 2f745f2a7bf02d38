"""BVH motion capture: reader, forward kinematics, and the mapping onto our 15 joints.

Any Euler channel order is supported: channels apply in the order listed, so ``Zrotation
Yrotation Xrotation`` is ``R = Rz @ Ry @ Rx`` acting on column vectors in the parent frame.
A joint's translation is its OFFSET plus its position channels (if any).

Two skeletons are mapped: Reallusion CC_Base (the shared CMU clips: cm, Y up) and the usual
CMU/cgspeed names (Hips, LeftUpLeg, ..., Head). Each of our joints names one source joint; the head
key point is the head centre, placed ``HEAD_CENTRE_M`` beyond the head pivot along the neck.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .body import JOINT_NAMES, PROPORTIONS
from .body import J as JI


class BVHError(ValueError):
    """A BVH file that cannot be read or used."""


class UnknownSkeletonError(BVHError):
    """A BVH skeleton whose joints the name mappings do not cover."""


CC_BASE = {
    "head": "CC_Base_Head", "neck": "CC_Base_NeckTwist01", "torso": "CC_Base_Spine01",
    "l_shoulder": "CC_Base_L_Upperarm", "r_shoulder": "CC_Base_R_Upperarm",
    "l_elbow": "CC_Base_L_Forearm", "r_elbow": "CC_Base_R_Forearm",
    "l_hand": "CC_Base_L_Hand", "r_hand": "CC_Base_R_Hand",
    "l_hip": "CC_Base_L_Thigh", "r_hip": "CC_Base_R_Thigh",
    "l_knee": "CC_Base_L_Calf", "r_knee": "CC_Base_R_Calf",
    "l_foot": "CC_Base_L_Foot", "r_foot": "CC_Base_R_Foot",
}
CMU = {
    "head": "Head", "neck": "Neck", "torso": "Spine",
    "l_shoulder": "LeftArm", "r_shoulder": "RightArm",
    "l_elbow": "LeftForeArm", "r_elbow": "RightForeArm",
    "l_hand": "LeftHand", "r_hand": "RightHand",
    "l_hip": "LeftUpLeg", "r_hip": "RightUpLeg",
    "l_knee": "LeftLeg", "r_knee": "RightLeg",
    "l_foot": "LeftFoot", "r_foot": "RightFoot",
}
MAPPINGS = {"CC_Base": CC_BASE, "CMU": CMU}

# Head pivots sit at the top of the neck; the centre of the head is about this far above.
HEAD_CENTRE_M = 0.08

# Metres per file unit; "auto" picks the one giving a plausible adult height.
UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001, "inch": 0.0254, "cmu": 0.056444}


@dataclass
class BVHJoint:
    name: str
    parent: int
    offset: np.ndarray
    channels: list
    channel_start: int


@dataclass
class BVH:
    """A parsed clip: joints in file order (parents first) and motion (frames, channels)."""

    name: str
    joints: list
    motion: np.ndarray
    frame_time: float
    scale: float = 1.0
    up: str = "y"

    @property
    def n_frames(self) -> int:
        return int(self.motion.shape[0])

    @property
    def fps(self) -> float:
        return 1.0 / self.frame_time

    def names(self) -> list[str]:
        return [j.name for j in self.joints]

    def mapping(self) -> dict:
        """Our joint -> source joint name, from the first mapping that covers this skeleton."""
        have = set(self.names())
        best, best_missing = None, None
        for key, m in MAPPINGS.items():
            missing = [ours for ours in JOINT_NAMES if m[ours] not in have]
            if not missing:
                return m
            if best_missing is None or len(missing) < len(best_missing):
                best, best_missing = key, missing
        raise UnknownSkeletonError(
            f"{self.name}: unknown skeleton; cannot map joints {', '.join(best_missing)} "
            f"(closest mapping: {best}; root joint {self.joints[0].name!r})")

    def positions(self, names: list[str] | None = None) -> dict:
        """World-frame positions (frames, 3) in metres, Z up, for the named joints."""
        idx = {j.name: i for i, j in enumerate(self.joints)}
        wanted = set(self.names()) if names is None else set(names)
        need = set()
        for n in wanted:
            i = idx[n]
            while i >= 0 and i not in need:
                need.add(i)
                i = self.joints[i].parent
        f = self.n_frames
        rot: dict = {}
        pos: dict = {}
        for i in sorted(need):
            j = self.joints[i]
            local_t = np.broadcast_to(j.offset, (f, 3)).copy()
            local_r = np.broadcast_to(np.eye(3), (f, 3, 3)).copy()
            for c, ch in enumerate(j.channels):
                v = self.motion[:, j.channel_start + c]
                axis = "XYZ".index(ch[0])
                if ch.endswith("position"):
                    local_t[:, axis] += v
                else:
                    local_r = local_r @ _axis_rot(axis, np.radians(v))
            if j.parent < 0:
                pos[i], rot[i] = local_t, local_r
            else:
                pr = rot[j.parent]
                pos[i] = pos[j.parent] + np.einsum("fij,fj->fi", pr, local_t)
                rot[i] = pr @ local_r
        to_world = (np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]]) if self.up == "y"
                    else np.eye(3))
        return {n: (pos[idx[n]] @ to_world.T) * self.scale for n in wanted}

    def joints15(self) -> np.ndarray:
        """Our 15 joints (frames, 15, 3) in metres, Z up."""
        m = self.mapping()
        p = self.positions(list(m.values()))
        out = np.stack([p[m[name]] for name in JOINT_NAMES], axis=1)
        along = out[:, JI["head"]] - out[:, JI["neck"]]
        along /= np.maximum(np.linalg.norm(along, axis=1, keepdims=True), 1e-9)
        out[:, JI["head"]] += HEAD_CENTRE_M * along
        return out

    def standing_height(self) -> float:
        """Standing height (m) implied by the bone lengths and our body proportions."""
        return implied_height(self.joints15())


def implied_height(j: np.ndarray) -> float:
    """Standing height implied by a skeleton (frames, 15, 3): leg + trunk + neck-to-head-centre
    lengths over the fraction of height they span in the procedural body."""
    mid_hip = 0.5 * (j[:, JI["l_hip"]] + j[:, JI["r_hip"]])
    chain = (np.linalg.norm(j[:, JI["l_hip"]] - j[:, JI["l_knee"]], axis=1)
             + np.linalg.norm(j[:, JI["l_knee"]] - j[:, JI["l_foot"]], axis=1)
             + np.linalg.norm(j[:, JI["neck"]] - mid_hip, axis=1)
             + np.linalg.norm(j[:, JI["head"]] - j[:, JI["neck"]], axis=1))
    frac = PROPORTIONS["neck_z"] + PROPORTIONS["head_above_neck"] - PROPORTIONS["ankle_z"]
    return float(np.median(chain)) / frac


def _axis_rot(axis: int, a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    r = np.zeros(a.shape + (3, 3))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    r[..., axis, axis] = 1
    r[..., i, i] = c
    r[..., j, j] = c
    r[..., i, j] = -s
    r[..., j, i] = s
    return r


def parse_bvh(text: str, name: str = "<bvh>") -> BVH:
    """Parse BVH text (hierarchy + motion) in file units; raises BVHError on malformed input."""
    head, sep, motion_text = text.partition("MOTION")
    if not sep:
        raise BVHError(f"{name}: no MOTION section")
    tok = head.split()
    if not tok or tok[0] != "HIERARCHY":
        raise BVHError(f"{name}: does not start with HIERARCHY")
    joints: list[BVHJoint] = []
    pos = 1
    n_channels = 0

    def need(k):
        if pos + k > len(tok):
            raise BVHError(f"{name}: hierarchy ends early")

    def number(s):
        try:
            v = float(s)
        except ValueError:
            raise BVHError(f"{name}: expected a number, found {s!r}") from None
        if not math.isfinite(v):
            raise BVHError(f"{name}: non-finite number {s!r}")
        return v

    def parse_joint(parent):
        nonlocal pos, n_channels
        need(3)
        kw, jname = tok[pos], tok[pos + 1]
        if tok[pos + 2] != "{":
            raise BVHError(f"{name}: expected '{{' after {kw} {jname}")
        pos += 3
        need(4)
        if tok[pos] != "OFFSET":
            raise BVHError(f"{name}: joint {jname}: expected OFFSET, found {tok[pos]!r}")
        offset = np.array([number(t) for t in tok[pos + 1:pos + 4]])
        pos += 4
        need(2)
        if tok[pos] != "CHANNELS":
            raise BVHError(f"{name}: joint {jname}: expected CHANNELS, found {tok[pos]!r}")
        try:
            count = int(tok[pos + 1])
        except ValueError:
            raise BVHError(f"{name}: joint {jname}: bad channel count {tok[pos + 1]!r}") from None
        need(2 + count)
        chans = tok[pos + 2:pos + 2 + count]
        for ch in chans:
            if ch not in ("Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation",
                          "Zrotation"):
                raise BVHError(f"{name}: joint {jname}: unknown channel {ch!r}")
        pos += 2 + count
        index = len(joints)
        joints.append(BVHJoint(jname, parent, offset, chans, n_channels))
        n_channels += count
        while True:
            need(1)
            t = tok[pos]
            if t == "}":
                pos += 1
                return
            if t == "JOINT":
                parse_joint(index)
            elif t == "End":
                need(7)
                if tok[pos + 1] != "Site" or tok[pos + 2] != "{" or tok[pos + 3] != "OFFSET":
                    raise BVHError(f"{name}: malformed End Site in {jname}")
                need(8)
                [number(x) for x in tok[pos + 4:pos + 7]]
                if tok[pos + 7] != "}":
                    raise BVHError(f"{name}: malformed End Site in {jname}")
                pos += 8
            else:
                raise BVHError(f"{name}: unexpected {t!r} in joint {jname}")

    if len(tok) < 2 or tok[1] != "ROOT":
        raise BVHError(f"{name}: expected ROOT after HIERARCHY")
    parse_joint(-1)
    if pos != len(tok):
        raise BVHError(f"{name}: unexpected {tok[pos]!r} after the root joint")
    lines = motion_text.strip().split("\n", 2)
    if len(lines) < 2:
        raise BVHError(f"{name}: MOTION section lacks Frames / Frame Time")
    try:
        k1, v1 = lines[0].split(":")
        k2, v2 = lines[1].split(":")
        if k1.strip() != "Frames" or k2.strip() != "Frame Time":
            raise ValueError
        n_frames = int(v1)
        frame_time = float(v2)
    except ValueError:
        raise BVHError(f"{name}: bad 'Frames:' / 'Frame Time:' lines") from None
    if n_frames < 1 or not frame_time > 0:
        raise BVHError(f"{name}: needs >= 1 frame and a positive frame time")
    body = lines[2] if len(lines) > 2 else ""
    try:
        values = np.array(body.split(), dtype=np.float64)
    except ValueError:
        raise BVHError(f"{name}: non-numeric motion data") from None
    if values.size != n_frames * n_channels:
        raise BVHError(f"{name}: motion has {values.size} values, expected {n_frames} frames x "
                       f"{n_channels} channels = {n_frames * n_channels}")
    if not np.isfinite(values).all():
        raise BVHError(f"{name}: non-finite motion values")
    return BVH(name=name, joints=joints, motion=values.reshape(n_frames, n_channels),
               frame_time=frame_time)


def load_bvh(path, units: str = "auto", up: str = "y") -> BVH:
    """Read a BVH file; ``units`` one of UNITS or "auto" (plausible height), ``up`` "y" or "z"."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="strict")
    except UnicodeDecodeError:
        raise BVHError(f"{path}: not a text BVH file") from None
    except OSError as e:
        raise BVHError(f"{path}: cannot read ({e.strerror or e})") from None
    if up not in ("y", "z"):
        raise BVHError(f"{path}: up axis must be 'y' or 'z'")
    clip = parse_bvh(text, name=path.name)
    clip.up = up
    clip.mapping()
    if units == "auto":
        raw = clip.standing_height()
        if not raw > 0:
            raise BVHError(f"{path}: degenerate skeleton (zero bone lengths)")
        clip.scale = min(UNITS.values(), key=lambda s: abs(math.log(raw * s / 1.7)))
    elif units in UNITS:
        clip.scale = UNITS[units]
    else:
        raise BVHError(f"{path}: unknown units {units!r} (one of {', '.join(UNITS)}, auto)")
    return clip
