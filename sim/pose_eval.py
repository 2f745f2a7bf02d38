"""Key points in 3D per frame of a clip, and ``pcnnpose eval --task joints`` (docs/keypoints.md).

* Pipeline (golden; the hardware equals it bit for bit up to the key-point sums): the body-part
  tree labels the ROI (the true person pixels, or the golden detection's mask with
  ``roi="detected"``), :func:`golden.keypoints.part_sums` sums each part's weights and moments,
  :func:`golden.keypoints.key_points` turns the centroids into camera coordinates in metres
  with the surface correction.
* Visible joint: its true part covers at least ``VISIBLE_PIXELS`` valid pixels of the frame.
  Invisible joints are neither counted as misses nor scored (a key point reported for one is
  ignored), as in Shotton et al. 2011.
* ``map_10cm``: per joint, the average precision of its key points ranked by confidence (the
  part's weight sum) where a key point is a true positive when within 0.1 m of the visible
  joint (a visible joint without a key point is a miss), averaged over the 15 joints.
  ``accuracy_10cm``: the plain fraction of visible joints with a key point within 0.1 m.
  ``mean_error_m``: mean distance over visible joints that have a key point
  (``coverage`` says what fraction that is).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from golden.keypoints import key_points, part_sums
from golden.params import DEFAULT
from golden.pcnn import stimulus
from golden.tree import N_PARTS, PART_NAMES, Model, classify

__all__ = ["VISIBLE_PIXELS", "HIT_M", "ClipPose", "ClipTruth", "clip_pose", "clip_poses",
           "camera_of", "visible", "person_seen",
           "joints_eval", "with_joints", "surface_offsets", "posture_data", "posture_eval"]

VISIBLE_PIXELS = 10
HIT_M = 0.10
#: Posture frames in which the camera sees the person: at least this many valid true pixels.
SEEN_PIXELS = 100


@dataclass
class ClipPose:
    """Per frame of one clip: key points ``kp`` (T, 15, 3) camera metres (NaN = none), their
    confidence ``conf`` (T, 15) (weight sums), the same in world coordinates ``world`` (Z up,
    floor at 0), the ROI pixel count ``roi_pixels`` (T,), and the height of the ROI's top
    ``top`` (T,), whether the ROI touches the image edge ``top_edge`` (T,) and its median
    range ``top_range`` (T,) (``sim.posture.mask_top``, ``mask_at_edge``, ``mask_range``:
    the fall alarm's second view of a drop) with the camera's range limit ``max_range_m``, the
    clip's ``camera`` mounting, and ``joints`` (T, 15, 3) camera metres, the joint model's
    joints (:func:`with_joints`; None until then)."""

    kp: np.ndarray
    conf: np.ndarray
    world: np.ndarray
    roi_pixels: np.ndarray
    lead_in: int
    fps: float
    name: str = ""
    top: np.ndarray | None = None
    top_edge: np.ndarray | None = None
    camera: object | None = None
    top_range: np.ndarray | None = None
    max_range_m: float | None = None
    joints: np.ndarray | None = None


def camera_of(clip):
    """The clip's camera mounting (``sim.camera.Camera``) from its meta; a clip without one gets
    the default mounting."""
    from .camera import Camera
    cam = clip.meta.get("camera") or {}
    try:
        return Camera(intrinsics=clip.intrinsics, height_m=float(cam.get("height_m", 1.2)),
                      pitch_deg=float(cam.get("pitch_deg", 8.0)))
    except (TypeError, ValueError):
        raise ValueError("clip meta: bad camera mounting (camera.height_m, camera.pitch_deg)")\
            from None


def max_range_of(clip):
    """The clip's camera range limit (m), from its meta's sensor; a clip without one gets the
    SR4000's (``sim.camera.SensorModel``)."""
    from .camera import SensorModel
    sensor = clip.meta.get("sensor") or {}
    try:
        r = float(sensor.get("max_range_m", SensorModel.max_range_m))
    except (TypeError, ValueError):
        raise ValueError("clip meta: bad sensor.max_range_m") from None
    if not r > 0:
        raise ValueError(f"clip meta: sensor.max_range_m must be > 0, not {r}")
    return r


def _masks(clip, roi, params, dp):
    if roi == "truth":
        if clip.person is None:
            raise ValueError("roi 'truth' needs the clip's person ground truth")
        return clip.person & (clip.depth > 0)
    if roi == "detected":
        from golden.params import DETECT_DEFAULT
        from golden.select import detect_clip

        from .evaluate import clip_detect_params
        cdp = clip_detect_params(clip, DETECT_DEFAULT if dp is None else dp)
        return np.stack([s.mask for s in detect_clip(clip.depth, params, cdp)])
    raise ValueError(f"roi must be 'truth' or 'detected', not {roi!r}")


def clip_pose(clip, model: Model, roi="truth", params=DEFAULT, dp=None, offsets=None,
              parts=None):
    """Key points of every frame of ``clip`` (the lead-in too: the fall alarm needs it).
    ``parts`` (T, H, W) replaces the tree's labels (weight 255 each), e.g. the ground truth."""
    from .posture import mask_at_edge, mask_range, mask_top
    intr = clip.intrinsics
    tab = model.tables(intr.fx, intr.fy, params) if parts is None else None
    masks = _masks(clip, roi, params, dp) if parts is None else None
    T = clip.frames
    kp = np.full((T, N_PARTS, 3), np.nan)
    conf = np.zeros((T, N_PARTS))
    roi_px = np.zeros(T, dtype=np.int64)
    for k in range(T):
        s = stimulus(clip.depth[k], params)
        if parts is None:
            res = classify(clip.depth[k], masks[k], tab, params)
            part, weight = res.part, res.weight
        else:
            part = np.where(clip.depth[k] > 0, parts[k], 0)
            weight = np.where(part > 0, 255, 0)
        sums = part_sums(part, weight, s)
        kp[k] = key_points(sums, intr.fx, intr.fy, intr.cx, intr.cy, params, offsets)
        conf[k] = sums.w
        roi_px[k] = int((part > 0).sum())
    cam = camera_of(clip)
    world = cam.camera_to_world(kp)
    if masks is None and clip.person is not None:     # true part labels: the true person
        masks = clip.person
    return ClipPose(kp, conf, world, roi_px, int(clip.meta.get("lead_in", 0)),
                    float(clip.meta.get("fps", 30.0)),
                    top=None if masks is None else mask_top(clip.depth, masks, intr, cam),
                    top_edge=None if masks is None else mask_at_edge(masks, clip.depth),
                    camera=cam,
                    top_range=None if masks is None else mask_range(clip.depth, masks, intr),
                    max_range_m=None if masks is None else max_range_of(clip))


def visible(clip, k):
    """(15,) bool: which joints are visible in frame ``k`` (``VISIBLE_PIXELS``)."""
    if isinstance(clip, ClipTruth):
        return clip.visible[k]
    lab = np.where(clip.depth[k] > 0, clip.parts[k], 0)
    counts = np.bincount(lab.ravel(), minlength=N_PARTS + 1)[1:]
    return counts >= VISIBLE_PIXELS


def person_seen(clip, k):
    """Whether the camera sees the person in frame ``k``: ``SEEN_PIXELS`` valid true pixels."""
    if isinstance(clip, ClipTruth):
        return bool(clip.seen[k])
    return int((clip.person[k] & (clip.depth[k] > 0)).sum()) >= SEEN_PIXELS


@dataclass
class ClipTruth:
    """What the joint and posture evaluations need of a clip's ground truth, without its
    frames (:func:`clip_poses` keeps these, so thousands of clips fit in memory): the joints
    (T, 15, 3), per frame which joints are visible and whether the person is seen, the
    posture labels, the intrinsics and the motion (``sim.joints.motion_of``)."""

    joints: np.ndarray | None
    visible: np.ndarray | None
    seen: np.ndarray | None
    posture: np.ndarray | None
    intrinsics: object
    frames: int
    motion: str = "other"

    @property
    def parts(self):
        """True when the clip had a part map, else None (what a :class:`Clip`'s ``parts`` tells
        the joint evaluation)."""
        return None if self.visible is None else True

    @classmethod
    def of(cls, clip):
        T = clip.frames
        vis = seen = None
        if clip.parts is not None:
            vis = np.stack([visible(clip, k) for k in range(T)])
        if clip.person is not None:
            seen = np.array([person_seen(clip, k) for k in range(T)], dtype=bool)
        from .joints import motion_of
        return cls(clip.joints, vis, seen,
                   None if clip.posture is None else np.asarray(clip.posture),
                   clip.intrinsics, T, motion_of(clip.meta))


def _ap(conf, hit, n_visible):
    """Average precision of predictions ranked by ``conf`` (ties: stable), ``hit`` = TP."""
    if n_visible == 0:
        return None
    order = np.argsort(-conf, kind="stable")
    tp = hit[order].astype(np.float64)
    prec = np.cumsum(tp) / np.arange(1, len(tp) + 1)
    return float((prec * tp).sum() / n_visible)


def with_joints(items, jmodel):
    """``items`` [(clip, ClipPose)] with each pose's ``joints`` set by the joint model
    ``jmodel`` (``sim.joints.JointModel``) from its key points; returns ``items``."""
    for _, pose in items:
        if pose.camera is None:
            raise ValueError(f"{pose.name or 'a clip'}: key points without a camera mounting")
        pose.joints = jmodel.predict_camera(pose.world, pose.conf, pose.camera)
    return items


def joints_eval(items, points="kp"):
    """Figures over ``items`` [(clip, ClipPose)], scored frames only (from the lead-in on), of
    the poses' key points (``points="kp"``: the chip's centroids) or of their joint model's
    joints (``"joints"``, :func:`with_joints`)."""
    if points not in ("kp", "joints"):
        raise ValueError(f"points must be 'kp' or 'joints', not {points!r}")
    err = [[] for _ in range(N_PARTS)]       # per joint: distances of visible + predicted
    confs = [[] for _ in range(N_PARTS)]
    nvis = np.zeros(N_PARTS, dtype=np.int64)
    frames = 0
    for clip, pose in items:
        if clip.joints is None or clip.parts is None:
            raise ValueError("joints eval needs clips with joints and parts ground truth")
        pts = pose.kp if points == "kp" else pose.joints
        if pts is None:
            raise ValueError(f"{pose.name or 'a clip'}: no joints (sim.pose_eval.with_joints)")
        for k in range(pose.lead_in, clip.frames):
            frames += 1
            vis = visible(clip, k)
            nvis += vis
            d = np.linalg.norm(pts[k] - clip.joints[k], axis=1)
            for j in np.flatnonzero(vis & np.isfinite(d)):
                err[j].append(d[j])
                confs[j].append(pose.conf[k, j])
    per, per_map, per_acc = {}, {}, {}
    all_err = []
    for j, name in enumerate(PART_NAMES):
        e = np.asarray(err[j])
        all_err.extend(e)
        per[name] = round(float(e.mean()), 4) if e.size else None
        ap = _ap(np.asarray(confs[j]), e <= HIT_M, nvis[j])
        per_map[name] = None if ap is None else round(ap, 4)
        per_acc[name] = round(float((e <= HIT_M).sum() / nvis[j]), 4) if nvis[j] else None
    maps = [v for v in per_map.values() if v is not None]
    accs = [v for v in per_acc.values() if v is not None]
    return {"map_10cm": round(float(np.mean(maps)), 4) if maps else None,
            "accuracy_10cm": round(float(np.mean(accs)), 4) if accs else None,
            "mean_error_m": round(float(np.mean(all_err)), 4) if all_err else None,
            "per_joint": per, "per_joint_map": per_map, "per_joint_accuracy": per_acc,
            "coverage": round(len(all_err) / max(1, int(nvis.sum())), 4),
            "visible_joints": int(nvis.sum()), "frames": frames,
            "visible_rule": f"true part >= {VISIBLE_PIXELS} valid pixels", "hit_m": HIT_M}


def surface_offsets(clips, params=DEFAULT):
    """Per part, the median over the clips' scored frames of (true joint z - z of the centroid
    of the part's true pixels), in mm: the numbers of ``golden.keypoints.SURFACE_OFFSET_MM``.
    Measure on the training split only."""
    dz = [[] for _ in range(N_PARTS)]
    zeros = np.zeros(N_PARTS)
    for _, clip in clips:
        pose = clip_pose(clip, None, parts=clip.parts, params=params, offsets=zeros)
        for k in range(pose.lead_in, clip.frames):
            vis = visible(clip, k) & np.isfinite(pose.kp[k, :, 2])
            for j in np.flatnonzero(vis):
                dz[j].append(1000.0 * (clip.joints[k, j, 2] - pose.kp[k, j, 2]))
    return tuple(int(round(float(np.median(d)))) if d else 0 for d in dz)


def clip_poses(clips, model: Model, roi="truth", params=DEFAULT, dp=None, progress=False,
               labels="tree"):
    """[(ClipTruth, ClipPose)] for ``clips`` [(path, Clip)] (each clip's frames are dropped once
    its key points are computed). ``labels="truth"``: the clips' true
    part labels instead of the tree's (the key-point method alone; ``roi`` is then moot)."""
    if labels not in ("tree", "truth"):
        raise ValueError(f"labels must be 'tree' or 'truth', not {labels!r}")
    it = clips
    if progress:
        from tqdm import tqdm
        it = tqdm(clips, desc=f"key points ({roi} ROI)", unit="clip")
    out = []
    for path, clip in it:
        if clip.depth.shape[1:] != (params.height, params.width):
            raise ValueError(f"{path} has frames {clip.depth.shape[2]}x{clip.depth.shape[1]}, "
                             f"parameters say {params.width}x{params.height}")
        if labels == "truth" and clip.parts is None:
            raise ValueError(f"{path} has no body-part ground truth (parts map)")
        pose = clip_pose(clip, model, roi, params, dp,
                         parts=clip.parts if labels == "truth" else None)
        pose.name = str(path)
        out.append((ClipTruth.of(clip), pose))
    return out


def posture_data(items, joints=None, delay=0, mask=False):
    """``(X, y)``: posture features and labels of every frame of ``items`` [(clip,
    ClipPose)] (the training set of the posture model); with ``joints`` (world joints of each
    clip, ``sim.joints.cross_fit``) the joints' features too; with ``mask`` (and the joints),
    the person mask's top's features; with ``delay``, a look-ahead of that many frames
    (``sim.posture.posture_inputs``)."""
    from .posture import posture_inputs
    X, y = [], []
    for k, (clip, pose) in enumerate(items):
        if clip.posture is None:
            raise ValueError("posture needs clips with posture labels")
        if mask and (pose.top is None or pose.top_edge is None):
            raise ValueError(f"{pose.name or 'a clip'}: no person mask top for the mask's "
                             "features")
        X.append(posture_inputs(pose.world, pose.conf, pose.fps,
                                None if joints is None else joints[k], delay,
                                pose.top if mask else None, pose.top_edge if mask else None))
        y.append(np.asarray(clip.posture))
    return np.concatenate(X), np.concatenate(y)


def posture_eval(items, pmodel, alarm=None, jmodel=None):
    """Posture accuracy and confusion on the scored frames of ``items``; the fall alarm over
    whole clips: recall over the clips with a fall, false alarms per hour over the others.
    A clip whose first frame is already ``falling`` (the renderer can cut a fall's clip after
    its onset, so no causal alarm sees the drop begin) counts in ``recall`` and is listed in
    ``starts_mid_fall``; ``recall_onset_seen`` leaves those clips out. A posture model that
    reads the joints gets them from ``jmodel`` (default: the shipped joint model)."""
    from .joints import JointModel
    from .posture import NO_PERSON, POSTURES, FallAlarm, cut_by_edge, fall_events, postures
    alarm = FallAlarm() if alarm is None else alarm
    if pmodel.reads_joints and jmodel is None:
        jmodel = JointModel.load()
    y, pred, seen = [], [], []
    for clip, pose in items:
        if clip.posture is None:
            raise ValueError("posture needs clips with posture labels")
        if pmodel.reads_mask and (pose.top is None or pose.top_edge is None):
            raise ValueError(f"{pose.name or 'a clip'}: no person mask top, which the posture "
                             "model reads")
        joints = (jmodel.predict_world(pose.world, pose.conf) if pmodel.reads_joints
                  else None)
        y.extend(np.asarray(clip.posture)[pose.lead_in:])
        pred.extend(postures(pmodel, pose.world, pose.conf, pose.fps, joints, pose.top,
                             pose.top_edge)[pose.lead_in:])
        seen.extend(person_seen(clip, k) for k in range(pose.lead_in, clip.frames))
    y, pred, seen = np.asarray(y), np.asarray(pred), np.asarray(seen, dtype=bool)
    cols = POSTURES + (NO_PERSON,)
    conf = np.zeros((len(POSTURES), len(cols)), dtype=np.int64)
    for t, p in zip(y, pred):
        conf[POSTURES.index(t), cols.index(p)] += 1
    tot = conf.sum(axis=1)
    per = {name: (round(float(conf[i, i] / tot[i]), 4) if tot[i] else None)
           for i, name in enumerate(POSTURES)}
    falls = hits = false = 0
    seconds = 0.0
    missed, false_clips, mid_fall = [], [], []
    mid_hits = 0
    for clip, pose in items:
        fired = alarm.run(pose.world, pose.conf, pose.fps,
                          cut_by_edge(pose.kp, pose.conf, clip.intrinsics), top=pose.top,
                          top_edge=pose.top_edge, top_range=pose.top_range,
                          max_range_m=pose.max_range_m)
        name = pose.name
        if fall_events(clip.posture):
            falls += 1
            first = int(np.argmax(np.asarray(clip.posture) == "falling"))
            ok = any(k >= first for k in fired)
            hits += ok
            if not ok:
                missed.append(name)
            if first == 0:                 # falling in its first frame: the onset is unseen
                mid_fall.append(name)
                mid_hits += ok
            false += sum(k < first for k in fired)
        else:
            seconds += clip.frames / pose.fps
            false += len(fired)
            if fired:
                false_clips.append(name)
    hours = seconds / 3600.0
    return {"accuracy": round(float((pred == y).mean()), 4) if len(y) else None,
            "accuracy_seen": (round(float((pred[seen] == y[seen]).mean()), 4) if seen.any()
                              else None), "frames_seen": int(seen.sum()),
            "seen_rule": f"true person >= {SEEN_PIXELS} valid pixels",
            "per_class": per, "classes": list(POSTURES), "predicted": list(cols),
            "confusion": conf.tolist(),
            "frames": int(len(y)),
            "fall": {"recall": round(hits / falls, 4) if falls else None,
                     "false_alarms_per_hour": round(false / hours, 2) if hours else None,
                     "false_alarms": int(false), "fall_clips": falls, "detected": hits,
                     "non_fall_hours": round(hours, 4), "missed": missed,
                     "false_alarm_clips": false_clips,
                     "recall_onset_seen": (round((hits - mid_hits) / (falls - len(mid_fall)), 4)
                                           if falls > len(mid_fall) else None),
                     "starts_mid_fall": mid_fall}}


def sums_of_summary(hw):
    """The :class:`golden.keypoints.KeySums` in a body-part top's per-frame summary (a
    hardware result frame's ``hw`` dict)."""
    from golden.keypoints import KeySums
    return KeySums(*(np.array([int(hw[f"{p}_{n}"]) for n in PART_NAMES], dtype=np.int64)
                     for p in ("kw", "ku", "kv", "ks")))


def stream_pose(sums, intrinsics, camera, fps, params=DEFAULT, pmodel=None, alarm=None,
                top=None, top_edge=None, jmodel=None, top_range=None, max_range_m=None):
    """Key points, posture and fall alarm of consecutive frames from their key-point sums
    (what the host does with the hardware's summaries; ``top``, ``top_edge``, ``top_range``:
    the person mask's top, its edge flags and its median range, ``sim.posture.mask_top``,
    ``mask_at_edge`` and ``mask_range`` of the hardware's person bits, with the camera's
    range limit ``max_range_m``). Returns a dict of per-frame lists: ``kp`` (camera m),
    ``world``, ``present``, ``posture``, ``alarms`` (frame positions where the fall alarm
    fired), and the joint model's (``jmodel``, default the shipped one) ``joints`` (camera
    m, NaN: none) and ``joints_uv`` (pixels); a posture model that reads the joints (the
    shipped one since session 27) reads these, and one that reads the mask's top (the
    shipped one since session 29) needs ``top`` and ``top_edge``."""
    from .joints import JointModel
    from .posture import FallAlarm, PostureModel, cut_by_edge, postures
    i = intrinsics
    kp = np.stack([key_points(s, i.fx, i.fy, i.cx, i.cy, params) for s in sums])
    conf = np.stack([s.w for s in sums]).astype(np.float64)
    world = camera.camera_to_world(kp)
    jm = JointModel.load() if jmodel is None else jmodel
    joints_world = jm.predict_world(world, conf)
    pm = PostureModel.load() if pmodel is None else pmodel
    posture = postures(pm, world, conf, fps, joints_world, top, top_edge)
    alarm = FallAlarm() if alarm is None else alarm
    fired = alarm.run(world, conf, fps, cut_by_edge(kp, conf, i), top=top, top_edge=top_edge,
                      top_range=top_range, max_range_m=max_range_m)
    joints = camera.world_to_camera(joints_world.reshape(-1, 3)).reshape(joints_world.shape)
    return {"kp": kp, "world": world, "present": np.isfinite(kp[..., 0]),
            "posture": [str(p) for p in posture], "alarms": fired, "joints": joints,
            "joints_uv": i.project(joints)}
