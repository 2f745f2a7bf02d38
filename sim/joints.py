"""The host's joint model: 3D joints from the chip's key points (issue 6, docs/keypoints.md 2b).

The chip reports, per part, the weighted centroid of the pixels the tree gave that part
(``golden.keypoints.key_points``). Where the tree mislabels, a centroid is pulled toward the
parts around it (a hand's toward the elbow and torso). The joint model learns how the fifteen
centroids of one frame sit relative to the true joints, on the training splits' frames only,
and predicts every joint from all of them: a multilayer perceptron (two ReLU layers),
evaluated here in NumPy from the weights in ``golden/models/joints.npz``. Since session 26 that
file holds three perceptrons whose joints are averaged (:class:`JointEnsemble`), two of them
trained on mirror images too.

* Input (:func:`features`), per frame, in world coordinates (Z up, floor at 0: the camera
  mounting removes the camera's tilt): each key point relative to the confidence-weighted mean
  of the frame's key points (0 where the part has none), which parts have one, each part's
  share of the frame's weight, and the mean's height; with ``lag`` > 0 also the change of all
  of these since frame ``k - lag`` (causal: frame ``k`` uses frames ``<= k`` only).
* Output: every joint relative to that mean. A frame with fewer than :data:`MIN_POINTS` key
  points gets no joints (NaN); a joint whose part has no key point is predicted too (its
  confidence, the part's weight sum, is below one full-weight pixel: it ranks last in the
  average precision).
* The key points stay what the posture forest and the fall alarm read: both were learned and
  tuned on them (docs/keypoints.md 4). The joints are what ``eval --task joints`` scores and
  what the host reports.

Training: :func:`train_joints` (``pcnnpose train --task joints``), scikit-learn's
``MLPRegressor`` with a fixed seed.
"""

from __future__ import annotations

import io
import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from golden.tree import N_PARTS, PART_NAMES

__all__ = ["JointModel", "JointEnsemble", "JointModelError", "features", "train_joints",
           "default_joint_path", "training_rows", "mirror_rows", "motion_of", "test_motions",
           "MIN_POINTS", "HIDDEN", "LAG", "ALPHA", "MIRROR", "cross_fit", "CROSS_FIT_EPOCHS"]

#: A frame needs this many key points for the joint model; fewer: no joints.
MIN_POINTS = 3
#: The shipped model's hidden layers and frame lag (chosen on a validation render,
#: docs/keypoints.md 2b).
HIDDEN = (1024, 512)
LAG = 0
ALPHA = 0.01                 # the MLP's L2 penalty
#: Train on every frame and its mirror image, and predict the mean of a frame's joints and its
#: mirror image's joints mirrored back (``train --task joints --mirror``; off by default, so
#: that session 23's command still gives its model, the first of the shipped three; the other
#: two were trained with it: docs/keypoints.md 2b).
MIRROR = False
#: Each part's (and joint's) mirror image: left and right swapped.
SWAP = np.array([PART_NAMES.index(n.replace("l_", "#").replace("r_", "l_").replace("#", "r_"))
                 for n in PART_NAMES])
#: Training sets of at least this many frames stop when a held-out tenth stops improving.
EARLY_STOP_FRAMES = 200


class JointModelError(ValueError):
    """A joint model file that cannot be used."""


def default_joint_path():
    return Path(__file__).resolve().parent.parent / "golden" / "models" / "joints.npz"


def motion_of(meta):
    """The motion a clip's body performs, from its meta's ``source``: ``"bvh:NAME.bvh"`` for a
    mocap clip (whatever start time it was cut at), ``"procedural"`` for the renderer's own
    motions, ``"other"`` for anything else (e.g. a PNG folder)."""
    src = str((meta or {}).get("source", ""))
    if "bvh:" in src:
        return "bvh:" + src.split("bvh:", 1)[1].split("@", 1)[0]
    return "procedural" if "procedural" in src else "other"


