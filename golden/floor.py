"""The floor gate (ours, ahead of the PCNN; docs/detection.md): depth pixels on or just above
the floor are set invalid, so the floor cannot link the feet of a person (or a ball rolling on it)
into one segment with a whole slice of floor.

For a camera at height ``h`` pitched down by ``p`` (no roll, depth = z along the optical axis,
as the SR4000 reports it) a pixel of row ``v`` at depth ``Z`` lies ``h - Z * k(v)`` above the floor,
``k(v) = cos(p) * (v - cy) / fy + sin(p)``. So "at most ``floor_mm`` above the floor" is
``Z >= rows[v]`` with one threshold per row, ``rows[v] = ceil((h - floor_mm) / k(v))`` where
``k(v) > 0`` and ``0xFFFF`` (no floor in this row) elsewhere. The table is what the hardware holds.

The same geometry gives the detection's *tall* test (``tall_rows``): which pixels lie at least
``tall_mm`` above the floor, one stimulus range per row, so that a mover that is not that tall
anywhere (a moved chair, a ball, a robot vacuum) does not start a person.
"""

import math

import numpy as np

__all__ = ["NO_FLOOR", "FLOOR_MM", "floor_rows", "floor_gate", "clip_floor_rows",
           "tall_rows", "clip_tall_rows", "tall_pixels"]

NO_FLOOR = 0xFFFF
#: Height above the floor (mm) below which the gate drops a pixel: above the sensor noise at
#: 5 m (tuned on the training clips, docs/detection.md).
FLOOR_MM = 60


def _row_slopes(height_m, pitch_deg, fy, cy, rows):
    """``k(v)`` of every row (module docstring), after checking the mounting is plausible."""
    if not (0 < height_m < 10):
        raise ValueError(f"floor: camera height {height_m} m is not plausible")
    if not (-90 < pitch_deg < 90):
        raise ValueError(f"floor: pitch {pitch_deg} deg is not plausible")
    c, s = math.cos(math.radians(pitch_deg)), math.sin(math.radians(pitch_deg))
    return [c * (v - cy) / fy + s for v in range(rows)]


def _mounting(meta):
    """``(height_m, pitch_deg)`` recorded in a clip's meta, or None."""
    cam = meta.get("camera") if isinstance(meta, dict) else None
    if not cam or "height_m" not in cam or "pitch_deg" not in cam:
        return None
    return float(cam["height_m"]), float(cam["pitch_deg"])


def floor_rows(height_m, pitch_deg, fy, cy, rows, floor_mm):
    """Per-row depth thresholds (uint16 mm) of the floor gate."""
    h = height_m * 1000.0 - floor_mm
    out = np.full(rows, NO_FLOOR, dtype=np.int64)
    for v, k in enumerate(_row_slopes(height_m, pitch_deg, fy, cy, rows)):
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
    mount = _mounting(meta)
    if mount is None:
        return None
    return floor_rows(*mount, intrinsics.fy, intrinsics.cy, intrinsics.height, floor_mm)


def tall_rows(height_m, pitch_deg, fy, cy, rows, tall_mm, params):
    """Per-row stimulus ranges ``(lo, hi)`` of the pixels at least ``tall_mm`` above the floor:
    a pixel of row ``v`` with stimulus ``s`` (``golden.pcnn.stimulus`` under the PCNN
    ``params``, 0 = invalid) counts when ``lo <= s <= hi``. The height ``h - Z * k(v)`` (module
    docstring) reaches ``tall_mm`` where ``Z * k(v) <= h - tall_mm``: up to a depth below the
    horizon (``k > 0``), from a depth above it when the camera is lower than ``tall_mm``
    (``k < 0``), everywhere or nowhere otherwise. The depth bound becomes the stimulus of that
    depth, so the test is exact to the stimulus's 2**shift mm steps; ``(255, 0)``: no pixel."""
    from .pcnn import stimulus
    slopes = _row_slopes(height_m, pitch_deg, fy, cy, rows)
    if not 0 < tall_mm < 10000:
        raise ValueError(f"tall: height {tall_mm} mm is not plausible")
    room = height_m * 1000.0 - tall_mm

    def stim(z_mm):
        z = min(0xFFFF, max(1, int(z_mm)))
        return int(stimulus(np.array([z], dtype=np.uint16), params)[0])

    out = []
    for k in slopes:
        if abs(k) <= 1e-9:
            out.append((1, 255) if room >= 0 else (255, 0))
        elif k > 0:
            out.append((stim(math.floor(room / k)), 255) if room > 0 else (255, 0))
        else:
            out.append((1, 255) if room >= 0 else (1, stim(math.ceil(room / k))))
    return tuple(out)


def clip_tall_rows(meta, intrinsics, tall_mm, params):
    """The tall table of a clip from its recorded camera mounting, or () when the clip does not
    record one or ``tall_mm`` is 0 (the test off)."""
    mount = _mounting(meta)
    if not tall_mm or mount is None:
        return ()
    return tall_rows(*mount, intrinsics.fy, intrinsics.cy, intrinsics.height, tall_mm, params)


def tall_pixels(s, rows):
    """Which pixels of a stimulus frame ``s (H, W)`` lie in their row's ``(lo, hi)`` range."""
    s = np.asarray(s, dtype=np.int64)
    t = np.asarray(rows, dtype=np.int64)
    if t.shape != (s.shape[-2], 2):
        raise ValueError(f"tall: {len(rows)} row ranges for frames of {s.shape[-2]} rows")
    return (s >= 1) & (s >= t[:, 0:1]) & (s <= t[:, 1:2])
