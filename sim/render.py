"""Vectorised NumPy ray casting of planes, boxes, capsules and ellipsoids.

Each primitive is tested only against the rays inside its projected bounding rectangle (its
bounding sphere projected into the image), and the static room is cast once per clip and reused,
so a frame costs one pass per body primitive over a few hundred rays plus the sensor model.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from .body import N_JOINTS, Primitive
from .camera import SR4000, Camera

_EPS = 1e-6


@dataclass
class Hits:
    """Per-pixel nearest hit: range (m, inf = none), object id, primitive index, surface terms."""

    t: np.ndarray
    obj: np.ndarray
    prim: np.ndarray
    albedo: np.ndarray
    cosi: np.ndarray

    @classmethod
    def empty(cls, h: int, w: int) -> Hits:
        return cls(np.full((h, w), np.inf), np.zeros((h, w), np.int16),
                   np.full((h, w), -1, np.int32), np.zeros((h, w)), np.ones((h, w)))

    def copy(self) -> Hits:
        return Hits(self.t.copy(), self.obj.copy(), self.prim.copy(), self.albedo.copy(),
                    self.cosi.copy())


def _dot(a, b):
    return np.einsum("ij,ij->i", a, b)


def intersect(prim: Primitive, o: np.ndarray, d: np.ndarray):
    """Nearest positive hit distance (N,) (inf = miss) and surface normals (N, 3) for unit rays."""
    kind, g = prim.kind, prim.geom
    n_rays = d.shape[0]
    if kind == "plane":
        point, normal = g
        den = d @ normal
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((point - o) @ normal) / den
        t = np.where((t > _EPS) & (np.abs(den) > 1e-12), t, np.inf)
        return t, np.broadcast_to(normal, (n_rays, 3))
    if kind == "box":
        c, axes, half = g
        ol = (o - c) @ axes
        dl = d @ axes
        dl = np.where(np.abs(dl) < 1e-12, 1e-12, dl)
        t1 = (-half - ol) / dl
        t2 = (half - ol) / dl
        tn = np.minimum(t1, t2)
        tf = np.maximum(t1, t2).min(axis=1)
        face = tn.argmax(axis=1)
        tmin = tn.max(axis=1)
        ok = (tf >= tmin) & (tmin > _EPS)
        t = np.where(ok, tmin, np.inf)
        sign = -np.sign(dl[np.arange(n_rays), face])
        return t, axes.T[face] * sign[:, None]
    if kind == "capsule":
        a, b, r = g
        ba = b - a
        baba = ba @ ba
        oa = o - a
        bard = d @ ba
        baoa = oa @ ba
        rdoa = d @ oa
        oaoa = oa @ oa
        qa = baba - bard * bard
        qb = baba * rdoa - baoa * bard
        qc = baba * oaoa - baoa * baoa - r * r * baba
        h = qb * qb - qa * qc
        with np.errstate(divide="ignore", invalid="ignore"):
            tc = (-qb - np.sqrt(np.maximum(h, 0))) / qa
        y = baoa + tc * bard
        tc = np.where((h >= 0) & (qa > 1e-12) & (y > 0) & (y < baba) & (tc > _EPS), tc, np.inf)
        t = tc
        for end in (a, b):
            oc = o - end
            hb = d @ oc
            hs = hb * hb - (oc @ oc - r * r)
            ts = -hb - np.sqrt(np.maximum(hs, 0))
            t = np.minimum(t, np.where((hs >= 0) & (ts > _EPS), ts, np.inf))
        p = o + d * np.where(np.isfinite(t), t, 0)[:, None]
        s = np.clip(((p - a) @ ba) / max(baba, 1e-12), 0, 1)
        return t, p - (a + s[:, None] * ba)
    if kind == "ellipsoid":
        c, axes, radii = g
        ol = ((o - c) @ axes) / radii
        dl = (d @ axes) / radii
        qa = _dot(dl, dl)
        qb = dl @ ol
        qc = ol @ ol - 1.0
        h = qb * qb - qa * qc
        t = (-qb - np.sqrt(np.maximum(h, 0))) / qa
        t = np.where((h >= 0) & (t > _EPS), t, np.inf)
        pl = ol + dl * np.where(np.isfinite(t), t, 0)[:, None]
        return t, (pl / radii) @ axes.T
    raise ValueError(f"render: unknown primitive kind {kind!r}")


def bounding_sphere(prim: Primitive):
    """Centre and radius enclosing the primitive, or None for unbounded planes."""
    g = prim.geom
    if prim.kind == "capsule":
        return 0.5 * (g[0] + g[1]), 0.5 * np.linalg.norm(g[1] - g[0]) + g[2]
    if prim.kind == "ellipsoid":
        return g[0], float(np.max(g[2]))
    if prim.kind == "box":
        return g[0], float(np.linalg.norm(g[2]))
    return None


class Renderer:
    """Casts one camera's rays against primitive lists."""

    def __init__(self, camera: Camera):
        self.camera = camera
        intr = camera.intrinsics
        self.h, self.w = intr.height, intr.width
        self.dirs_cam = intr.ray_directions()
        self.dirs = self.dirs_cam @ camera.rotation.T
        self.origin = camera.position

    def _rect(self, prim: Primitive):
        bs = bounding_sphere(prim)
        if bs is None:
            return 0, self.h, 0, self.w
        c, r = bs
        cc = self.camera.world_to_camera(c)
        if cc[2] - r <= 0.05:
            return 0, self.h, 0, self.w
        intr = self.camera.intrinsics
        corners = cc + r * np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1)
                                     for sz in (-1, 1)])
        uv = intr.project(corners)
        u0 = max(int(np.floor(uv[:, 0].min())), 0)
        u1 = min(int(np.ceil(uv[:, 0].max())) + 1, self.w)
        v0 = max(int(np.floor(uv[:, 1].min())), 0)
        v1 = min(int(np.ceil(uv[:, 1].max())) + 1, self.h)
        return v0, v1, u0, u1

    def cast(self, prims: list[Primitive], base: Hits | None = None, index_offset: int = 0
             ) -> Hits:
        """Nearest hits of ``prims`` over ``base`` (modified copy). Primitive indices stored in
        ``Hits.prim`` are ``index_offset + position in prims``."""
        hits = Hits.empty(self.h, self.w) if base is None else base.copy()
        for i, prim in enumerate(prims):
            v0, v1, u0, u1 = self._rect(prim)
            if v0 >= v1 or u0 >= u1:
                continue
            d = self.dirs[v0:v1, u0:u1].reshape(-1, 3)
            t, n = intersect(prim, self.origin, d)
            tv = hits.t[v0:v1, u0:u1]
            closer = (t < tv.reshape(-1)).reshape(tv.shape)
            if not closer.any():
                continue
            tf = t.reshape(tv.shape)
            tv[closer] = tf[closer]
            hits.obj[v0:v1, u0:u1][closer] = prim.obj
            hits.prim[v0:v1, u0:u1][closer] = index_offset + i
            hits.albedo[v0:v1, u0:u1][closer] = prim.albedo
            nm = n.reshape(tv.shape + (3,))[closer]
            cos = np.abs(np.einsum("ij,ij->i", nm, d.reshape(tv.shape + (3,))[closer]))
            hits.cosi[v0:v1, u0:u1][closer] = cos / np.maximum(np.linalg.norm(nm, axis=1), 1e-12)
        return hits


