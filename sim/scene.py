"""Rooms, furniture, movers and the person, rendered into clips with ground truth.

World coordinates: X right, Y forward (away from the camera), Z up, floor Z = 0, camera above
the origin looking along +Y and pitched down. Object ids in the renderer: 0 nothing, 1 the
person, 2-7 room surfaces, 8.. furniture pieces, then the second mover.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .body import BodyShape, Primitive, body_primitives, random_shape
from .camera import SR4000_HFOV_DEG, Camera, Intrinsics, SensorModel
from .motion import Motion, bvh_motion, procedural_motion
from .render import Renderer, label_parts

PERSON_OBJ = 1
FURNITURE_KINDS = ("box", "table", "chair", "shelf")


def _box(centre, size, yaw, obj, albedo) -> Primitive:
    c, s = math.cos(yaw), math.sin(yaw)
    axes = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return Primitive("box", (np.asarray(centre, float), axes, 0.5 * np.asarray(size, float)),
                     obj, albedo)


@dataclass
class Piece:
    """A furniture piece: boxes in its own frame (x, y, z-up, origin on the floor), placed at
    ``pos`` (x, y) with ``yaw``; ``footprint`` is its (width, depth) for placement checks."""

    kind: str
    parts: list  # [(centre (3,), size (3,))] in the piece frame
    footprint: tuple
    pos: np.ndarray
    yaw: float
    obj: int
    albedo: float

    def primitives(self, pos=None) -> list[Primitive]:
        pos = self.pos if pos is None else pos
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        return [_box(rot @ np.asarray(cen) + np.array([pos[0], pos[1], 0.0]), size, self.yaw,
                     self.obj, self.albedo) for cen, size in self.parts]

    def corners(self, pos=None) -> np.ndarray:
        pos = self.pos if pos is None else pos
        w, d = self.footprint
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        pts = np.array([[-w / 2, -d / 2], [w / 2, -d / 2], [w / 2, d / 2], [-w / 2, d / 2]])
        return pts @ np.array([[c, s], [-s, c]]) + pos


def make_piece(kind: str, rng: np.random.Generator, obj: int) -> Piece:
    u = rng.uniform
    albedo = float(u(0.08, 0.85))
    if kind == "box":
        w, d, h = u(0.3, 0.8), u(0.3, 0.7), u(0.25, 0.9)
        parts = [((0, 0, h / 2), (w, d, h))]
    elif kind == "table":
        w, d, h = u(0.7, 1.5), u(0.5, 0.9), u(0.70, 0.78)
        top = 0.035
        leg = 0.05
        parts = [((0, 0, h - top / 2), (w, d, top))]
        for sx in (-1, 1):
            for sy in (-1, 1):
                parts.append(((sx * (w / 2 - leg), sy * (d / 2 - leg), (h - top) / 2),
                              (leg, leg, h - top)))
    elif kind == "chair":
        seat_h = u(0.42, 0.48)
        parts, w, d = chair_parts(seat_h, u(0.42, 0.5))
    elif kind == "shelf":
        w, d, h = u(0.6, 1.2), u(0.28, 0.4), u(1.0, 2.0)
        board = 0.025
        parts = [((-w / 2 + board / 2, 0, h / 2), (board, d, h)),
                 ((w / 2 - board / 2, 0, h / 2), (board, d, h)),
                 ((0, d / 2 - board / 2, h / 2), (w, board, h))]
        n = int(rng.integers(3, 6))
        for k in range(n):
            z = board / 2 + k * (h - board) / (n - 1)
            parts.append(((0, 0, z), (w, d, board)))
    else:
        raise ValueError(f"scene: unknown furniture kind {kind!r}")
    return Piece(kind, parts, (w, d), np.zeros(2), 0.0, obj, albedo)


def chair_parts(seat_h: float, size: float):
    """Seat, four legs and a backrest on the +y side (the sitter faces -y in the chair frame)."""
    w = d = size
    leg, seat = 0.04, 0.04
    parts = [((0, 0, seat_h - seat / 2), (w, d, seat))]
    for sx in (-1, 1):
        for sy in (-1, 1):
            parts.append(((sx * (w / 2 - leg), sy * (d / 2 - leg), (seat_h - seat) / 2),
                          (leg, leg, seat_h - seat)))
    parts.append(((0, d / 2 - 0.02, seat_h + 0.25), (w, 0.04, 0.5)))
    return parts, w, d


def _overlap(a: np.ndarray, b: np.ndarray) -> bool:
    # Separating-axis test for two convex quads in the floor plane.
    for poly in (a, b):
        for i in range(len(poly)):
            edge = poly[(i + 1) % len(poly)] - poly[i]
            axis = np.array([-edge[1], edge[0]])
            pa, pb = a @ axis, b @ axis
            if pa.max() < pb.min() or pb.max() < pa.min():
                return False
    return True


def _hull(pts: np.ndarray) -> np.ndarray:
    """Convex hull (counter-clockwise) of 2D points, Andrew's monotone chain."""
    pts = sorted(map(tuple, pts))

    def half(seq):
        out: list = []
        for p in seq:
            while len(out) >= 2 and ((out[-1][0] - out[-2][0]) * (p[1] - out[-2][1])
                                     - (out[-1][1] - out[-2][1]) * (p[0] - out[-2][0])) <= 0:
                out.pop()
            out.append(p)
        return out

    lower, upper = half(pts), half(reversed(pts))
    return np.array(lower[:-1] + upper[:-1])