def test_motions(folders):
    """The mocap motions of the test splits of ``folders``: a joint model that learns how
    bodies move must not see them, so that those test splits hold motions it never saw (a
    render's split draws its own test BVH files: another render's training split holds them)."""
    from .dataset import clip_header
    from .evaluate import clip_paths
    out = set()
    for d in folders:
        try:
            paths = clip_paths(d, "test").paths
        except ValueError:
            continue                       # a folder without test clips holds none back
        out |= {motion_of(clip_header(p)[0]) for p in paths}
    return sorted(m for m in out if m.startswith("bvh:"))


def _lagged(x, lag):
    """``x`` (T, ...) shifted ``lag`` frames later (the first frames repeat frame 0)."""
    if lag <= 0 or len(x) == 0:
        return x
    return np.concatenate([np.repeat(x[:1], min(lag, len(x)), axis=0), x[:-lag]], axis=0)[:len(x)]


def features(world, conf, lag=0):
    """``(X, ref, n)`` of a clip's frames: the inputs (T, F), the confidence-weighted mean of
    each frame's key points (T, 3) and the number of key points (T,). ``world`` (T, 15, 3) m
    (NaN = no key point), ``conf`` (T, 15) the parts' weight sums."""
    world = np.asarray(world, dtype=np.float64)
    conf = np.asarray(conf, dtype=np.float64)
    if world.ndim != 3 or world.shape[1:] != (N_PARTS, 3) or conf.shape != world.shape[:2]:
        raise ValueError(f"joint features: key points {world.shape} and confidences "
                         f"{conf.shape} are not (T, {N_PARTS}, 3) and (T, {N_PARTS})")
    have = np.isfinite(world).all(axis=2)
    w = np.where(have, np.maximum(conf, 0.0), 0.0)
    tot = w.sum(axis=1)
    safe = np.where(have[..., None], world, 0.0)
    ref = (safe * w[..., None]).sum(axis=1) / np.maximum(tot, 1e-12)[:, None]
    rel = np.where(have[..., None], world - ref[:, None], 0.0)
    share = w / np.maximum(tot, 1e-12)[:, None]
    x = np.concatenate([rel.reshape(len(world), -1), have.astype(np.float64), share,
                        ref[:, 2:3]], axis=1)
    if lag > 0:
        x = np.concatenate([x, x - _lagged(x, lag)], axis=1)
    return x, ref, have.sum(axis=1)