def label_parts(renderer: Renderer, hits: Hits, person_prims: list[Primitive], first_index: int,
                joints: np.ndarray, person_obj: int = 1) -> np.ndarray:
    """Part id per pixel (uint8): the nearest joint among the hit primitive's candidate joints."""
    parts = np.zeros(hits.t.shape, np.uint8)
    mask = hits.obj == person_obj
    if not mask.any():
        return parts
    allowed = np.zeros((len(person_prims), N_JOINTS), bool)
    for i, prim in enumerate(person_prims):
        allowed[i, [k - 1 for k in prim.parts]] = True
    local = hits.prim[mask] - first_index
    pts = renderer.origin + renderer.dirs[mask] * hits.t[mask][:, None]
    dist = np.linalg.norm(pts[:, None, :] - joints[None, :, :], axis=2)
    dist = np.where(allowed[local], dist, np.inf)
    parts[mask] = (dist.argmin(axis=1) + 1).astype(np.uint8)
    return parts


def bench_render(n_frames: int = 30, seed: int = 0) -> dict:
    """Render a cluttered room with a walking person; frames per second of the whole camera
    (ray casting + labels + sensor model) and of the ray casting alone, on one core."""
    from .scene import ClipSpec, render_clip

    if n_frames < 1:
        raise ValueError("bench_render: n_frames must be >= 1")
    spec = ClipSpec(motion="walk", frames=n_frames, seed=seed, clutter=8,
                    moved_furniture=True, second_mover=True)
    render_clip(spec, mocap_dir=None, frames=2)
    stats: dict = {}
    t0 = time.perf_counter()
    render_clip(spec, mocap_dir=None, stats=stats)
    dt = time.perf_counter() - t0
    return {
        "render_frames": n_frames,
        "render_seconds": dt,
        "render_frames_per_s": n_frames / dt,
        "raycast_frames_per_s": n_frames / max(stats["raycast_seconds"], 1e-9),
        "render_width": SR4000.width,
        "render_height": SR4000.height,
    }