@dataclass
class Room:
    half_width: float
    back: float
    behind: float
    ceiling: float
    albedo_floor: float
    albedo_walls: float

    def primitives(self) -> list[Primitive]:
        planes = [((0, 0, 0), (0, 0, 1), 2, self.albedo_floor),
                  ((0, 0, self.ceiling), (0, 0, -1), 3, self.albedo_walls),
                  ((0, self.back, 0), (0, -1, 0), 4, self.albedo_walls),
                  ((0, -self.behind, 0), (0, 1, 0), 5, self.albedo_walls),
                  ((-self.half_width, 0, 0), (1, 0, 0), 6, self.albedo_walls * 0.9),
                  ((self.half_width, 0, 0), (-1, 0, 0), 7, self.albedo_walls * 0.95)]
        return [Primitive("plane", (np.array(p, float), np.array(n, float)), obj, alb)
                for p, n, obj, alb in planes]


@dataclass
class ClipSpec:
    """Everything that decides one clip; the same spec and seed give the same clip."""

    motion: str = "walk"  # a procedural kind, or "bvh"
    bvh: str | None = None  # BVH file name (inside the mocap folder) when motion == "bvh"
    frames: int = 10
    seed: int = 0
    subject: BodyShape | None = None
    clutter: int = 5
    moved_furniture: bool = False
    second_mover: bool = False
    facing: str = "any"  # "camera", "turned" or "any"
    split: str = "train"
    fps: float = 30.0
    # Optional: "depth_m" target distance of the person, "bvh_start" seconds into the BVH clip.
    extra: dict = field(default_factory=dict)


@dataclass
class Scene:
    camera: Camera
    room: Room
    pieces: list
    moving_piece: int | None
    move_path: np.ndarray | None  # (T, 2) positions of the moving piece
    mover: list | None  # per frame: list of primitives of the second mover
    person_joints: np.ndarray  # (T, 15, 3) world
    shape: BodyShape
    facing_deg: float
    source: str
    posture: np.ndarray


#: The least distance (m) between any joint of the person and a wall, over the whole clip.
WALL_CLEARANCE_M = 0.3