def mirror_rows(x=None, y=None):
    """The mirror image (world X negated: the plane through the camera's optical axis and the
    vertical) of feature rows ``x`` (n, F; any lag blocks too) and of target rows ``y`` (n,
    3 * N_PARTS): left and right parts swapped, X components negated. ``None`` stays None."""
    block = 5 * N_PARTS + 1
    if x is not None:
        x = np.asarray(x, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] % block:
            raise ValueError(f"mirror_rows: feature rows {x.shape} are not (n, k * {block})")
        parts = []
        for b in range(x.shape[1] // block):
            xb = x[:, b * block:(b + 1) * block]
            parts += [_mirror_points(xb[:, :3 * N_PARTS]), xb[:, 3 * N_PARTS:4 * N_PARTS][:, SWAP],
                      xb[:, 4 * N_PARTS:5 * N_PARTS][:, SWAP], xb[:, 5 * N_PARTS:]]
        x = np.concatenate(parts, axis=1)
    if y is not None:
        y = np.asarray(y, dtype=np.float64)
        if y.ndim != 2 or y.shape[1] != 3 * N_PARTS:
            raise ValueError(f"mirror_rows: target rows {y.shape} are not (n, {3 * N_PARTS})")
        y = _mirror_points(y)
    return x, y


def _mirror_points(a):
    """Rows of N_PARTS points (x, y, z), flattened (n, 3 * N_PARTS): left and right swapped,
    X negated."""
    return (a.reshape(len(a), N_PARTS, 3)[:, SWAP] * (-1.0, 1.0, 1.0)).reshape(len(a), -1)


@dataclass
class JointModel:
    """Standardisation (``mean``, ``scale``) and the perceptron's layers (``weights[i]``
    (in, out), ``biases[i]`` (out,); ReLU between them, none after the last). With ``mirror``
    a frame's joints are the mean of the perceptron's output and its output on the frame's
    mirror image, mirrored back (:func:`mirror_rows`), so a mirrored frame gets mirrored
    joints."""

    mean: np.ndarray
    scale: np.ndarray
    weights: list
    biases: list
    lag: int = 0
    training: dict = field(default_factory=dict)
    mirror: bool = False

    FORMAT = "pcnnpose-joint-mlp"

    @property
    def n_inputs(self):
        return 2 * (5 * N_PARTS + 1) if self.lag > 0 else 5 * N_PARTS + 1

    def predict_world(self, world, conf):
        """(T, 15, 3) world joints of a clip's frames (consecutive: ``lag`` looks back), NaN in
        frames with fewer than :data:`MIN_POINTS` key points."""
        x, ref, n = features(world, conf, self.lag)
        h = self._forward(x)
        if self.mirror:
            h = 0.5 * (h + mirror_rows(y=self._forward(mirror_rows(x)[0]))[1])
        out = h.reshape(len(x), N_PARTS, 3) + ref[:, None]
        out[n < MIN_POINTS] = np.nan
        return out

    def _forward(self, x):
        h = (x - self.mean) / self.scale
        for i, (wt, b) in enumerate(zip(self.weights, self.biases)):
            h = h @ wt + b
            if i < len(self.weights) - 1:
                h = np.maximum(h, 0.0)
        return h

    def predict_camera(self, world, conf, camera):
        """The same joints in camera coordinates (``camera``: ``sim.camera.Camera``)."""
        out = self.predict_world(world, conf)
        return camera.world_to_camera(out.reshape(-1, 3)).reshape(out.shape)

    def save(self, path):
        return _write_npz(path, self._meta(), self._arrays())

    @classmethod
    def load(cls, path=None):
        """The joint model in ``path`` (default: the shipped one); a file of several
        perceptrons (:class:`JointEnsemble`, ``train --task joints --combine``) loads as one."""
        p = Path(path) if path is not None else default_joint_path()
        arrays, meta = _read_npz(p)
        if isinstance(meta, dict) and meta.get("format") == JointEnsemble.FORMAT:
            return JointEnsemble._from(arrays, meta, p)
        return cls._from(arrays, meta, p)

    @classmethod
    def _from(cls, arrays, meta, p, prefix=""):
        if not isinstance(meta, dict) or meta.get("format") != cls.FORMAT:
            raise JointModelError(f"joint model {p}: not a {cls.FORMAT} file")
        if meta.get("version") != 1 or meta.get("parts") != N_PARTS:
            raise JointModelError(f"joint model {p}: made for another version or part set")
        if not isinstance(meta.get("mirror", False), bool):
            raise JointModelError(f"joint model {p}: 'mirror' is not true or false")
        try:
            layers = int(meta["layers"])
            a = {k: arrays[prefix + k].astype(np.float64) for k in
                 ["mean", "scale"] + [f"{c}{i}" for i in range(layers) for c in "wb"]}
            m = cls(a["mean"], a["scale"], [a[f"w{i}"] for i in range(layers)],
                    [a[f"b{i}"] for i in range(layers)], int(meta["lag"]),
                    dict(meta.get("training", {})), meta.get("mirror", False))
        except (KeyError, TypeError, ValueError) as e:
            raise JointModelError(f"joint model {p}: missing or bad field ({e})") from None
        m._check(p)
        return m

    def _meta(self):
        return {"format": self.FORMAT, "version": 1, "parts": N_PARTS, "lag": self.lag,
                "layers": len(self.weights), "mirror": bool(self.mirror),
                "training": self.training}

    def _arrays(self, prefix=""):
        arrays = {prefix + "mean": self.mean.astype(np.float32),
                  prefix + "scale": self.scale.astype(np.float32)}
        for i, (wt, b) in enumerate(zip(self.weights, self.biases)):
            arrays[f"{prefix}w{i}"] = np.asarray(wt, dtype=np.float32)
            arrays[f"{prefix}b{i}"] = np.asarray(b, dtype=np.float32)
        return arrays

    def _check(self, p):
        width = self.n_inputs
        ok = self.lag >= 0 and len(self.weights) >= 1 and len(self.weights) == len(self.biases)
        ok = ok and self.mean.shape == (width,) and self.scale.shape == (width,)
        for wt, b in zip(self.weights, self.biases):
            ok = ok and wt.ndim == 2 and wt.shape[0] == width and b.shape == (wt.shape[1],)
            width = wt.shape[1] if wt.ndim == 2 else -1
        ok = ok and width == 3 * N_PARTS
        if not ok:
            raise JointModelError(f"joint model {p}: inconsistent layer shapes")
        arrays = [self.mean, self.scale, *self.weights, *self.biases]
        if not all(np.isfinite(a).all() for a in arrays) or not (self.scale > 0).all():
            raise JointModelError(f"joint model {p}: non-finite weights or a zero scale")


def _write_npz(path, meta, arrays):
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    arrays = {"meta": np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8), **arrays}
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    p.write_bytes(buf.getvalue())
    return p


