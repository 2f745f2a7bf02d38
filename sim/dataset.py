"""Clip files (DESIGN.md 2), the readers, and the ``demo`` / ``paper`` dataset presets.

A clip is one ``.npz``: ``depth (T,H,W) uint16`` mm (0 = invalid), ``amplitude (T,H,W) uint16``,
``parts (T,H,W) uint8`` (0 = not the person, 1..15), ``person (T,H,W) bool``, ``objects (T,H,W)
uint8`` (renderer object ids), ``joints (T,15,3) float32`` metres in camera coordinates,
``posture (T,)`` unicode strings, and ``meta``: a JSON string. Everything loads with
``allow_pickle=False``.
"""

from __future__ import annotations

import json
import os
import sys
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .body import JOINT_NAMES, PART_NAMES, random_shape
from .camera import Intrinsics
from .motion import POSTURES
from .scene import ClipSpec, render_clip

FORMAT = "pcnnpose-clip"
VERSION = 1
REQUIRED = ("depth", "meta")


class ClipError(ValueError):
    """A clip file or folder that cannot be read as a clip."""


@dataclass
class Clip:
    """A loaded clip; ground-truth fields are None when the source has none (PNG folders)."""

    depth: np.ndarray
    meta: dict
    intrinsics: Intrinsics
    fps: float
    amplitude: np.ndarray | None = None
    parts: np.ndarray | None = None
    person: np.ndarray | None = None
    objects: np.ndarray | None = None
    joints: np.ndarray | None = None
    posture: np.ndarray | None = None

    @property
    def frames(self) -> int:
        return int(self.depth.shape[0])


def default_mocap_dir() -> Path:
    """$PCNNPOSE_MOCAP, else ``<repo root>/../shared/mocap`` (repo root = parent of sim/)."""
    env = os.environ.get("PCNNPOSE_MOCAP")
    if env:
        return Path(env)
    return Path(__file__).resolve().parent.parent.parent / "shared" / "mocap"


def save_clip(path, data: dict, meta: dict) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {k: data[k] for k in ("depth", "amplitude", "parts", "person", "objects", "joints")}
    arrays["posture"] = np.asarray(data["posture"], dtype="<U12")
    arrays["meta"] = np.array(json.dumps(meta, sort_keys=True))
    # written under another name and renamed when complete: a render stopped mid-write leaves
    # no truncated clip that a later run would take for a finished one
    partial = path.with_name(path.name + ".partial")
    with open(partial, "wb") as f:
        np.savez_compressed(f, **arrays)
    os.replace(partial, path)
    return path


def _read_npz(path: Path, keys=None) -> tuple[set, dict, dict]:
    """``(field names, arrays, meta)`` of a clip ``.npz``: the arrays named in ``keys`` (None:
    all but the meta), every failure a :class:`ClipError`."""
    try:
        # np.load reads anything else as a .npy array or (refused) a pickle
        if not zipfile.is_zipfile(path):
            raise ClipError(f"{path}: not a readable .npz clip (not a zip archive)")
        with np.load(path, allow_pickle=False) as z:
            names = set(z.files)
            missing = [k for k in REQUIRED if k not in names]
            if missing:
                raise ClipError(f"{path}: not a clip file (missing {', '.join(missing)})")
            arrays = {k: z[k] for k in (names - {"meta"} if keys is None else keys)}
            raw = z["meta"]
    except ClipError:
        raise
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
        raise ClipError(f"{path}: not a readable .npz clip ({e})") from None
    try:
        meta = json.loads(str(raw))
    except json.JSONDecodeError as e:
        raise ClipError(f"{path}: meta is not JSON ({e})") from None
    if not isinstance(meta, dict):
        raise ClipError(f"{path}: meta is not a JSON object")
    return names, arrays, meta


def clip_header(path) -> tuple[dict, set]:
    """``(meta, field names)`` of a clip ``.npz`` without reading its frames."""
    path = Path(path)
    if not path.is_file():
        raise ClipError(f"{path}: no such clip file")
    names, _, meta = _read_npz(path, keys=())
    return meta, names


def load_clip(path) -> Clip:
    """Read a clip ``.npz`` or a folder of 16-bit PNG depth images (sorted by name)."""
    path = Path(path)
    if path.is_dir():
        return _load_png_folder(path)
    if not path.exists():
        raise ClipError(f"{path}: no such clip file or folder")
    _, arrays, meta = _read_npz(path)
    depth = arrays.pop("depth")
    if depth.ndim != 3 or depth.dtype != np.uint16:
        raise ClipError(f"{path}: depth must be (T,H,W) uint16, got {depth.shape} {depth.dtype}")
    intr = Intrinsics.from_dict(meta["intrinsics"]) if "intrinsics" in meta else \
        Intrinsics.from_fov(depth.shape[2], depth.shape[1])
    if (intr.height, intr.width) != depth.shape[1:]:
        raise ClipError(f"{path}: intrinsics {intr.width}x{intr.height} do not match depth "
                        f"{depth.shape[2]}x{depth.shape[1]}")
    t = depth.shape[0]
    for k, v in arrays.items():
        if v.shape[:1] != (t,):
            raise ClipError(f"{path}: field {k} has {v.shape[0] if v.ndim else 0} frames, "
                            f"depth has {t}")
    return Clip(depth=depth, meta=meta, intrinsics=intr, fps=float(meta.get("fps", 30.0)),
                **{k: arrays.get(k) for k in ("amplitude", "parts", "person", "objects",
                                              "joints", "posture")})


