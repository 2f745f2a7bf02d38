"""Synthetic SwissRanger SR4000: geometry (intrinsics) and sensor effects.

Camera coordinates: x right, y down, z forward (optical axis), metres. Pixel (u, v) has its centre
at integer coordinates, u = column, v = row. Depth images hold the z coordinate in millimetres
(uint16, 0 = invalid), which is what the SR4000 driver reports in its calibrated Cartesian mode.

Every parameter of the sensor model, its value and its source are listed in ``docs/camera.md``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

# SR4000 datasheet: 176 x 144 pixels, 43.6 x 34.6 degree field of view (standard lens).
SR4000_WIDTH = 176
SR4000_HEIGHT = 144
SR4000_HFOV_DEG = 43.6
SR4000_VFOV_DEG = 34.6


def _focal(pixels: int, fov_deg: float) -> float:
    # The field of view spans the outer pixel edges, i.e. `pixels` pixel widths.
    return (pixels / 2.0) / math.tan(math.radians(fov_deg) / 2.0)


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics; the defaults are the SR4000's, derived from its nominal field of view.

    ``fx = (width / 2) / tan(hfov / 2)``, ``fy = (height / 2) / tan(vfov / 2)``; the principal
    point is the image centre ``((width - 1) / 2, (height - 1) / 2)`` in pixel-centre coordinates.
    """

    width: int = SR4000_WIDTH
    height: int = SR4000_HEIGHT
    fx: float = _focal(SR4000_WIDTH, SR4000_HFOV_DEG)
    fy: float = _focal(SR4000_HEIGHT, SR4000_VFOV_DEG)
    cx: float = (SR4000_WIDTH - 1) / 2.0
    cy: float = (SR4000_HEIGHT - 1) / 2.0

    def __post_init__(self):
        if int(self.width) != self.width or int(self.height) != self.height:
            raise ValueError("intrinsics: width and height must be integers")
        if self.width < 1 or self.height < 1:
            raise ValueError(f"intrinsics: bad frame size {self.width}x{self.height}")
        if not (self.fx > 0 and self.fy > 0):
            raise ValueError("intrinsics: focal lengths must be positive")

    @classmethod
    def from_fov(cls, width: int, height: int, hfov_deg: float = SR4000_HFOV_DEG,
                 vfov_deg: float = SR4000_VFOV_DEG) -> Intrinsics:
        """Pinhole camera of the given size and field of view, principal point at the centre."""
        return cls(width=width, height=height, fx=_focal(width, hfov_deg),
                   fy=_focal(height, vfov_deg), cx=(width - 1) / 2.0, cy=(height - 1) / 2.0)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> Intrinsics:
        try:
            return cls(width=int(d["width"]), height=int(d["height"]), fx=float(d["fx"]),
                       fy=float(d["fy"]), cx=float(d["cx"]), cy=float(d["cy"]))
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"intrinsics: bad or missing field ({e})") from None

    def project(self, points) -> np.ndarray:
        """Camera-frame points (..., 3) in metres -> pixel coordinates (..., 2) as (u, v).

        Points at or behind the camera (z <= 0) give NaN.
        """
        p = np.asarray(points, dtype=np.float64)
        z = p[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            zz = np.where(z > 0, z, np.nan)
            u = self.fx * p[..., 0] / zz + self.cx
            v = self.fy * p[..., 1] / zz + self.cy
        return np.stack([u, v], axis=-1)

    def backproject(self, u, v, depth_mm) -> np.ndarray:
        """Pixels (u, v) and z depth in millimetres -> camera-frame points (..., 3), metres."""
        z = np.asarray(depth_mm, dtype=np.float64) / 1000.0
        x = (np.asarray(u, dtype=np.float64) - self.cx) / self.fx * z
        y = (np.asarray(v, dtype=np.float64) - self.cy) / self.fy * z
        return np.stack(np.broadcast_arrays(x, y, z), axis=-1)

    def ray_directions(self) -> np.ndarray:
        """Unit ray directions (H, W, 3) in camera coordinates, one per pixel centre."""
        u, v = np.meshgrid(np.arange(self.width), np.arange(self.height))
        d = np.stack([(u - self.cx) / self.fx, (v - self.cy) / self.fy,
                      np.ones(u.shape)], axis=-1)
        return d / np.linalg.norm(d, axis=-1, keepdims=True)


SR4000 = Intrinsics()


@dataclass(frozen=True)
class SensorModel:
    """Parameters of the SR4000 measurement model (values and sources in docs/camera.md)."""

    # 30 MHz modulation: unambiguous range c / (2 f) = 4.997 m; the datasheet's calibrated range.
    modulation_hz: float = 30e6
    max_range_m: float = 5.0
    # Modelling choice: nearer than this the sensor saturates or defocuses; treated as invalid.
    min_range_m: float = 0.1
    # Distance is quantised to 14 bits over the full range (about 0.3 mm per step).
    range_bits: int = 14
    # Repeatability at the reference: 4 mm (1 sigma) at 2 m on a 100 % reflective target.
    sigma_ref_m: float = 0.004
    ref_range_m: float = 2.0
    # Amplitude (arbitrary counts) of a 100 % reflective target seen head-on at ref_range_m.
    amp_ref: float = 2000.0
    # Below this amplitude the phase is unusable (too dark / too far / grazing): invalid.
    amp_min: float = 20.0
    # At or above this amplitude the pixel saturates: invalid (and amplitude clipped here).
    amp_sat: float = 30000.0
    # Flying pixels: pixels whose 3x3 neighbourhood spans more than this range mix two returns.
    flying_edge_m: float = 0.10
    # Probability that such an edge pixel is a mixed (flying) pixel.
    flying_prob: float = 0.6
    fps: float = 30.0

    def __post_init__(self):
        if not 0 < self.min_range_m < self.max_range_m:
            raise ValueError("sensor: need 0 < min_range_m < max_range_m")
        if not 1 <= self.range_bits <= 16:
            raise ValueError("sensor: range_bits must be 1..16")
        if self.fps <= 0:
            raise ValueError("sensor: fps must be positive")
        if not 0 <= self.flying_prob <= 1:
            raise ValueError("sensor: flying_prob must be in [0, 1]")

    @property
    def ambiguity_m(self) -> float:
        return 299_792_458.0 / (2.0 * self.modulation_hz)

    @property
    def range_step_m(self) -> float:
        return self.max_range_m / (1 << self.range_bits)

    def amplitude(self, range_m, albedo, cos_incidence) -> np.ndarray:
        """Expected amplitude of a Lambertian return: albedo * cos(incidence) / range^2."""
        r = np.maximum(np.asarray(range_m, dtype=np.float64), 1e-3)
        return self.amp_ref * albedo * np.abs(cos_incidence) * (self.ref_range_m / r) ** 2

    def sigma(self, amplitude) -> np.ndarray:
        """Range noise (1 sigma, metres) for a given amplitude: shot-noise limited, 1/sqrt(A).

        With the amplitude falling as 1/range^2 this grows linearly with distance for a given
        surface, and it grows for dark or oblique surfaces.
        """
        a = np.maximum(np.asarray(amplitude, dtype=np.float64), 1e-6)
        return self.sigma_ref_m * np.sqrt(self.amp_ref / a)

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class Camera:
    """An SR4000 mounted in the room: intrinsics, sensor model and pose.

    The pose is a height above the floor and a downward pitch; world coordinates are X right,
    Y forward (away from the camera, horizontal), Z up, floor at Z = 0, camera above the origin.
    """

    intrinsics: Intrinsics = field(default_factory=Intrinsics)
    sensor: SensorModel = field(default_factory=SensorModel)
    height_m: float = 1.2
    pitch_deg: float = 8.0

    @property
    def position(self) -> np.ndarray:
        return np.array([0.0, 0.0, self.height_m])

    @property
    def rotation(self) -> np.ndarray:
        """3x3 matrix whose columns are the camera x, y, z axes in world coordinates."""
        p = math.radians(self.pitch_deg)
        x = np.array([1.0, 0.0, 0.0])
        z = np.array([0.0, math.cos(p), -math.sin(p)])
        y = np.cross(z, x)
        return np.stack([x, y, z], axis=1)

    def world_to_camera(self, points) -> np.ndarray:
        return (np.asarray(points, dtype=np.float64) - self.position) @ self.rotation

    def camera_to_world(self, points) -> np.ndarray:
        return np.asarray(points, dtype=np.float64) @ self.rotation.T + self.position

    def measure(self, range_m, albedo, cos_incidence, rng: np.random.Generator | None,
                ideal: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Turn true radial ranges (H, W; inf = no return) into SR4000 depth and amplitude.

        ``albedo`` and ``cos_incidence`` are per-pixel surface properties from the renderer.
        With ``ideal=True`` only the range limits and the quantisation apply (no noise, no flying
        pixels, no amplitude validity), which makes exact geometry testable.
        Returns ``(depth_mm uint16, amplitude uint16)``.
        """
        s = self.sensor
        intr = self.intrinsics
        r = np.asarray(range_m, dtype=np.float64)
        if r.shape != (intr.height, intr.width):
            raise ValueError(f"measure: range image {r.shape} does not match intrinsics")
        hit = np.isfinite(r)
        r_safe = np.where(hit, r, s.max_range_m * 10)
        amp = np.where(hit, s.amplitude(r_safe, albedo, cos_incidence), 0.0)
        meas = r_safe.copy()
        if not ideal:
            if rng is None:
                raise ValueError("measure: a numpy Generator is needed unless ideal=True")
            meas, amp = self._flying_pixels(meas, amp, hit, rng)
            meas = meas + rng.standard_normal(meas.shape) * s.sigma(amp)
        step = s.range_step_m
        meas_q = np.round(meas / step) * step
        valid = hit & (meas_q >= s.min_range_m) & (meas_q < s.max_range_m)
        if not ideal:
            valid &= (amp >= s.amp_min) & (amp < s.amp_sat)
        z_per_r = intr_z_over_r(intr)
        depth = np.where(valid, np.round(meas_q * z_per_r * 1000.0), 0)
        amp_out = np.clip(np.round(amp), 0, min(s.amp_sat, 65535))
        return depth.astype(np.uint16), amp_out.astype(np.uint16)

    def _flying_pixels(self, r, amp, hit, rng):
        # A pixel straddling a depth edge integrates light from both surfaces. The ToF sensor
        # measures the phase of the sum of the two return phasors, so the reported range lies
        # between (or, for large gaps, wraps beyond) the two surfaces and the amplitude drops.
        s = self.sensor
        # Returns from beyond the calibrated range are reported invalid rather than wrapped, so
        # they take no part in mixing either.
        hit = hit & (r < s.max_range_m)
        big = np.where(hit, r, np.nan)
        pad = np.pad(big, 1, mode="edge")
        h, w = r.shape
        stack = np.stack([pad[dy:dy + h, dx:dx + w] for dy in range(3) for dx in range(3)])
        finite = np.where(np.isnan(stack), -np.inf, stack)
        rmax = finite.max(axis=0)
        rmin = np.where(np.isnan(stack), np.inf, stack).min(axis=0)
        edge = hit & (rmax - rmin > s.flying_edge_m)
        fly = edge & (rng.random(r.shape) < s.flying_prob)
        if not fly.any():
            return r, amp
        # The other surface is the neighbourhood extreme farther from this pixel's own range.
        r_f, lo, hi = r[fly], rmin[fly], rmax[fly]
        other = np.where(hi - r_f > r_f - lo, hi, lo)
        amp_pad = np.pad(amp, 1, mode="edge")
        amp_stack = np.stack([amp_pad[dy:dy + h, dx:dx + w][fly] for dy in range(3)
                              for dx in range(3)])
        pick = np.argmin(np.abs(finite[:, fly] - other[None]), axis=0)
        amp_other = np.take_along_axis(amp_stack, pick[None], axis=0)[0]
        # The pixel centre lies on its own surface, so the other covers at most half of it.
        frac = rng.uniform(0.0, 0.5, r_f.shape)
        k = 2 * np.pi / s.ambiguity_m
        ph = ((1 - frac) * amp[fly] * np.exp(1j * k * r_f)
              + frac * amp_other * np.exp(1j * k * other))
        r_out, a_out = r.copy(), amp.copy()
        r_out[fly] = np.mod(np.angle(ph), 2 * np.pi) / k
        a_out[fly] = np.abs(ph)
        return r_out, a_out


def intr_z_over_r(intr: Intrinsics) -> np.ndarray:
    """Per-pixel ratio of z depth to radial range along the pixel's ray (H, W)."""
    return intr.ray_directions()[..., 2]