def _read_npz(p):
    """``(arrays, meta)`` of a joint-model file; :class:`JointModelError` if it is not one."""
    try:
        with open(p, "rb") as fh:                 # closed whatever np.load makes of it
            # np.load reads anything else as a .npy array or (refused) a pickle
            if not zipfile.is_zipfile(fh):
                raise ValueError("not a zip archive")
            fh.seek(0)
            z = np.load(fh, allow_pickle=False)
            arrays = {k: z[k] for k in z.files}
    except OSError as e:
        raise JointModelError(f"joint model {p}: cannot read "
                              f"({getattr(e, 'strerror', None) or e})") from None
    except (ValueError, zipfile.BadZipFile, EOFError) as e:
        raise JointModelError(f"joint model {p}: not an NPZ file ({e})") from None
    try:
        meta = json.loads(bytes(arrays["meta"].astype(np.uint8)).decode())
    except (KeyError, UnicodeDecodeError, json.JSONDecodeError):
        raise JointModelError(f"joint model {p}: not a {JointModel.FORMAT} file") from None
    return arrays, meta


@dataclass
class JointEnsemble:
    """Several joint models (:class:`JointModel`) whose joints are averaged: perceptrons
    trained apart err apart (docs/keypoints.md 2b). ``training`` holds each member's record
    and every motion any of them learned from (``motions``: what ``eval`` counts as seen)."""

    members: list

    FORMAT = "pcnnpose-joint-ensemble"

    def __post_init__(self):
        flat = []
        for m in self.members:
            flat.extend(m.members if isinstance(m, JointEnsemble) else [m])
        if len(flat) < 2:
            raise ValueError("a joint ensemble needs at least two models")
        self.members = flat

    @property
    def training(self):
        motions = sorted({v for m in self.members for v in m.training.get("motions", ())})
        return {"members": [m.training for m in self.members], "motions": motions}

    def predict_world(self, world, conf):
        """The members' :meth:`JointModel.predict_world`, averaged."""
        return np.mean([m.predict_world(world, conf) for m in self.members], axis=0)

    predict_camera = JointModel.predict_camera

    def save(self, path):
        arrays = {}
        for k, m in enumerate(self.members):
            arrays.update(m._arrays(f"m{k}_"))
        return _write_npz(path, {"format": self.FORMAT, "version": 1, "parts": N_PARTS,
                                 "members": [m._meta() for m in self.members]}, arrays)

    @classmethod
    def _from(cls, arrays, meta, p):
        if meta.get("version") != 1 or meta.get("parts") != N_PARTS:
            raise JointModelError(f"joint model {p}: made for another version or part set")
        members = meta.get("members")
        if not isinstance(members, list) or len(members) < 2:
            raise JointModelError(f"joint model {p}: an ensemble needs a list of two or more "
                                  "members")
        return cls([JointModel._from(arrays, m, p, f"m{k}_") for k, m in enumerate(members)])


def training_rows(items, lag=LAG):
    """``(X, Y)`` of every frame of ``items`` [(ClipTruth, ClipPose)] with at least
    :data:`MIN_POINTS` key points: inputs, and the true joints relative to the key points'
    mean, in world coordinates (the clips' own camera mountings)."""
    return _joined([_clip_rows(clip, pose, lag) for clip, pose in items])


def _joined(rows):
    """Per-clip rows [(x, y)] (:func:`_clip_rows`) as one ``(X, Y)``."""
    if not rows or sum(len(x) for x, _ in rows) == 0:
        raise ValueError("joint training: no frame with key points")
    return np.concatenate([x for x, _ in rows]), np.concatenate([y for _, y in rows])