def _place_person(motion: Motion, camera: Camera, rng, facing: str, target: float | None):
    """Yaw and offset putting the hips 1.5-4.5 m in front of the camera and, as far as the
    motion allows, every joint inside the image."""
    tan_h = math.tan(math.radians(SR4000_HFOV_DEG / 2))
    intr = camera.intrinsics
    margin = 4.0
    best = None
    target = rng.uniform(1.5, 4.5) if target is None else target
    for _ in range(300):
        if facing == "camera":
            yaw = 180.0 + rng.uniform(-20, 20)
        elif facing == "turned":
            yaw = 180.0 + rng.choice([-1, 1]) * rng.uniform(35, 120)
        else:
            yaw = rng.uniform(-180, 180)
        depth = float(np.clip(target + rng.uniform(-0.4, 0.4), 1.5, 4.5))
        x = rng.uniform(-0.6, 0.6) * depth * tan_h
        c, s = math.cos(math.radians(yaw)), math.sin(math.radians(yaw))
        rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        world = motion.joints @ rot.T + (x, depth, 0.0)
        y = 0.5 * (world[:, 9, 1] + world[:, 10, 1])
        uv = intr.project(camera.world_to_camera(world))
        uv = np.where(np.isfinite(uv), uv, -1e3)
        out_u = np.maximum(margin - uv[..., 0], 0) + np.maximum(uv[..., 0] - (intr.width - 1
                                                                               - margin), 0)
        out_v = np.maximum(margin - uv[..., 1], 0) + np.maximum(uv[..., 1] - (intr.height - 1
                                                                               - margin), 0)
        bad = (100 * (np.maximum(1.5 - y, 0) + np.maximum(y - 4.5, 0)).sum()
               + (out_u + out_v).sum() / 100.0)
        if best is None or bad < best[0]:
            best = (bad, yaw, x, depth)
        if bad == 0:
            break
    return best[1], best[2], best[3]


