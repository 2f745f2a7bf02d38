"""The 15-joint body: names, skeleton graph, per-subject shape, and its capsules/ellipsoids.

Joint k (0-based) is body part k + 1 (DESIGN.md 2); part 0 is "not the person". A rendered person
pixel takes the part of the nearest joint among the joints its primitive spans (a forearm capsule
spans elbow and hand), so the parts are the body regions nearest each joint without a hand in front
of the chest turning chest pixels into hand pixels.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

JOINT_NAMES = (
    "head", "neck", "torso", "l_shoulder", "r_shoulder", "l_elbow", "r_elbow", "l_hand", "r_hand",
    "l_hip", "r_hip", "l_knee", "r_knee", "l_foot", "r_foot",
)
PART_NAMES = JOINT_NAMES
J = {name: i for i, name in enumerate(JOINT_NAMES)}
N_JOINTS = len(JOINT_NAMES)

# The kinematic tree (child, parent).
SKELETON_EDGES = (
    ("head", "neck"), ("neck", "torso"),
    ("l_shoulder", "neck"), ("r_shoulder", "neck"),
    ("l_elbow", "l_shoulder"), ("r_elbow", "r_shoulder"),
    ("l_hand", "l_elbow"), ("r_hand", "r_elbow"),
    ("l_hip", "torso"), ("r_hip", "torso"),
    ("l_knee", "l_hip"), ("r_knee", "r_hip"),
    ("l_foot", "l_knee"), ("r_foot", "r_knee"),
)
# Parts that share a rigid segment touch although they are not parent and child in the tree:
# the chest carries neck, torso and both shoulders; the pelvis carries both hips.
SEGMENT_NEIGHBOURS = (
    ("l_shoulder", "torso"), ("r_shoulder", "torso"), ("l_hip", "r_hip"),
)


def part_neighbours() -> frozenset[frozenset[int]]:
    """Pairs of part ids (1..15) allowed to touch on the body surface."""
    pairs = SKELETON_EDGES + SEGMENT_NEIGHBOURS
    return frozenset(frozenset((J[a] + 1, J[b] + 1)) for a, b in pairs)


@dataclass(frozen=True)
class BodyShape:
    """Per-subject shape: standing height, girth (torso width/depth scale), limb thickness."""

    subject: str = "S00"
    height_m: float = 1.75
    girth: float = 1.0
    limb: float = 1.0
    albedo_skin: float = 0.55
    albedo_top: float = 0.5
    albedo_bottom: float = 0.35
    albedo_shoes: float = 0.2

    def __post_init__(self):
        if not 1.0 <= self.height_m <= 2.3:
            raise ValueError(f"body: implausible height {self.height_m} m")
        if not (0.5 <= self.girth <= 2.0 and 0.5 <= self.limb <= 2.0):
            raise ValueError("body: girth and limb must be within 0.5..2.0")

    @property
    def scale(self) -> float:
        return self.height_m / 1.75

    def to_dict(self) -> dict:
        return asdict(self)


def random_shape(rng: np.random.Generator, subject: str) -> BodyShape:
    """A plausible adult: height 1.50-1.95 m, girth 0.85-1.3, limb thickness 0.85-1.2."""
    return BodyShape(
        subject=subject,
        height_m=float(rng.uniform(1.50, 1.95)),
        girth=float(rng.uniform(0.85, 1.30)),
        limb=float(rng.uniform(0.85, 1.20)),
        albedo_skin=float(rng.uniform(0.35, 0.7)),
        albedo_top=float(rng.uniform(0.15, 0.85)),
        albedo_bottom=float(rng.uniform(0.1, 0.7)),
        albedo_shoes=float(rng.uniform(0.05, 0.4)),
    )


# Segment proportions of standing height (Drillis & Contini via Winter, "Biomechanics and Motor
# Control of Human Movement"): heights of shoulder 0.818, hip (greater trochanter) 0.530,
# knee 0.285, ankle 0.039; upper arm 0.186, forearm 0.146; shoulder width 0.259.
PROPORTIONS = {
    "neck_z": 0.818, "torso_z": 0.67, "hip_z": 0.530, "knee_z": 0.285, "ankle_z": 0.039,
    "head_above_neck": 0.10, "shoulder_half": 0.105, "hip_half": 0.055,
    "upper_arm": 0.186, "forearm": 0.146,
}


@dataclass(frozen=True)
class Primitive:
    """One solid for the ray caster.

    kind "capsule": a, b (3,), radius; "ellipsoid": centre, axes (3x3, columns), radii (3,);
    "box": centre, axes, half (3,); "plane": point, normal (inward-facing room surfaces).
    ``parts`` are the candidate part ids (1..15) for person primitives, () otherwise.
    """

    kind: str
    geom: tuple
    obj: int
    albedo: float
    parts: tuple = ()


def _unit(v, fallback):
    n = np.linalg.norm(v)
    return v / n if n > 1e-9 else np.asarray(fallback, dtype=np.float64)


def _ortho(v, ref, fallback):
    return _unit(v - np.dot(v, ref) * ref, fallback)


def body_primitives(joints: np.ndarray, shape: BodyShape, obj: int = 1) -> list[Primitive]:
    """Capsules and ellipsoids fleshing out one pose (15, 3) in world metres (Z up)."""
    p = np.asarray(joints, dtype=np.float64)
    if p.shape != (N_JOINTS, 3):
        raise ValueError(f"body: joints must be ({N_JOINTS}, 3), got {p.shape}")
    s, g, lt = shape.scale, shape.girth, shape.limb
    mid_hip = 0.5 * (p[J["l_hip"]] + p[J["r_hip"]])
    up = _unit(p[J["neck"]] - mid_hip, (0, 0, 1))
    left = _ortho((p[J["l_shoulder"]] - p[J["r_shoulder"]]) + (p[J["l_hip"]] - p[J["r_hip"]]),
                  up, _ortho(np.array([1.0, 0, 0]), up, (0, 1, 0)))
    fwd = np.cross(left, up)
    prims: list[Primitive] = []

    def capsule(a, b, r, parts, albedo):
        prims.append(Primitive("capsule", (np.asarray(a, float), np.asarray(b, float), float(r)),
                               obj, albedo, tuple(J[n] + 1 for n in parts)))

    def ellipsoid(c, u_axis, radii, parts, albedo):
        u_axis = _unit(u_axis, up)
        l_axis = _ortho(left, u_axis, fwd)
        f_axis = np.cross(l_axis, u_axis)
        axes = np.stack([l_axis, u_axis, f_axis], axis=1)
        prims.append(Primitive("ellipsoid", (np.asarray(c, float), axes,
                                             np.asarray(radii, float)),
                               obj, albedo, tuple(J[n] + 1 for n in parts)))

    head, neck, torso = p[J["head"]], p[J["neck"]], p[J["torso"]]
    ellipsoid(head, head - neck, (0.075 * s, 0.105 * s, 0.095 * s), ("head",), shape.albedo_skin)
    capsule(neck, neck + 0.6 * (head - neck), 0.05 * s * np.sqrt(g), ("neck", "head"),
            shape.albedo_skin)
    trunk = ("neck", "torso", "l_shoulder", "r_shoulder", "l_hip", "r_hip")
    chest_len = np.linalg.norm(torso - neck)
    ellipsoid(neck + 0.7 * (torso - neck), neck - torso,
              (0.15 * s * g, 0.75 * chest_len, 0.105 * s * g), trunk, shape.albedo_top)
    pelvis_len = np.linalg.norm(torso - mid_hip)
    ellipsoid(mid_hip + 0.3 * (torso - mid_hip), torso - mid_hip,
              (0.165 * s * g, 0.7 * pelvis_len, 0.11 * s * g), trunk, shape.albedo_bottom)
    for side in ("l", "r"):
        sh, el, ha = p[J[f"{side}_shoulder"]], p[J[f"{side}_elbow"]], p[J[f"{side}_hand"]]
        hi, kn, fo = p[J[f"{side}_hip"]], p[J[f"{side}_knee"]], p[J[f"{side}_foot"]]
        capsule(neck, sh, 0.05 * s * g, ("neck", f"{side}_shoulder"), shape.albedo_top)
        capsule(sh, el, 0.045 * s * lt, (f"{side}_shoulder", f"{side}_elbow"), shape.albedo_top)
        capsule(el, ha, 0.037 * s * lt, (f"{side}_elbow", f"{side}_hand"), shape.albedo_top)
        capsule(ha, ha + 0.09 * s * _unit(ha - el, -up), 0.035 * s * lt, (f"{side}_hand",),
                shape.albedo_skin)
        capsule(hi, kn, 0.07 * s * lt * np.sqrt(g), (f"{side}_hip", f"{side}_knee"),
                shape.albedo_bottom)
        capsule(kn, fo, 0.05 * s * lt, (f"{side}_knee", f"{side}_foot"), shape.albedo_bottom)
        shin = _unit(fo - kn, -up)
        foot_dir = _ortho(fwd, shin, fwd)
        capsule(fo + 0.02 * s * foot_dir, fo + 0.15 * s * foot_dir, 0.04 * s * lt,
                (f"{side}_foot",), shape.albedo_shoes)
    return prims


def joint_radii(shape: BodyShape) -> np.ndarray:
    """Per joint (15,), the largest distance from the joint to the surface of the flesh around it
    in ``body_primitives``: a joint is visible when the first surface on its pixel's ray is no
    nearer than this in front of it."""
    s, g, lt = shape.scale, shape.girth, shape.limb
    r = {"head": 0.105 * s, "neck": 0.05 * s * np.sqrt(g), "torso": 0.11 * s * g,
         "shoulder": 0.05 * s * g, "elbow": 0.045 * s * lt, "hand": 0.037 * s * lt,
         "hip": 0.11 * s * g, "knee": 0.07 * s * lt * np.sqrt(g), "foot": 0.05 * s * lt}
    return np.array([r[name.split("_")[-1]] for name in JOINT_NAMES])
