"""The floor gate (ours, ahead of the PCNN; docs/detection.md): depth pixels on or just above
the floor are set invalid, so the floor cannot link the feet of a person (or a ball rolling on it)
into one segment with a whole slice of floor.

For a camera at height ``h`` pitched down by ``p`` (no roll, depth = z along the optical axis,
as the SR4000 reports it) a pixel of row ``v`` at depth ``Z`` lies ``h - Z * k(v)`` above the floor,
``k(v) = cos(p) * (v - cy) / fy + sin(p)``. So "at most ``floor_mm`` above the floor" is
``Z >= rows[v]`` with one threshold per row, ``rows[v] = ceil((h - floor_mm) / k(v))`` where
``k(v) > 0`` and ``0xFFFF`` (no floor in this row) elsewhere. The table is what the hardware holds.
"""

import math

import numpy as np

__all__ = ["NO_FLOOR", "FLOOR_MM", "floor_rows", "floor_gate", "clip_floor_rows"]

NO_FLOOR = 0xFFFF
#: Height above the floor (mm) below which the gate drops a pixel: above the sensor noise at
#: 5 m (tuned on the training clips, docs/detection.md).
FLOOR_MM = 60


def floor_rows(height_m, pitch_deg, fy, cy, rows, floor_mm):
    """Per-row depth thresholds (uint16 mm) of the floor gate."""
    if not (0 < height_m < 10):
        raise ValueError(f"floor: camera height {height_m} m is not plausible")
    if not (-90 < pitch_deg < 90):
        raise ValueError(f"floor: pitch {pitch_deg} deg is not plausible")
    h = height_m * 1000.0 - floor_mm
    c, s = math.cos(math.radians(pitch_deg)), math.sin(math.radians(pitch_deg))
    out = np.full(rows, NO_FLOOR, dtype=np.int64)
    for v in range(rows):
        k = c * (v - cy) / fy + s
        if k > 1e-9 and h > 0:
            out[v] = min(NO_FLOOR, math.ceil(h / k))
    return out.astype(np.uint16)


def floor_gate(depth, rows):
    """``depth`` with the floor pixels (``depth >= rows[v]``) set to 0 (invalid)."""
    d = np.asarray(depth)
    rows = np.asarray(rows, dtype=np.int64)
    if rows.shape != (d.shape[-2],):
        raise ValueError(f"floor: {rows.size} row thresholds for frames of {d.shape[-2]} rows")
    on = (d.astype(np.int64) >= rows[..., :, None]) & (d > 0)
    return np.where(on, 0, d).astype(np.uint16)


def clip_floor_rows(meta, intrinsics, floor_mm=FLOOR_MM):
    """The floor table of a clip from its recorded camera mounting (``meta["camera"]``), or None
    when the clip does not record one."""
    cam = meta.get("camera") if isinstance(meta, dict) else None
    if not cam or "height_m" not in cam or "pitch_deg" not in cam:
        return None
    return floor_rows(float(cam["height_m"]), float(cam["pitch_deg"]), intrinsics.fy,
                      intrinsics.cy, intrinsics.height, floor_mm)