def build_scene(spec: ClipSpec, mocap_dir: Path | None, n_frames: int) -> Scene:
    rng = np.random.default_rng(spec.seed)
    shape = spec.subject or random_shape(rng, f"S{spec.seed % 1000:03d}")
    # The 34.6 degree vertical field of view spans 0.62 m per metre of distance, so a whole
    # standing adult fits only beyond about 3 m: aim the optical axis at hip height at 3.3 m.
    cam_h = float(rng.uniform(0.8, 1.5))
    pitch = math.degrees(math.atan2(cam_h - 0.9, 3.3)) + float(rng.uniform(-3, 3))
    camera = Camera(intrinsics=Intrinsics(), sensor=SensorModel(fps=spec.fps),
                    height_m=cam_h, pitch_deg=pitch)
    motion_rng = np.random.default_rng(rng.integers(1 << 62))
    if spec.motion == "bvh":
        if spec.bvh is None or mocap_dir is None:
            raise ValueError("scene: a BVH motion needs a mocap folder and a file name")
        motion = bvh_motion(Path(mocap_dir) / spec.bvh, shape, n_frames, spec.fps, motion_rng,
                            start=spec.extra.get("bvh_start"),
                            lead_in=int(spec.extra.get("lead_in", 0)))
    else:
        motion = procedural_motion(spec.motion, shape, n_frames, spec.fps, motion_rng)
    yaw, px, py = _place_person(motion, camera, rng, spec.facing, spec.extra.get("depth_m"))
    c, s = math.cos(math.radians(yaw)), math.sin(math.radians(yaw))
    rot3 = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    joints = motion.joints @ rot3.T + np.array([px, py, 0.0])
    # Living rooms and wards: the back wall 0.8-2.5 m behind the person, so it is usually within
    # the 5 m range and sometimes beyond it (then invalid, as on the real camera's far wall).
    # The room holds the whole motion: a walk or a travelling motion-capture root never passes
    # through a wall (it did in 6 % of the paper preset's clips, and vanished into it).
    half_width = float(rng.uniform(1.8, 3.2))
    back = float(min(py + rng.uniform(0.8, 2.5), 6.5))
    room = Room(half_width=max(half_width, float(np.abs(joints[..., 0]).max()) + WALL_CLEARANCE_M),
                back=max(back, float(joints[..., 1].max()) + WALL_CLEARANCE_M),
                behind=max(0.4, WALL_CLEARANCE_M - float(joints[..., 1].min())),
                ceiling=float(rng.uniform(2.5, 3.0)),
                albedo_floor=float(rng.uniform(0.2, 0.6)),
                albedo_walls=float(rng.uniform(0.5, 0.9)))
    person_xy = 0.5 * (joints[:, 9, :2] + joints[:, 10, :2])
    reach = shape.height_m * 0.45
    keep_lo = person_xy.min(axis=0) - reach
    keep_hi = person_xy.max(axis=0) + reach
    keep_out = np.array([[keep_lo[0], keep_lo[1]], [keep_hi[0], keep_lo[1]],
                         [keep_hi[0], keep_hi[1]], [keep_lo[0], keep_hi[1]]])
    # Between the camera and the person only low pieces, and only sometimes: clutter may hide
    # the feet but should not hide the person.
    sight = _hull(np.vstack([keep_out, [[0.0, 0.0]]]))
    pieces: list[Piece] = []
    obj = 8
    if motion.seat is not None:
        sx, sy, syaw, seat_h = motion.seat
        sxy = rot3[:2, :2] @ np.array([sx, sy]) + (px, py)
        parts, w, d = chair_parts(seat_h, float(rng.uniform(0.42, 0.5)))
        # The chair frame's sitter faces -y; the person faces +y at motion yaw 0.
        pieces.append(Piece("chair", parts, (w, d), sxy, math.radians(yaw + syaw + 180.0), obj,
                            float(rng.uniform(0.1, 0.8))))
        obj += 1
    tan_h = math.tan(math.radians(SR4000_HFOV_DEG / 2))
    placed = [p.corners() for p in pieces]
    for _ in range(spec.clutter):
        kind = FURNITURE_KINDS[int(rng.integers(len(FURNITURE_KINDS)))]
        piece = make_piece(kind, rng, obj)
        for _try in range(40):
            if kind == "shelf" or rng.random() < 0.3:
                # Against a wall: the back wall or a side wall, facing into the room.
                wall = int(rng.integers(3))
                if wall == 0:
                    pos = np.array([rng.uniform(-room.half_width + 0.6, room.half_width - 0.6),
                                    room.back - piece.footprint[1] / 2 - 0.01])
                    pyaw = math.pi
                else:
                    side = 1 if wall == 1 else -1
                    pos = np.array([side * (room.half_width - piece.footprint[1] / 2 - 0.01),
                                    rng.uniform(1.5, room.back - 0.6)])
                    pyaw = -side * math.pi / 2
            else:
                y = rng.uniform(1.0, room.back - 0.5)
                half = min(y * tan_h + 0.3, room.half_width - 0.4)
                pos = np.array([rng.uniform(-half, half), y])
                pyaw = rng.uniform(-math.pi, math.pi)
            piece.pos, piece.yaw = pos, pyaw
            cs = piece.corners()
            inside = (np.abs(cs[:, 0]) <= room.half_width).all() and \
                (cs[:, 1] <= room.back).all() and (cs[:, 1] > 0.6).all()
            low = piece.kind == "box" and max(c[2] + sz[2] / 2 for c, sz in piece.parts) < 0.5
            blocks = _overlap(cs, sight) and not (low and rng.random() < 0.5)
            if inside and not blocks and not _overlap(cs, keep_out) and \
                    not any(_overlap(cs, q) for q in placed):
                pieces.append(piece)
                placed.append(cs)
                obj += 1
                break
    moving, path = None, None
    movable = [i for i, p in enumerate(pieces) if p.kind != "shelf"
               and not (motion.seat is not None and i == 0)]
    if spec.moved_furniture and movable:
        moving = movable[int(rng.integers(len(movable)))]
        pc = pieces[moving]
        away = pc.pos - person_xy.mean(axis=0)
        away = away / max(np.linalg.norm(away), 1e-6)
        dist = rng.uniform(0.25, 0.7)
        k0 = int(rng.integers(0, max(1, n_frames // 2)))
        k1 = min(n_frames, k0 + max(2, int(rng.uniform(0.3, 0.8) * spec.fps)))
        frac = np.clip((np.arange(n_frames) - k0) / max(k1 - k0, 1), 0, 1)
        path = pc.pos + frac[:, None] * dist * away
    mover = None
    if spec.second_mover:
        mover = _second_mover(rng, obj, person_xy, room, n_frames, spec.fps)
    return Scene(camera, room, pieces, moving, path, mover, joints, shape, yaw, motion.source,
                 motion.posture)


def _second_mover(rng, obj, person_xy, room, n_frames, fps):
    # A ball rolling across the floor or a small robot vacuum: moving, but not a person.
    kind = "ball" if rng.random() < 0.5 else "vacuum"
    for _ in range(50):
        y0 = rng.uniform(1.2, room.back - 0.5)
        x0 = rng.uniform(-1.5, 1.5)
        heading = rng.uniform(-math.pi, math.pi)
        speed = rng.uniform(0.6, 2.0) if kind == "ball" else rng.uniform(0.2, 0.4)
        t = np.arange(n_frames) / fps
        xy = np.stack([x0 + math.cos(heading) * speed * t, y0 + math.sin(heading) * speed * t], 1)
        if np.min(np.linalg.norm(xy - person_xy, axis=1)) > 0.7:
            break
    out = []
    albedo = float(rng.uniform(0.2, 0.8))
    if kind == "ball":
        r = rng.uniform(0.1, 0.2)
        for p in xy:
            out.append([Primitive("ellipsoid", (np.array([p[0], p[1], r]), np.eye(3),
                                                np.array([r, r, r])), obj, albedo)])
    else:
        for p in xy:
            out.append([_box((p[0], p[1], 0.05), (0.34, 0.34, 0.09), heading, obj, albedo)])
    return out


def render_clip(spec: ClipSpec, mocap_dir: Path | None, frames: int | None = None,
                stats: dict | None = None, ideal: bool = False) -> dict:
    """Render a clip: arrays in the DESIGN.md 2 layout plus the scene description for meta."""
    import time

    n = spec.frames if frames is None else frames
    if n < 1:
        raise ValueError("scene: a clip needs at least one frame")
    scene = build_scene(spec, mocap_dir, n)
    cam = scene.camera
    renderer = Renderer(cam)
    intr = cam.intrinsics
    sensor_rng = np.random.default_rng([spec.seed, 7])
    static = scene.room.primitives()
    for i, p in enumerate(scene.pieces):
        if i != scene.moving_piece:
            static += p.primitives()
    t_cast = 0.0
    t0 = time.perf_counter()
    base = renderer.cast(static)
    t_cast += time.perf_counter() - t0
    h, w = intr.height, intr.width
    depth = np.zeros((n, h, w), np.uint16)
    amp = np.zeros((n, h, w), np.uint16)
    parts = np.zeros((n, h, w), np.uint8)
    objects = np.zeros((n, h, w), np.uint8)
    for k in range(n):
        t0 = time.perf_counter()
        dyn: list[Primitive] = []
        if scene.moving_piece is not None:
            dyn += scene.pieces[scene.moving_piece].primitives(scene.move_path[k])
        if scene.mover is not None:
            dyn += scene.mover[k]
        body = body_primitives(scene.person_joints[k], scene.shape, PERSON_OBJ)
        first = len(static) + len(dyn)
        hits = renderer.cast(dyn + body, base=base, index_offset=len(static))
        parts[k] = label_parts(renderer, hits, body, first, scene.person_joints[k], PERSON_OBJ)
        t_cast += time.perf_counter() - t0
        objects[k] = np.minimum(hits.obj, 255)
        depth[k], amp[k] = cam.measure(hits.t, hits.albedo, hits.cosi, sensor_rng, ideal=ideal)
    if stats is not None:
        stats["raycast_seconds"] = t_cast
    joints_cam = cam.world_to_camera(scene.person_joints).astype(np.float32)
    posture = scene.posture
    return {
        "depth": depth, "amplitude": amp, "parts": parts, "person": parts > 0,
        "objects": objects, "joints": joints_cam, "joints_world": scene.person_joints,
        "posture": posture, "scene": scene,
    }
