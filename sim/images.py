"""Pictures of frames and results (PNG), for ``sim --images`` and the docs."""

from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

__all__ = ["depth_rgb", "labels_rgb", "mask_over", "save_row", "PART_COLOURS", "parts_rgb",
           "BONES", "skeleton_over"]

#: One colour per body part (DESIGN.md 2 order); the person's left side in cooler tones.
PART_COLOURS = (
    (0, 0, 0),
    (255, 220, 60), (255, 150, 40), (200, 60, 60),      # head, neck, torso
    (60, 120, 255), (255, 90, 200),                      # l_shoulder, r_shoulder
    (40, 200, 255), (255, 60, 120),                      # l_elbow, r_elbow
    (80, 255, 200), (255, 120, 60),                      # l_hand, r_hand
    (120, 80, 255), (230, 40, 230),                      # l_hip, r_hip
    (60, 200, 90), (200, 200, 40),                       # l_knee, r_knee
    (40, 120, 60), (160, 110, 40),                       # l_foot, r_foot
)


def parts_rgb(part):
    """Part ids (0 = not the person) -> RGB with :data:`PART_COLOURS`."""
    lut = np.asarray(PART_COLOURS, dtype=np.uint8)
    return lut[np.clip(np.asarray(part, dtype=np.int64), 0, len(lut) - 1)]


def depth_rgb(depth, near=500, far=5000):
    """uint16 mm -> RGB: near is warm and bright, far is dark blue, invalid is black."""
    d = np.asarray(depth, dtype=np.float64)
    x = np.clip((far - d) / (far - near), 0, 1)
    rgb = np.stack([np.clip(1.5 * x - 0.2, 0, 1), np.clip(1.6 * x * (1 - x) * 2, 0, 1),
                    np.clip(1.0 - 1.3 * x, 0, 1) * 0.8 + 0.1], axis=-1)
    rgb[d == 0] = 0
    return (rgb * 255).astype(np.uint8)


def labels_rgb(labels, background=None):
    """Integer labels -> RGB with a stable pseudo-random colour per label; ``background``
    (a label value) is drawn black."""
    lab = np.asarray(labels, dtype=np.int64)
    h = (lab * 2654435761) & 0xFFFFFF
    rgb = np.stack([(h >> 16) & 255, (h >> 8) & 255, h & 255], axis=-1).astype(np.float64)
    rgb = (64 + rgb * 0.75).astype(np.uint8)
    if background is not None:
        rgb[lab == background] = 0
    return rgb


def mask_over(depth, mask, colour=(255, 40, 40), alpha=0.6):
    """The depth picture with ``mask`` (bool, H x W) painted over it."""
    rgb = depth_rgb(depth).astype(np.float64)
    m = np.asarray(mask, dtype=bool)
    rgb[m] = (1 - alpha) * rgb[m] + alpha * np.asarray(colour, dtype=np.float64)
    return rgb.astype(np.uint8)


def save_row(images, path, scale=2, gap=4):
    """Save RGB images (same height) side by side, each scaled by ``scale``."""
    imgs = [np.asarray(i, dtype=np.uint8) for i in images]
    h = max(i.shape[0] for i in imgs)
    w = sum(i.shape[1] for i in imgs) + gap * (len(imgs) - 1)
    canvas = np.full((h, w, 3), 255, dtype=np.uint8)
    x = 0
    for i in imgs:
        canvas[:i.shape[0], x:x + i.shape[1]] = i
        x += i.shape[1] + gap
    img = Image.fromarray(canvas)
    if scale != 1:
        img = img.resize((w * scale, h * scale), Image.NEAREST)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    img.save(path)


#: Skeleton edges as part-id pairs (1-based, DESIGN.md 2 order).
BONES = ((1, 2), (2, 3), (2, 4), (2, 5), (4, 6), (6, 8), (5, 7), (7, 9), (3, 10), (3, 11),
         (10, 12), (12, 14), (11, 13), (13, 15))


def skeleton_over(depth, uv, present, label=None):
    """The depth picture with the key points ``uv`` (15, 2) pixels, those ``present`` (15,)
    joined by the skeleton's bones, and ``label`` (e.g. the posture) written in a corner."""
    img = Image.fromarray(depth_rgb(depth))
    d = ImageDraw.Draw(img)
    uv = np.asarray(uv, dtype=np.float64)
    ok = np.asarray(present, dtype=bool) & np.isfinite(uv).all(axis=1)
    for a, b in BONES:
        if ok[a - 1] and ok[b - 1]:
            d.line([tuple(uv[a - 1]), tuple(uv[b - 1])], fill=(255, 255, 255), width=1)
    for j in np.flatnonzero(ok):
        x, y = uv[j]
        d.rectangle([x - 1, y - 1, x + 1, y + 1], fill=PART_COLOURS[j + 1])
    if label:
        d.text((2, 1), str(label), fill=(255, 255, 255))
    return np.asarray(img)