def _clip_rows(clip, pose, lag):
    """One clip's training rows (:func:`training_rows`); none where no frame has enough key
    points."""
    if clip.joints is None:
        raise ValueError(f"{pose.name}: joint training needs clips with joints")
    if pose.camera is None:
        raise ValueError(f"{pose.name}: no camera mounting on the key points")
    x, ref, n = features(pose.world, pose.conf, lag)
    truth = pose.camera.camera_to_world(np.asarray(clip.joints, dtype=np.float64))
    ok = n >= MIN_POINTS
    return x[ok], (truth[ok] - ref[ok][:, None]).reshape(-1, 3 * N_PARTS)


def _with_mirror(x, y):
    """Rows ``x, y`` and their mirror images (:func:`mirror_rows`), one after the other."""
    xm, ym = mirror_rows(x, y)
    return np.concatenate([x, xm]), np.concatenate([y, ym])


def _clip_holdout(rows, seed):
    """``(x, y, x_held, y_held)``: per-clip training rows [(x, y)] (:func:`_clip_rows`) split
    by clip, a random tenth of the clips that have rows (at least one) held out for early
    stopping; ``None`` where fewer than two clips have rows."""
    rows = [r for r in rows if len(r[0])]
    if len(rows) < 2:
        return None
    order = np.random.default_rng(seed).permutation(len(rows))
    n = max(1, len(rows) // 10)

    def cat(idx, k):
        return np.concatenate([rows[i][k] for i in idx])
    return cat(order[n:], 0), cat(order[n:], 1), cat(order[:n], 0), cat(order[:n], 1)


def _fit_held_out(mlp, x, y, xv, yv, max_iter, patience=10, tol=1e-4, log=None, fixed=False):
    """Fit ``mlp`` one epoch at a time (``partial_fit``) and keep the weights of the epoch that
    scored best (R^2) on the held-out rows; stop once ``patience`` epochs in a row did not beat
    the best by ``tol`` (scikit-learn's own early-stopping rule, on rows chosen here). With
    ``fixed`` all ``max_iter`` epochs run and the last one's weights are kept (the held-out
    R^2 is still scored and recorded). ``log``: called with a line per epoch."""
    import time
    t0 = time.time()
    best, best_epoch, since, scores = -np.inf, 0, 0, []
    coefs = intercepts = None
    for epoch in range(1, max_iter + 1):
        mlp.partial_fit(x, y)
        score = float(mlp.score(xv, yv))
        scores.append(score)
        since = since + 1 if score < best + tol else 0
        if score > best:
            best, best_epoch = score, epoch
            coefs = [w.copy() for w in mlp.coefs_]
            intercepts = [b.copy() for b in mlp.intercepts_]
        if log is not None:
            log(f"joint model epoch {epoch}: held-out R^2 {score:.5f} (best {best:.5f}, epoch "
                f"{best_epoch}), {time.time() - t0:.0f} s")
        if since > patience and not fixed:
            break
    if not fixed:
        mlp.coefs_, mlp.intercepts_ = coefs, intercepts
    return {"held_out": "clips", "epochs": len(scores), "best_epoch": best_epoch,
            "kept": "last epoch" if fixed else "best epoch",
            "held_out_r2": [round(v, 5) for v in scores]}


def train_joints(items, hidden=HIDDEN, lag=LAG, seed=0, max_iter=200, alpha=ALPHA,
                 mirror=MIRROR, log=None, epochs=None):
    """Learn the joint model on the training frames of ``items`` [(ClipTruth, ClipPose)]; with
    ``mirror`` on each frame and its mirror image (:func:`mirror_rows`), the model then
    averaging over the two (:class:`JointModel`).

    Early stopping (training sets of :data:`EARLY_STOP_FRAMES` frames or more): without
    ``mirror``, scikit-learn's own, on a random tenth of the frames (how the first of the
    shipped model's perceptrons was trained). With ``mirror`` the held-out tenth is whole
    clips, each with its mirror images (:func:`_clip_holdout`): a random tenth of the frames
    would hold the mirror twins and the neighbours of training frames and judge memory;
    ``log`` (e.g. ``print``) then gets a line per epoch.

    ``epochs``: no early stopping; exactly that many epochs, the last one's weights kept. The
    held-out tenth of the clips is still left out and scored every epoch (for the log and the
    file's record), with or without ``mirror``: on the validation set the held-out R^2 peaked
    long before the joints stopped improving (docs/keypoints.md 2b, session 26)."""
    import warnings

    from sklearn.exceptions import ConvergenceWarning
    from sklearn.neural_network import MLPRegressor
    if epochs is not None and epochs < 1:
        raise ValueError(f"joint training: epochs must be >= 1, not {epochs}")
    rows = [_clip_rows(clip, pose, lag) for clip, pose in items]
    x, y = _joined(rows)
    frames = len(x)
    held = None
    clips = mirror or epochs is not None          # hold out whole clips (below)
    if clips:
        held = _clip_holdout(rows, seed) if frames >= EARLY_STOP_FRAMES else None
        if held is not None:
            x, y, xv, yv = held
    if mirror:
        x, y = _with_mirror(x, y)
    mean = x.mean(axis=0)
    scale = x.std(axis=0)
    scale = np.where(scale > 1e-9, scale, 1.0)
    # scikit-learn's early stopping (neither mirror nor epochs) holds out a tenth of the
    # frames: only where that is enough to judge by; a fixed epoch count runs them all
    n = max_iter if epochs is None else epochs
    mlp = MLPRegressor(hidden_layer_sizes=tuple(hidden), alpha=alpha, max_iter=n,
                       early_stopping=not clips and len(x) >= EARLY_STOP_FRAMES,
                       n_iter_no_change=10 if epochs is None else n, random_state=seed)
    extra = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        if held is None:
            mlp.fit((x - mean) / scale, y)
        else:
            if mirror:
                xv, yv = _with_mirror(xv, yv)
            extra = _fit_held_out(mlp, (x - mean) / scale, y, (xv - mean) / scale, yv, n,
                                  log=log, fixed=epochs is not None)
            extra["held_out_frames"] = int(len(held[2]))

    def f32(a):                                    # the precision the file keeps
        return np.asarray(a, dtype=np.float32).astype(np.float64)

    return JointModel(f32(mean), f32(scale), [f32(w) for w in mlp.coefs_],
                      [f32(b) for b in mlp.intercepts_], int(lag),
                      {"frames": int(frames), "hidden": list(hidden), "seed": seed,
                       "iterations": int(extra.pop("epochs", mlp.n_iter_)), "alpha": alpha,
                       "mirror": bool(mirror), "epochs_fixed": epochs is not None, **extra},
                      bool(mirror))


#: Epochs of each of :func:`cross_fit`'s two perceptrons (as the shipped model's third member).
CROSS_FIT_EPOCHS = 30


def cross_fit(items, hidden=HIDDEN, epochs=CROSS_FIT_EPOCHS, seed=0, log=None):
    """``(joints, half)``: world joints (T, 15, 3) of every clip of ``items`` [(ClipTruth,
    ClipPose)], each from a joint model that did not learn from that clip, for a model that
    learns from joints (the posture forest, ``train --task posture --joints``): joints of the
    clips a joint model fitted are better than any new clip's, and a model trained on them
    would trust them too much. The clips are split at random (``seed``) into two halves
    (``half``: True for the first); a perceptron (:func:`train_joints`, ``hidden``, mirror
    images, exactly ``epochs`` epochs, seed ``seed + 1``) is trained on each half and gives
    the other half's joints."""
    if len(items) < 2:
        raise ValueError("cross-fitted joints need at least two training clips")
    half = np.random.default_rng(seed).permutation(len(items)) < len(items) // 2
    models = []
    for side in (True, False):
        if log:
            log(f"cross-fit: joint model on {int((half == side).sum())} of {len(items)} clips")
        models.append(train_joints([it for it, h in zip(items, half) if h == side],
                                   hidden=hidden, mirror=True, epochs=epochs, seed=seed + 1,
                                   log=log))
    joints = [models[1 if h else 0].predict_world(pose.world, pose.conf)
              for (_, pose), h in zip(items, half)]
    return joints, half