def _load_png_folder(path: Path) -> Clip:
    from PIL import Image, UnidentifiedImageError

    files = sorted(p for p in path.iterdir() if p.suffix.lower() == ".png")
    if not files:
        raise ClipError(f"{path}: folder holds no .png depth images")
    frames = []
    for f in files:
        try:
            with Image.open(f) as im:
                if im.mode not in ("I;16", "I;16B", "I;16L", "I"):
                    raise ClipError(f"{f}: not a 16-bit greyscale PNG (mode {im.mode})")
                a = np.asarray(im)
        except (UnidentifiedImageError, OSError) as e:
            raise ClipError(f"{f}: unreadable PNG ({e})") from None
        if a.min() < 0 or a.max() > 65535:
            raise ClipError(f"{f}: values outside 0..65535")
        frames.append(a.astype(np.uint16))
    shapes = {fr.shape for fr in frames}
    if len(shapes) != 1:
        raise ClipError(f"{path}: PNG frames differ in size: {sorted(shapes)}")
    depth = np.stack(frames)
    h, w = depth.shape[1:]
    intr = Intrinsics() if (w, h) == (Intrinsics().width, Intrinsics().height) else \
        Intrinsics.from_fov(w, h)
    meta = {"format": FORMAT, "source": f"png:{path}", "intrinsics": intr.to_dict(),
            "fps": 30.0, "frames": len(frames)}
    return Clip(depth=depth, meta=meta, intrinsics=intr, fps=30.0)


def clip_meta(spec: ClipSpec, data: dict) -> dict:
    scene = data["scene"]
    cam = scene.camera
    return {
        "format": FORMAT, "version": VERSION,
        "intrinsics": cam.intrinsics.to_dict(), "fps": spec.fps,
        "frames": int(data["depth"].shape[0]),
        "source": "synthetic " + scene.source, "subject": scene.shape.to_dict(),
        "scene_seed": spec.seed, "split": spec.split,
        "lead_in": int(spec.extra.get("lead_in", 0)),
        "conditions": {
            "moved_furniture": scene.moving_piece is not None,
            "second_mover": scene.mover is not None,
            "still_person": spec.motion in ("stand", "sit_chair", "lie_floor"),
            "furniture": [p.kind for p in scene.pieces],
            "facing_deg": round(float(scene.facing_deg), 1),
            "motion": spec.motion,
        },
        "camera": {"height_m": cam.height_m, "pitch_deg": cam.pitch_deg,
                   "world": "X right, Y forward, Z up, floor Z=0, camera at (0, 0, height)"},
        "sensor": cam.sensor.to_dict(),
        "joint_names": list(JOINT_NAMES), "part_names": list(PART_NAMES),
        "posture_names": list(POSTURES),
        "objects": {"0": "none", "1": "person", "2-7": "floor, ceiling, walls",
                    "8+": "furniture pieces then the second mover"},
    }


def write_clip(path, spec: ClipSpec, mocap_dir: Path | None, frames: int | None = None) -> Path:
    """Render ``spec`` and write it as one .npz clip."""
    data = render_clip(spec, mocap_dir, frames)
    return save_clip(path, data, clip_meta(spec, data))


def bvh_files(mocap_dir: Path) -> list[str]:
    if not mocap_dir.is_dir():
        return []
    return sorted(p.name for p in mocap_dir.iterdir() if p.suffix.lower() == ".bvh")


def demo_specs(seed: int, mocap_dir: Path | None, frames: int | None) -> list[ClipSpec]:
    """A few short clips: a walk through a cluttered room with a moved piece of furniture, a
    motion-capture clip with a second mover, and a fall."""
    n = frames or 20
    rng = np.random.default_rng([seed, 1])
    files = bvh_files(mocap_dir) if mocap_dir is not None else []
    specs = [ClipSpec(motion="walk", frames=n, seed=seed * 1000 + 1, clutter=9,
                      moved_furniture=True, facing="turned", split="train",
                      extra={"depth_m": 3.0})]
    mocap_pick = [f for f in ("002_06.bvh", "002_01.bvh") if f in files] or files
    if mocap_pick:
        specs.append(ClipSpec(motion="bvh", bvh=mocap_pick[0], frames=n,
                              seed=seed * 1000 + 2, clutter=5, second_mover=True,
                              facing="camera", split="train"))
    else:
        specs.append(ClipSpec(motion="bend", frames=n, seed=seed * 1000 + 2, clutter=5,
                              second_mover=True, facing="camera", split="train"))
    specs.append(ClipSpec(motion="fall", frames=n, seed=seed * 1000 + 3, clutter=4,
                          facing="any", split="train"))
    for s in specs:
        s.subject = random_shape(rng, f"D{len(specs)}")
    return specs


