"""``pcnnpose render`` (write a dataset preset) and ``pcnnpose view`` (draw one clip frame)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from .body import PART_NAMES, SKELETON_EDGES
from .body import J as JI
from .dataset import ClipError, build_specs, load_clip, write_clip


class RenderError(ValueError):
    """Bad arguments or an output that cannot be written."""


def add_render_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, help="output folder for the clips")
    parser.add_argument("--preset", default="demo", choices=("demo", "paper"),
                        help="demo: a few short clips; paper: 150 clips x 10 frames")
    parser.add_argument("--clips", type=int, default=None, help="number of clips")
    parser.add_argument("--frames", type=int, default=None, help="frames per clip")
    parser.add_argument("--lead-in", type=int, default=None, help="paper preset: frames "
                        "rendered before each clip's scored frames (default 60 = 2 s)")
    parser.add_argument("--mocap", default=None,
                        help="folder of BVH clips (default $PCNNPOSE_MOCAP or ../shared/mocap)")
    parser.add_argument("--seed", type=int, default=0, help="dataset seed")


def add_view_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("clip", metavar="CLIP", help="clip .npz or folder of 16-bit PNG depth")
    parser.add_argument("--frame", type=int, default=0, help="frame index (default 0)")
    parser.add_argument("--out", required=True, help="PNG file to write")


def render(args) -> int:
    """Render a preset into ``args.out``: clip_NNN.npz, clip_NNN.png previews, index.json."""
    from tqdm import tqdm

    specs, mocap_dir = build_specs(args.preset, args.seed, args.mocap, args.clips, args.frames,
                                   getattr(args, "lead_in", None))
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise RenderError(f"{out}: cannot create output folder ({e.strerror or e})") from None
    index = []
    for i, spec in enumerate(tqdm(specs, desc=f"render {args.preset}", unit="clip")):
        path = out / f"clip_{i:03d}.npz"
        try:
            write_clip(path, spec, mocap_dir)
        except OSError as e:
            raise RenderError(f"{path}: cannot write ({e.strerror or e})") from None
        clip = load_clip(path)
        write_view(clip, clip.frames // 2, out / f"clip_{i:03d}.png")
        index.append({"file": path.name, "split": spec.split, "frames": clip.frames,
                      "lead_in": int(clip.meta.get("lead_in", 0)),
                      "source": clip.meta["source"], "subject": clip.meta["subject"]["subject"],
                      "postures": sorted(set(clip.posture.tolist()))})
    (out / "index.json").write_text(json.dumps({"preset": args.preset, "seed": args.seed,
                                                "clips": index}, indent=1))
    n_frames = sum(c["frames"] - c["lead_in"] for c in index)
    n_test = sum(c["frames"] - c["lead_in"] for c in index if c["split"] == "test")
    n_lead = sum(c["lead_in"] for c in index)
    lead = f", plus {n_lead} lead-in frames" if n_lead else ""
    print(f"wrote {len(index)} clips, {n_frames} frames ({n_frames - n_test} train, "
          f"{n_test} test{lead}) to {out}")
    return 0


def view(args) -> int:
    clip = load_clip(args.clip)
    if not 0 <= args.frame < clip.frames:
        raise ClipError(f"{args.clip}: frame {args.frame} out of range 0..{clip.frames - 1}")
    write_view(clip, args.frame, Path(args.out))
    print(f"wrote {args.out}")
    return 0


# Part colours: left side warm, right side cool, trunk and head neutral-bright.
PART_COLOURS = np.array([
    (0, 0, 0), (255, 230, 0), (255, 150, 0), (230, 230, 230), (255, 60, 60), (60, 120, 255),
    (200, 0, 80), (0, 70, 200), (255, 120, 200), (0, 220, 255), (160, 90, 40), (60, 180, 60),
    (240, 170, 120), (0, 130, 90), (255, 0, 255), (120, 255, 120),
], dtype=np.uint8)


def _depth_rgb(depth: np.ndarray) -> np.ndarray:
    valid = depth > 0
    out = np.zeros(depth.shape + (3,), np.uint8)
    if not valid.any():
        return out
    lo, hi = np.percentile(depth[valid], [1, 99])
    x = np.clip((depth.astype(float) - lo) / max(hi - lo, 1), 0, 1)
    # Near = warm, far = cool: a simple three-stop ramp, invalid pixels black.
    r = np.clip(1.5 - 2 * x, 0, 1)
    g = np.clip(1 - np.abs(2 * x - 1) * 1.2, 0, 1)
    b = np.clip(2 * x - 0.5, 0, 1)
    out[...] = (np.stack([r, g, b], -1) * 255).astype(np.uint8)
    out[~valid] = 0
    return out


def write_view(clip, k: int, out: Path, scale: int = 3) -> None:
    """Depth, person mask, parts and projected joints side by side, with a parts legend."""
    from PIL import Image, ImageDraw

    depth = clip.depth[k]
    h, w = depth.shape
    panels = [_depth_rgb(depth)]
    titles = ["depth (mm, near=red)"]
    if clip.person is not None:
        m = np.where(clip.person[k][..., None], np.uint8(255), np.uint8(40))
        panels.append(np.repeat(m, 3, axis=2))
        titles.append("person mask")
    if clip.parts is not None:
        panels.append(PART_COLOURS[np.minimum(clip.parts[k], len(PART_COLOURS) - 1)])
        titles.append("body parts")
    gray = np.where(depth > 0, 255 - (depth.astype(float) / max(depth.max(), 1) * 200), 0)
    panels.append(np.repeat(gray.astype(np.uint8)[..., None], 3, axis=2))
    titles.append("joints" if clip.joints is not None else "depth (grey)")
    gap = 4
    top = 14
    legend_h = 28 if clip.parts is not None else 0
    W = len(panels) * w * scale + (len(panels) - 1) * gap
    H = top + h * scale + legend_h + 14
    img = Image.new("RGB", (W, H), (20, 20, 20))
    draw = ImageDraw.Draw(img)
    for i, (p, title) in enumerate(zip(panels, titles, strict=True)):
        x0 = i * (w * scale + gap)
        img.paste(Image.fromarray(p).resize((w * scale, h * scale), Image.NEAREST), (x0, top))
        draw.text((x0 + 2, 1), title, fill=(230, 230, 230))
    if clip.joints is not None:
        x0 = (len(panels) - 1) * (w * scale + gap)
        uv = clip.intrinsics.project(clip.joints[k]) * scale + scale / 2
        pts = {name: uv[i] for i, name in enumerate(PART_NAMES)}
        for a, b in SKELETON_EDGES:
            pa, pb = pts[a], pts[b]
            if np.isfinite(pa).all() and np.isfinite(pb).all():
                draw.line([(x0 + pa[0], top + pa[1]), (x0 + pb[0], top + pb[1])],
                          fill=(255, 255, 0), width=2)
        for name, (u, v) in pts.items():
            if np.isfinite(u) and np.isfinite(v):
                c = tuple(int(x) for x in PART_COLOURS[JI[name] + 1])
                draw.ellipse([x0 + u - 4, top + v - 4, x0 + u + 4, top + v + 4], fill=c,
                             outline=(0, 0, 0))
    y_leg = top + h * scale + 2
    if clip.parts is not None:
        step = W // 8
        for i, name in enumerate(PART_NAMES):
            x = (i % 8) * step + 2
            y = y_leg + (i // 8) * 13
            draw.rectangle([x, y + 2, x + 9, y + 11], fill=tuple(int(c) for c in
                                                              PART_COLOURS[i + 1]))
            draw.text((x + 12, y), name, fill=(230, 230, 230))
    posture = f"  posture: {clip.posture[k]}" if clip.posture is not None else ""
    draw.text((2, H - 13), f"{clip.meta.get('source', '')}  frame {k}/{clip.frames}{posture}",
              fill=(200, 200, 200))
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        img.save(out)
    except (OSError, ValueError) as e:
        raise RenderError(f"{out}: cannot write PNG ({e})") from None
