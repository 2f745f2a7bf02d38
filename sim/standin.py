"""A small built-in scene generator: the default frames until a rendered clip is given.

A room seen by an SR4000-like camera 1 m above the floor: floor, back wall, a few boxes, and a
person-sized blob (head, torso, legs) walking across, with range-dependent noise and some
invalid pixels. Depth is the Z distance in millimetres, uint16, 0 = invalid. Seeded.
"""

import numpy as np

__all__ = ["standin_clip", "FX", "FY"]

# SR4000 field of view 43.6 x 34.6 degrees over 176 x 144 pixels, pinhole, centred.
FX = 88.0 / np.tan(np.radians(43.6 / 2))
FY = 72.0 / np.tan(np.radians(34.6 / 2))


def _scene(width, height, rng, t, boxes, person_x, person_z):
    cx, cy = (width - 1) / 2, (height - 1) / 2
    fx, fy = FX * width / 176, FY * height / 144
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    cam_h = 1.0
    # Back wall at 4.6 m; the floor where it is nearer.
    z = np.full((height, width), 4.6)
    below = v > cy
    zf = np.where(below, cam_h * fy / np.maximum(v - cy, 1e-6), np.inf)
    z = np.minimum(z, zf)
    # Boxes: fronto-parallel faces standing on the floor.
    for bx, bz, bw, bh in boxes:
        x0 = cx + fx * (bx - bw / 2) / bz
        x1 = cx + fx * (bx + bw / 2) / bz
        y0 = cy + fy * (cam_h - bh) / bz
        y1 = cy + fy * cam_h / bz
        m = (u >= x0) & (u <= x1) & (v >= y0) & (v <= y1)
        z = np.where(m & (bz < z), bz, z)
    # The person: a head ellipse, a torso ellipse and two legs; slightly rounded in depth.
    parts = [  # (x offset, height of centre, half width, half height) in metres
        (0.0, 1.62, 0.10, 0.12),
        (0.0, 1.20, 0.20, 0.33),
        (-0.09 + 0.05 * np.sin(t), 0.45, 0.07, 0.45),
        (0.09 - 0.05 * np.sin(t), 0.45, 0.07, 0.45),
    ]
    for ox, hc, hw, hh in parts:
        px = cx + fx * (person_x + ox) / person_z
        py = cy + fy * (cam_h - hc) / person_z
        rx, ry = fx * hw / person_z, fy * hh / person_z
        r2 = ((u - px) / rx) ** 2 + ((v - py) / ry) ** 2
        m = r2 <= 1
        zp = person_z - 0.1 * np.sqrt(np.clip(1 - r2, 0, 1))
        z = np.where(m & (zp < z), zp, z)
    # Noise grows with range (about 1% at 5 m); pixels beyond 5 m and a few dropouts invalid.
    z = z + rng.normal(0, 1, z.shape) * (0.002 + 0.0016 * z)
    mm = np.round(z * 1000)
    mm[(z > 5.0) | (rng.random(z.shape) < 0.01)] = 0
    return np.clip(mm, 0, 65535).astype(np.uint16)


def standin_clip(frames=4, width=176, height=144, seed=0):
    """``frames`` depth frames (T, H, W) uint16 of the stand-in scene."""
    if frames < 1:
        raise ValueError(f"frames must be >= 1, not {frames}")
    rng = np.random.default_rng(seed)
    boxes = [(float(rng.uniform(-1.6, 1.6)), float(rng.uniform(2.8, 4.2)),
              float(rng.uniform(0.4, 0.9)), float(rng.uniform(0.4, 1.2))) for _ in range(3)]
    x0 = float(rng.uniform(-0.8, 0.0))
    z0 = float(rng.uniform(3.0, 4.0))
    out = np.empty((frames, height, width), dtype=np.uint16)
    for k in range(frames):
        # Walking across at about 1 m/s at 30 fps.
        out[k] = _scene(width, height, rng, 0.6 * k, boxes, x0 + 0.033 * k, z0)
    return out