# Procedural motions weighted to give every posture class frames in both splits.
_PAPER_PROCEDURAL = ("walk", "taiji", "two_arm", "arm_raise", "bend", "sit_down", "sit_chair",
                     "lie_floor", "lie_down_slow", "fall", "fall", "stand")


#: Frames rendered before the 10 frames of a paper-preset clip, so that the stages that keep
#: state from frame to frame (detection: the previous frame and the carried person mask) start
#: from a camera that has been running, as it would be in a room. ``meta["lead_in"]``.
PAPER_LEAD_IN = 60


def paper_specs(seed: int, mocap_dir: Path, clips: int | None, frames: int | None,
                lead_in: int = PAPER_LEAD_IN) -> list[ClipSpec]:
    """150 clips x 10 frames: 120 training clips, 30 test clips. Test subjects and test BVH
    files are disjoint from the training ones; about half the clips are motion capture. Each
    clip starts with ``lead_in`` more frames (2 s; ``meta["lead_in"]``) that the evaluations
    run through but do not score."""
    files = bvh_files(mocap_dir)
    if len(files) < 2:
        raise ValueError(f"paper preset: needs at least 2 .bvh files in {mocap_dir} "
                         f"(found {len(files)}); set --mocap DIR or PCNNPOSE_MOCAP")
    n_clips = clips or 150
    n_frames = frames or 10
    rng = np.random.default_rng([seed, 2])
    order = list(rng.permutation(files))
    n_test_files = max(1, round(0.2 * len(order)))
    test_files, train_files = order[:n_test_files], order[n_test_files:]
    train_subjects = [random_shape(rng, f"S{i:02d}") for i in range(8)]
    test_subjects = [random_shape(rng, f"S{i:02d}") for i in range(8, 10)]
    n_test = max(1, round(n_clips * 0.2)) if n_clips > 1 else 0
    specs = []
    for i in range(n_clips):
        split = "test" if i >= n_clips - n_test else "train"
        subjects = test_subjects if split == "test" else train_subjects
        use_bvh = rng.random() < 0.5
        pool = test_files if split == "test" else train_files
        spec = ClipSpec(
            motion="bvh" if use_bvh else str(rng.choice(_PAPER_PROCEDURAL)),
            bvh=str(rng.choice(pool)) if use_bvh else None,
            frames=n_frames + lead_in, seed=seed * 100_000 + i, extra={"lead_in": lead_in},
            subject=subjects[int(rng.integers(len(subjects)))],
            clutter=int(rng.integers(2, 9)), moved_furniture=bool(rng.random() < 0.3),
            second_mover=bool(rng.random() < 0.25),
            facing=str(rng.choice(["camera", "camera", "turned", "any"])), split=split)
        specs.append(spec)
    return specs


def resolve_mocap(mocap: str | None) -> Path:
    return Path(mocap) if mocap else default_mocap_dir()


def build_specs(preset: str, seed: int, mocap: str | None, clips: int | None,
                frames: int | None, lead_in: int | None = None
                ) -> tuple[list[ClipSpec], Path | None]:
    """The clip specs of a preset, and the mocap folder to read BVH files from (or None)."""
    if clips is not None and clips < 1:
        raise ValueError("render: --clips must be >= 1")
    if frames is not None and frames < 1:
        raise ValueError("render: --frames must be >= 1")
    if lead_in is not None and lead_in < 0:
        raise ValueError("render: --lead-in must be >= 0")
    mocap_dir = resolve_mocap(mocap)
    if preset == "demo":
        if not bvh_files(mocap_dir):
            why = "has no .bvh files" if mocap_dir.is_dir() else "not found"
            print(f"note: mocap folder {mocap_dir} {why}; demo uses procedural motion only",
                  file=sys.stderr)
            mocap_dir = None
        specs = demo_specs(seed, mocap_dir, frames)
        if clips is not None:
            specs = (specs * (clips // len(specs) + 1))[:clips]
            specs = [ClipSpec(**{**s.__dict__, "seed": s.seed + 17 * i})
                     for i, s in enumerate(specs)]
        return specs, mocap_dir
    if preset == "paper":
        if not mocap_dir.is_dir():
            raise ValueError(f"paper preset: mocap folder {mocap_dir} not found; "
                             "set --mocap DIR or PCNNPOSE_MOCAP")
        return paper_specs(seed, mocap_dir, clips, frames,
                           PAPER_LEAD_IN if lead_in is None else lead_in), mocap_dir
    raise ValueError(f"render: unknown preset {preset!r} (demo or paper)")


__all__ = ["Clip", "ClipError", "clip_header", "load_clip", "save_clip", "write_clip",
           "build_specs", "PAPER_LEAD_IN", "default_mocap_dir"]
