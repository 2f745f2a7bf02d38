"""Posture per frame and the fall alarm, from the 3D key points (host side; DESIGN.md 3.6,
docs/keypoints.md 3-4).

* Input: a clip's key points in world coordinates (``sim.pose_eval.ClipPose.world``: Z up, floor
  at 0, from the clip's camera mounting) and their confidences (weight sums), the joint
  model's joints, and the person mask's top (:func:`mask_top`, :func:`mask_at_edge`) and
  median range (:func:`mask_range`).
* Posture: :func:`features` (heights of the head, neck, torso, hips, knees and hands; hands
  above the shoulders; trunk tilt; vertical and horizontal extent; horizontal and vertical
  speed), the same of the joints and of the mask's top (:func:`posture_inputs`) -> a random
  forest or boosted trees learned on the training split's frames (:func:`train_posture`),
  shipped as ``golden/models/posture.npz`` (:class:`PostureModel`). A model with a
  look-ahead (``delay``) also reads frame ``k + delay``'s features, so a live stream knows
  frame ``k``'s posture that many frames late; without one it is causal.
* Fall alarm (:class:`FallAlarm`, causal: frame ``k`` uses frames ``<= k`` only): a fast drop
  of the upper body of a well-seen person, confirmed by the mask's top, then, 0.8 s after
  the drop began, half a second in which the person is only seen lying low, or not seen.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .body import J

__all__ = ["POSTURES", "FEATURES", "BASE_FEATURES", "CHANGE_FRAMES", "features",
           "JOINT_FEATURES", "joint_features", "posture_inputs",
           "PostureModel", "PostureModelError",
           "train_posture", "default_posture_path", "POSTURE_TREES", "POSTURE_DEPTH",
           "POSTURE_MIN_LEAF", "FallAlarm", "fall_events", "SEEN_PARTS", "cut_by_edge",
           "EDGE_PX", "upper_height", "UPPER_BODY", "postures", "NO_PERSON",
           "AHEAD", "ahead", "MAX_DELAY", "POSTURE_DELAY",
           "MASK_BASE", "MASK_FEATURES", "mask_features", "mask_top", "mask_at_edge",
           "mask_range"]

#: The classes the camera issue labels (``sim.motion.POSTURES``).
POSTURES = ("standing", "walking", "sitting", "bending", "lying", "arms_raised", "falling")

#: The features of one frame (the posture models before session 24 read these alone).
BASE_FEATURES = ("head_z", "neck_z", "torso_z", "hip_z", "knee_z", "hand_z",
                 "hand_above_shoulder", "upper_z", "top_z", "tilt", "extent_z", "extent_xy",
                 "speed_xy", "speed_z")
#: Each of them also as its change since this many frames back (docs/keypoints.md 4).
CHANGE_FRAMES = 5
FEATURES = BASE_FEATURES + tuple(f"{name}_change" for name in BASE_FEATURES)
#: The same features of the joint model's joints (``sim.joints``), which a posture model may
#: read after :data:`FEATURES` (the shipped one since session 27, docs/keypoints.md 4).
JOINT_FEATURES = tuple(f"joints_{name}" for name in FEATURES)
#: Features of the person mask's top (:func:`mask_top`, :func:`mask_at_edge`), which a
#: posture model may read after :data:`JOINT_FEATURES` (since session 29): the top's height,
#: its height above the key points' and the joints' upper body and above the joints' higher
#: hand, whether the mask touches the image edge; then the change of each since
#: :data:`CHANGE_FRAMES` back. NaN where the mask is too small for a top.
MASK_BASE = ("mask_top", "mask_top_over_upper", "mask_top_over_joints_upper",
             "mask_top_over_joints_hand", "mask_at_edge")
MASK_FEATURES = MASK_BASE + tuple(f"{name}_change" for name in MASK_BASE)
#: The feature sets a posture model can read: the key points', the joints' and the mask's
#: (since session 29), the key points' and the joints' (session 27), the key points'
#: (sessions 24-26), the 14 base features (before session 24).
INPUT_SETS = (FEATURES + JOINT_FEATURES + MASK_FEATURES, FEATURES + JOINT_FEATURES, FEATURES,
              BASE_FEATURES)
#: A model with a look-ahead of ``delay`` frames (since session 29) reads, after its set's
#: features of frame ``k``, the same of frame ``k + delay`` under these names: frame ``k``'s
#: posture is known ``delay`` frames late (docs/keypoints.md 4).
AHEAD = "_ahead"
#: The longest look-ahead a model may have, in frames (a second at 30 frames a second).
MAX_DELAY = 30
#: The shipped model's look-ahead (chosen on two validation renders, docs/keypoints.md 4).
POSTURE_DELAY = 4


def ahead(names):
    """The look-ahead features' names of the feature set ``names``."""
    return tuple(f"{name}{AHEAD}" for name in names)


def _whole_delay(delay):
    """Whether ``delay`` is a look-ahead a model may have: whole frames, 0 to MAX_DELAY."""
    return type(delay) is int and 0 <= delay <= MAX_DELAY

#: A part has a key point when its weight sum reaches this (one full-weight pixel).
MIN_CONF = 255
#: A frame sees the person well with at least this many parts present.
SEEN_PARTS = 9
_SPEED_XY_FRAMES = 8
_SPEED_Z_FRAMES = 5
_MEDIAN_FRAMES = 3


def _filled(world, conf):
    """Missing key points (confidence below MIN_CONF) take the mean of the frame's present
    ones; a frame without any keeps the previous frame's. Frames before the first with a key
    point take that frame's (they are reported as ``NO_PERSON`` anyway; this keeps the speeds
    of the first frames with a person from measuring a jump from nothing)."""
    w = np.array(world, dtype=np.float64)
    ok = (np.asarray(conf) >= MIN_CONF) & np.isfinite(w[..., 0])
    any_ok = ok.any(axis=1)
    if not any_ok.any():
        return np.zeros_like(w)
    for k in range(len(w)):
        if not any_ok[k]:
            if k:
                w[k] = w[k - 1]
        elif not ok[k].all():
            w[k, ~ok[k]] = w[k, ok[k]].mean(axis=0)
    first = int(np.argmax(any_ok))
    w[:first] = w[first]
    return w


def _causal_median(x, n):
    out = np.empty_like(x)
    for k in range(len(x)):
        out[k] = np.median(x[max(0, k - n + 1):k + 1], axis=0)
    return out


def _rate(x, n, fps):
    idx = np.arange(len(x))
    lo = np.maximum(idx - n, 0)
    return (x[idx] - x[lo]) / (np.maximum(idx - lo, 1)[:, None] / fps if x.ndim == 2
                               else np.maximum(idx - lo, 1) / fps)


#: The key points whose median height is the fall alarm's upper body (:func:`upper_height`).
UPPER_BODY = ("head", "neck", "torso", "l_shoulder", "r_shoulder")


def upper_height(world, conf):
    """(T,) the upper body's height: median Z of the head, neck, torso and shoulder key points
    (filled, causal 3-frame median). Five, not three: two wrongly labelled parts cannot pull it
    down (docs/keypoints.md 4)."""
    w = _causal_median(_filled(world, conf), _MEDIAN_FRAMES)
    return np.median(w[:, [J[name] for name in UPPER_BODY], 2], axis=1)


def features(world, conf, fps):
    """(T, len(FEATURES)) posture features of a clip's key points: :data:`BASE_FEATURES`, then
    the change of each since :data:`CHANGE_FRAMES` frames back (the first frames: since frame
    0). Causal: frame ``k`` reads frames ``<= k`` only."""
    w = _causal_median(_filled(world, conf), _MEDIAN_FRAMES)
    z = w[:, :, 2]
    hip = 0.5 * (w[:, J["l_hip"]] + w[:, J["r_hip"]])
    up = w[:, J["neck"]] - hip
    tilt = np.degrees(np.arccos(np.clip(up[:, 2] / np.maximum(np.linalg.norm(up, axis=1),
                                                              1e-6), -1, 1)))
    hands = np.maximum(z[:, J["l_hand"]], z[:, J["r_hand"]])
    shoulders = 0.5 * (z[:, J["l_shoulder"]] + z[:, J["r_shoulder"]])
    upper = np.median(z[:, [J["head"], J["neck"], J["torso"]]], axis=1)
    top = z[:, [J["head"], J["neck"], J["l_shoulder"], J["r_shoulder"]]].max(axis=1)
    knee = 0.5 * (z[:, J["l_knee"]] + z[:, J["r_knee"]])
    ext_z = z.max(axis=1) - z.min(axis=1)
    ext_xy = np.linalg.norm(w[:, :, :2].max(axis=1) - w[:, :, :2].min(axis=1), axis=1)
    speed_xy = np.linalg.norm(_rate(hip[:, :2], _SPEED_XY_FRAMES, fps), axis=1)
    speed_z = _rate(upper, _SPEED_Z_FRAMES, fps)
    base = np.stack([z[:, J["head"]], z[:, J["neck"]], z[:, J["torso"]], hip[:, 2], knee,
                     hands, hands - shoulders, upper, top, tilt, ext_z, ext_xy, speed_xy,
                     speed_z], axis=1)
    back = np.maximum(np.arange(len(base)) - CHANGE_FRAMES, 0)
    return np.concatenate([base, base - base[back]], axis=1)


def joint_features(joints, fps):
    """(T, len(:data:`JOINT_FEATURES`)): :func:`features` of a clip's joints (T, 15, 3), world
    coordinates, from the joint model (NaN: none, in the frames with too few key points)."""
    j = np.asarray(joints, dtype=np.float64)
    ok = np.isfinite(j).all(axis=2)
    return features(np.where(ok[..., None], j, 0.0), np.where(ok, float(MIN_CONF), 0.0), fps)


def mask_features(top, top_edge, x):
    """(T, len(:data:`MASK_FEATURES`)) of the person mask's top ``top`` (T,) and edge flags
    ``top_edge`` (T,), beside ``x``, the same frames' key-point and joint features."""
    top = np.asarray(top, dtype=np.float64)
    edge = np.asarray(top_edge, dtype=np.float64)
    if top.shape != (len(x),) or edge.shape != (len(x),):
        raise ValueError(f"mask top {top.shape} and edge {edge.shape}: one per frame of "
                         f"{len(x)}")
    n = len(FEATURES)
    up = FEATURES.index("upper_z")
    base = np.stack([top, top - x[:, up], top - x[:, n + up],
                     top - x[:, n + FEATURES.index("hand_z")], edge], axis=1)
    back = np.maximum(np.arange(len(base)) - CHANGE_FRAMES, 0)
    return np.concatenate([base, base - base[back]], axis=1)


def posture_inputs(world, conf, fps, joints=None, delay=0, top=None, top_edge=None):
    """A clip's posture features: :func:`features` of its key points, then, with ``joints``
    (world coordinates), :func:`joint_features`, then with the person mask's ``top`` and
    ``top_edge`` (they need the joints), :func:`mask_features`; with a look-ahead of
    ``delay`` frames, then the same again of frame ``k + delay`` (:data:`AHEAD`; the clip's
    last ``delay`` frames read its last frame there, as a stream that ends does)."""
    x = features(world, conf, fps)
    if joints is not None:
        x = np.concatenate([x, joint_features(joints, fps)], axis=1)
    if top is not None or top_edge is not None:
        if joints is None or top is None or top_edge is None:
            raise ValueError("the mask's features need the joints, the top and the edge flags")
        x = np.concatenate([x, mask_features(top, top_edge, x)], axis=1)
    if delay:
        later = np.minimum(np.arange(len(x)) + delay, len(x) - 1)
        x = np.concatenate([x, x[later]], axis=1)
    return x


class PostureModelError(ValueError):
    """A posture model file that cannot be used."""


def default_posture_path():
    return Path(__file__).resolve().parent.parent / "golden" / "models" / "posture.npz"


@dataclass
class PostureModel:
    """Binary decision trees over :data:`FEATURES` (``inputs``: the models before session 24
    read :data:`BASE_FEATURES` alone, the first columns), all trees' nodes in one set of
    arrays. Node ``i`` tests ``x[feature[i]] <= threshold[i]`` (then ``left[i]``, else
    ``right[i]``: indices into the same arrays; ``x`` rounded to float32 first when
    ``float32_inputs``; a NaN feature goes left where ``nan_left[i]``, else right). Tree ``t``
    starts at node ``roots[t]``; a leaf has ``feature == -1``. Two kinds:

    * ``"forest"``: a leaf holds how many training frames of each class reached it,
      ``counts[i]`` (its tree's bootstrap draw). A frame's class has the largest sum of its
      leaves' fractions over the trees (the earlier class on a tie), as scikit-learn's random
      forest votes. One tree whose leaves hold a single class each is the decision tree
      shipped until session 23, which :meth:`load` still reads from its JSON file.
    * ``"boosting"``: gradient-boosted trees (scikit-learn's
      ``HistGradientBoostingClassifier``): tree ``t`` adds its leaf's ``leaf_value`` to the
      score of class ``tree_class[t]``; the scores start at ``bias`` (``-inf`` for a class
      the training frames do not hold), and the class with the largest score wins (the
      earlier on a tie). The trees are summed in order, as scikit-learn does, so the scores
      are its raw predictions bit for bit."""

    feature: np.ndarray
    threshold: np.ndarray
    left: np.ndarray
    right: np.ndarray
    counts: np.ndarray
    roots: np.ndarray
    training: dict
    #: scikit-learn's forests compare the features rounded to float32 (the old JSON tree and
    #: the boosted trees: not)
    float32_inputs: bool = True
    #: the features the model reads: the first ``len(inputs)`` columns of
    #: :func:`posture_inputs` (with ``delay``: a set of :data:`INPUT_SETS`, then its
    #: :func:`ahead` names)
    inputs: tuple = FEATURES
    kind: str = "forest"
    #: boosting: each node's value (a leaf's), each tree's class, the classes' start scores
    leaf_value: np.ndarray = None
    tree_class: np.ndarray = None
    bias: np.ndarray = None
    #: where a NaN feature goes (None: right everywhere)
    nan_left: np.ndarray = None
    #: the look-ahead in frames: frame ``k``'s posture reads frame ``k + delay`` too
    delay: int = 0

    FORMAT = "pcnnpose-posture-forest"
    TREE_FORMAT = "pcnnpose-posture-tree"          # the single tree's JSON (read only)

    KINDS = ("forest", "boosting")

    def __post_init__(self):
        if self.kind not in self.KINDS:
            raise ValueError(f"posture model kind {self.kind!r}: one of {self.KINDS}")
        if not _whole_delay(self.delay):
            raise ValueError(f"posture model delay {self.delay!r}: whole frames, 0 to "
                             f"{MAX_DELAY}")
        self.inputs = tuple(self.inputs)
        if self.inputs not in [names + (ahead(names) if self.delay else ())
                               for names in INPUT_SETS]:
            raise ValueError(f"posture model: {len(self.inputs)} features that are not a "
                             f"feature set {'with' if self.delay else 'without'} look-ahead")
        self.feature = np.asarray(self.feature, dtype=np.int64)
        self.threshold = np.asarray(self.threshold, dtype=np.float64)
        self.left = np.asarray(self.left, dtype=np.int64)
        self.right = np.asarray(self.right, dtype=np.int64)
        self.roots = np.asarray(self.roots, dtype=np.int64)
        n = len(self.feature)
        self.nan_left = (np.zeros(n, dtype=bool) if self.nan_left is None
                         else np.asarray(self.nan_left, dtype=bool))
        if self.kind == "forest":
            self.counts = np.asarray(self.counts, dtype=np.int64)
            tot = self.counts.sum(axis=1, keepdims=True) if self.counts.ndim == 2 else 1
            self.value = self.counts / np.maximum(tot, 1)       # each leaf's class fractions
            self.start = np.zeros(len(POSTURES))
        else:
            self.leaf_value = np.asarray(self.leaf_value, dtype=np.float64)
            self.tree_class = np.asarray(self.tree_class, dtype=np.int64)
            self.bias = np.asarray(self.bias, dtype=np.float64)
            self.start = self.bias
            self.value = None
            if (self.leaf_value.shape == (n,) and self.tree_class.shape == self.roots.shape
                    and ((self.tree_class >= 0) & (self.tree_class < len(POSTURES))).all()):
                # each node's contribution: its value in its tree's class column
                tree = np.searchsorted(self.roots, np.arange(n), side="right") - 1
                self.value = np.zeros((n, len(POSTURES)))
                self.value[np.arange(n), self.tree_class[np.maximum(tree, 0)]] = self.leaf_value

    @property
    def trees(self):
        return len(self.roots)

    @property
    def reads_joints(self):
        """Whether the model reads :data:`JOINT_FEATURES` (then :func:`postures` needs the
        joint model's joints)."""
        return JOINT_FEATURES[0] in self.inputs

    @property
    def reads_mask(self):
        """Whether the model reads :data:`MASK_FEATURES` (then :func:`postures` needs the
        person mask's top and edge flags)."""
        return MASK_FEATURES[0] in self.inputs

    @property
    def nodes(self):
        return len(self.feature)

    @property
    def leaves(self):
        return int((self.feature < 0).sum())

    def votes(self, X):
        """(len(X), len(POSTURES)) the classes' scores: a forest's sums of the leaves' class
        fractions, boosted trees' start scores plus their leaves' values."""
        X = np.asarray(X, dtype=np.float64)
        if X.ndim != 2 or X.shape[1] < len(self.inputs):
            raise ValueError(f"posture model: frames of {X.shape[1:]} features, it reads "
                             f"{len(self.inputs)}")
        X = X[:, :len(self.inputs)]
        if self.float32_inputs:
            X = X.astype(np.float32).astype(np.float64)
        rows = np.arange(len(X))
        out = np.tile(self.start, (len(X), 1))
        for root in self.roots:
            node = np.full(len(X), root, dtype=np.int64)
            while True:
                f = self.feature[node]
                inner = f >= 0
                if not inner.any():
                    break
                x = X[rows, np.maximum(f, 0)]
                go_left = (x <= self.threshold[node]) | (np.isnan(x) & self.nan_left[node])
                node = np.where(inner, np.where(go_left, self.left[node], self.right[node]),
                                node)
            out += self.value[node]
        return out

    def predict(self, X):
        return np.asarray(POSTURES)[np.argmax(self.votes(X), axis=1)]

    def save(self, path):
        """Write the model as an NPZ file (``path`` as given, no suffix added)."""
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        meta = {"format": self.FORMAT, "version": 1 if self.kind == "forest" else 2,
                "kind": self.kind, "features": list(self.inputs), "classes": list(POSTURES),
                "float32_inputs": bool(self.float32_inputs), "training": self.training}
        if self.delay:
            meta.update(version=3, delay=self.delay)
        if self.kind == "forest":
            own = {"counts": self.counts.astype(np.uint32)}
        else:
            own = {"leaf_value": self.leaf_value, "tree_class": self.tree_class.astype(np.int8),
                   "bias": self.bias, "nan_left": self.nan_left}
        with open(p, "wb") as f:
            np.savez_compressed(f, meta=np.array(json.dumps(meta)),
                                feature=self.feature.astype(np.int16),
                                threshold=self.threshold, left=self.left.astype(np.int32),
                                right=self.right.astype(np.int32),
                                roots=self.roots.astype(np.int32), **own)
        return p

    @classmethod
    def load(cls, path=None):
        """The model in ``path`` (default: the shipped one): this class's NPZ file, or the
        single tree's JSON file of the models before session 23."""
        p = Path(path) if path is not None else default_posture_path()
        try:
            head = p.read_bytes()[:2]
        except OSError as e:
            raise PostureModelError(f"posture model {p}: cannot read ({e.strerror})") from None
        m = cls._load_npz(p) if head == b"PK" else cls._load_tree_json(p)
        m._check(p)
        return m

    @classmethod
    def _load_npz(cls, p):
        import zipfile
        try:
            with open(p, "rb") as fh, np.load(fh, allow_pickle=False) as z:
                if "meta" not in z.files:
                    raise PostureModelError(f"posture model {p}: not a {cls.FORMAT} file")
                meta = json.loads(str(z["meta"]))
                if not isinstance(meta, dict) or meta.get("format") != cls.FORMAT:
                    raise PostureModelError(f"posture model {p}: not a {cls.FORMAT} file")
                kind = meta.get("kind", "forest")
                if kind not in cls.KINDS:
                    raise PostureModelError(f"posture model {p}: kind {kind!r}, not one of "
                                            f"{', '.join(cls.KINDS)}")
                names = ("feature", "threshold", "left", "right", "roots") + (
                    ("counts",) if kind == "forest" else ("leaf_value", "tree_class", "bias",
                                                          "nan_left"))
                missing = [k for k in names if k not in z.files]
                if missing:
                    raise PostureModelError(f"posture model {p}: no {', '.join(missing)}")
                arrays = {k: z[k] for k in names}
        except PostureModelError:
            raise
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
            raise PostureModelError(f"posture model {p}: not a readable NPZ file ({e})") from None
        delay = meta.get("delay", 0)
        if not _whole_delay(delay):
            raise PostureModelError(f"posture model {p}: delay {delay!r}, not whole frames "
                                    f"0 to {MAX_DELAY}")
        inputs = cls._inputs(p, meta, delay)
        ints = [k for k in ("feature", "left", "right", "counts", "roots", "tree_class")
                if k in arrays]
        floats = [k for k in ("threshold", "leaf_value", "bias") if k in arrays]
        if (not all(arrays[k].dtype.kind in "iu" for k in ints)
                or not all(arrays[k].dtype.kind == "f" for k in floats)
                or arrays.get("nan_left", np.zeros(0, bool)).dtype.kind != "b"):
            raise PostureModelError(f"posture model {p}: inconsistent tree arrays (types)")
        if kind == "boosting":
            arrays["counts"] = None
        try:
            return cls(**arrays, training=dict(meta.get("training") or {}),
                       float32_inputs=bool(meta.get("float32_inputs", True)), inputs=inputs,
                       kind=kind, delay=delay)
        except (ValueError, IndexError) as e:
            raise PostureModelError(f"posture model {p}: inconsistent tree arrays ({e})") from None

    @staticmethod
    def _inputs(p, meta, delay=0):
        """The features a model file says it reads, one of :data:`INPUT_SETS`: with
        :data:`MASK_FEATURES` after :data:`FEATURES` and :data:`JOINT_FEATURES` (since session
        29), those two (session 27), :data:`FEATURES` alone (sessions 24-26), or
        :data:`BASE_FEATURES` (the models before session 24); with a look-ahead, then their
        :func:`ahead` names."""
        for names in INPUT_SETS:
            names = names + (ahead(names) if delay else ())
            if meta.get("features") == list(names) and meta.get("classes") == list(POSTURES):
                return names
        raise PostureModelError(f"posture model {p}: made for other features or classes")

    @classmethod
    def _load_tree_json(cls, p):
        try:
            d = json.loads(p.read_text())
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise PostureModelError(f"posture model {p}: not JSON or NPZ ({e})") from None
        if not isinstance(d, dict) or d.get("format") != cls.TREE_FORMAT:
            raise PostureModelError(f"posture model {p}: not a {cls.FORMAT} or "
                                    f"{cls.TREE_FORMAT} file")
        inputs = cls._inputs(p, d)
        try:
            label = np.asarray([int(x) for x in d["label"]])
            feature = [int(x) for x in d["feature"]]
            counts = np.zeros((len(label), len(POSTURES)), dtype=np.int64)
            ok = len(label) == len(feature) and ((0 <= label) & (label < len(POSTURES))).all()
            if not ok:
                raise PostureModelError(f"posture model {p}: inconsistent tree arrays")
            counts[np.arange(len(label)), label] = 1
            return cls(feature, [float(x) for x in d["threshold"]],
                       [int(x) for x in d["left"]], [int(x) for x in d["right"]], counts, [0],
                       dict(d.get("training", {})), float32_inputs=False, inputs=inputs)
        except (KeyError, TypeError, ValueError) as e:
            if isinstance(e, PostureModelError):
                raise
            raise PostureModelError(f"posture model {p}: bad field ({e})") from None

    def _check(self, p):
        n = self.nodes
        if self.kind == "forest":
            ok = self.counts.shape == (n, len(POSTURES))
        else:
            # the value table is only built from consistent arrays; no class scores +inf or
            # NaN, and at least one can win
            ok = (self.value is not None and self.bias.shape == (len(POSTURES),)
                  and not np.isnan(self.bias).any() and (self.bias < np.inf).all()
                  and np.isfinite(self.bias).any() and np.isfinite(self.leaf_value).all())
        ok = ok and n > 0 and all(len(a) == n for a in (self.threshold, self.left, self.right,
                                                        self.nan_left))
        ok = ok and len(self.roots) > 0 and self.roots[0] == 0 and (
            np.diff(self.roots) > 0).all() and self.roots[-1] < n
        if ok:
            end = np.append(self.roots[1:], n)
            tree_end = end[np.searchsorted(self.roots, np.arange(n), side="right") - 1]
            inner = self.feature >= 0
            idx = np.arange(n)
            ok = bool(((self.feature >= -1) & (self.feature < len(self.inputs))).all())
            # children lie after their node, inside its own tree: no loops, no jumps across
            for c in (self.left, self.right):
                ok = ok and bool(((c > idx) & (c < tree_end))[inner].all())
            ok = ok and not bool(np.isnan(self.threshold).any())
            if self.kind == "forest":
                leaf = self.counts[~inner]
                ok = ok and bool((leaf >= 0).all() and (leaf.sum(axis=1) > 0).all())
        if not ok:
            raise PostureModelError(f"posture model {p}: inconsistent tree arrays")


#: The posture reported for a frame without any key point.
NO_PERSON = "none"


def postures(pmodel, world, conf, fps, joints=None, top=None, top_edge=None):
    """Posture names of a clip's frames (:data:`NO_PERSON` where no part has a key point;
    a model with a look-ahead reads frame ``k + delay`` for frame ``k``, so in a live stream
    frame ``k``'s posture is known once frame ``k + delay`` is in);
    ``joints``: the joint model's world joints of the same frames, which a model that
    :attr:`~PostureModel.reads_joints` needs (others ignore them); ``top``, ``top_edge``: the
    person mask's top and edge flags (:func:`mask_top`, :func:`mask_at_edge`), which a model
    that :attr:`~PostureModel.reads_mask` needs."""
    if pmodel.reads_joints and joints is None:
        raise ValueError("this posture model reads the joint model's joints: give joints")
    if pmodel.reads_mask and (top is None or top_edge is None):
        raise ValueError("this posture model reads the person mask's top: give top and "
                         "top_edge")
    mask = pmodel.reads_mask
    out = pmodel.predict(posture_inputs(world, conf, fps,
                                        joints if pmodel.reads_joints else None,
                                        pmodel.delay, top if mask else None,
                                        top_edge if mask else None))
    out = out.astype("<U12")
    out[~(np.asarray(conf) >= MIN_CONF).any(axis=1)] = NO_PERSON
    return out


#: The shipped posture model's size (chosen on two validation renders, docs/keypoints.md 4):
#: trees (1: a single decision tree, as shipped until session 23), depth (0: no limit) and
#: training frames per leaf at least.
POSTURE_TREES = 50
POSTURE_DEPTH = 0
POSTURE_MIN_LEAF = 20
#: Boosted trees (``kind="boosting"``): iterations (one tree per class each), the learning
#: rate and the leaves of a tree at most.
BOOST_ITERATIONS = 200
BOOST_RATE = 0.1
BOOST_LEAVES = 31


def train_posture(X, y, trees=POSTURE_TREES, max_depth=POSTURE_DEPTH,
                  min_leaf=POSTURE_MIN_LEAF, seed=0, kind="forest",
                  iterations=BOOST_ITERATIONS, rate=BOOST_RATE, leaves=BOOST_LEAVES, delay=0):
    """Learn the model on training frames ``X`` (features) with labels ``y`` (names): a
    random forest of ``trees`` trees (each on a bootstrap draw of the frames, testing the
    best of sqrt(n) of a frame's n features at each node), or with ``trees=1`` a single
    decision tree on all frames and features; ``kind="boosting"``: gradient-boosted trees
    (``iterations`` rounds of one tree per class with at most ``leaves`` leaves, learning
    rate ``rate``; ``trees`` is not used). ``delay``: the frames' features carry a look-ahead
    of that many frames (:func:`posture_inputs` with ``delay``), which the model records."""
    from sklearn.ensemble import RandomForestClassifier
    from sklearn.tree import DecisionTreeClassifier
    y = np.asarray(y)
    X = np.asarray(X, dtype=np.float64)
    if not _whole_delay(delay):
        raise ValueError(f"posture training: a look-ahead of 0 to {MAX_DELAY} whole frames, "
                         f"not {delay!r}")
    widths = {len(names) * (2 if delay else 1): names + (ahead(names) if delay else ())
              for names in INPUT_SETS}
    if X.ndim != 2 or X.shape[1] not in widths or len(X) != len(y):
        raise ValueError(f"posture training: {X.shape} frames of features for {len(y)} "
                         f"labels; a frame has {len(FEATURES)} features (or the first "
                         f"{len(BASE_FEATURES)}, or {len(FEATURES)} more of the joints, "
                         f"then {len(MASK_FEATURES)} of the mask)"
                         + (", twice with the look-ahead" if delay else ""))
    bad = set(np.unique(y)) - set(POSTURES)
    if bad:
        raise ValueError(f"posture labels not in {POSTURES}: {sorted(bad)}")
    if trees < 1 or max_depth < 0 or min_leaf < 1:
        raise ValueError("a posture model needs trees >= 1, max_depth >= 0, min_leaf >= 1")
    idx = np.array([POSTURES.index(v) for v in y])
    depth = max_depth or None
    if kind == "forest" and MASK_FEATURES[0] in widths[X.shape[1]]:
        raise ValueError("the mask's features are for boosted trees (kind='boosting'): a "
                         "forest's file keeps no direction for their NaN")
    if kind == "boosting":
        return _train_boosting(X, idx, depth, min_leaf, seed, iterations, rate, leaves,
                               widths[X.shape[1]], delay)
    if kind != "forest":
        raise ValueError(f"posture model kind {kind!r}: one of {PostureModel.KINDS}")
    if trees == 1:
        clf = DecisionTreeClassifier(max_depth=depth, min_samples_leaf=min_leaf,
                                     random_state=seed).fit(X, idx)
        ests = [clf]
    else:
        clf = RandomForestClassifier(trees, max_depth=depth, min_samples_leaf=min_leaf,
                                     random_state=seed).fit(X, idx)
        ests = clf.estimators_
    cols = np.asarray(clf.classes_, dtype=np.int64)     # the classes the frames hold
    feature, threshold, left, right, counts, roots = [], [], [], [], [], []
    base = 0
    for est in ests:
        t = est.tree_
        leaf = t.feature < 0
        c = np.zeros((t.node_count, len(POSTURES)), dtype=np.int64)
        # scikit-learn keeps each node's class fractions of its (bootstrap-weighted) frames
        c[:, cols] = np.rint(t.value[:, 0, :] * t.weighted_n_node_samples[:, None])
        if trees == 1:                     # the single tree: one class a leaf, as before
            c = np.eye(len(POSTURES), dtype=np.int64)[np.argmax(c, axis=1)]
        c[~leaf] = 0
        roots.append(base)
        feature.append(np.where(leaf, -1, t.feature))
        threshold.append(np.where(leaf, 0.0, t.threshold))
        left.append(np.where(leaf, -1, t.children_left + base))
        right.append(np.where(leaf, -1, t.children_right + base))
        counts.append(c)
        base += t.node_count
    return PostureModel(np.concatenate(feature), np.concatenate(threshold),
                        np.concatenate(left), np.concatenate(right), np.concatenate(counts),
                        roots, {"frames": int(len(X)), "trees": trees, "max_depth": max_depth,
                                "min_leaf": min_leaf, "seed": seed, "delay": delay},
                        inputs=widths[X.shape[1]], delay=delay)


def _train_boosting(X, idx, depth, min_leaf, seed, iterations, rate, leaves, inputs, delay):
    """:func:`train_posture`'s boosted trees: scikit-learn's histogram gradient boosting
    (no early stopping, so no frame is held back), its trees copied into the model's arrays
    with their thresholds, NaN directions and leaf values."""
    from sklearn.ensemble import HistGradientBoostingClassifier
    if iterations < 1 or not rate > 0 or leaves < 2:
        raise ValueError("boosted posture trees need iterations >= 1, rate > 0, leaves >= 2")
    cols = np.unique(idx)
    if len(cols) < 2:
        raise ValueError(f"boosted posture trees need two classes at least, the frames hold "
                         f"{[POSTURES[c] for c in cols]}")
    clf = HistGradientBoostingClassifier(max_iter=iterations, learning_rate=rate,
                                         max_leaf_nodes=leaves, max_depth=depth,
                                         min_samples_leaf=min_leaf, early_stopping=False,
                                         random_state=seed).fit(X, idx)
    cols = np.asarray(clf.classes_, dtype=np.int64)
    # two classes: one tree a round, its score the second class's against the first's 0
    tree_cols = cols if len(cols) > 2 else cols[1:]
    bias = np.full(len(POSTURES), -np.inf)
    base = np.asarray(clf._baseline_prediction, dtype=np.float64).ravel()
    if len(cols) == 2:
        bias[cols] = [0.0, base[0]]
    else:
        bias[cols] = base
    feature, threshold, left, right, nan_left, value, roots, tree_class = ([] for _ in range(8))
    n = 0
    for round_ in clf._predictors:
        for k, pred in enumerate(round_):
            nd = pred.nodes
            leaf = nd["is_leaf"].astype(bool)
            roots.append(n)
            tree_class.append(tree_cols[k])
            feature.append(np.where(leaf, -1, nd["feature_idx"]))
            threshold.append(np.where(leaf, 0.0, nd["num_threshold"]))
            left.append(np.where(leaf, -1, nd["left"].astype(np.int64) + n))
            right.append(np.where(leaf, -1, nd["right"].astype(np.int64) + n))
            nan_left.append(~leaf & nd["missing_go_to_left"].astype(bool))
            value.append(np.where(leaf, nd["value"], 0.0))
            n += len(nd)
    cat = np.concatenate
    return PostureModel(cat(feature), cat(threshold), cat(left), cat(right), None, roots,
                        {"frames": int(len(X)), "kind": "boosting", "iterations": iterations,
                         "rate": rate, "leaves": leaves, "max_depth": depth or 0,
                         "min_leaf": min_leaf, "seed": seed, "delay": delay},
                        float32_inputs=False, inputs=inputs, kind="boosting",
                        leaf_value=cat(value), tree_class=tree_class, bias=bias,
                        nan_left=cat(nan_left), delay=delay)


#: The mask top (:func:`mask_top`) is this percentile of the person pixels' heights: a robust
#: maximum (a few flying pixels at the edge of the head do not move it).
TOP_PERCENTILE = 98
#: A frame with fewer person pixels has no mask top.
TOP_MIN_PIXELS = 20


def _valid_pixels(depth, mask):
    """``depth`` (T, H, W) and the pixels of ``mask`` (T, H, W) with a valid depth: an
    invalid pixel is no part of the person."""
    depth, mask = np.asarray(depth), np.asarray(mask, dtype=bool)
    if depth.shape != mask.shape or depth.ndim != 3:
        raise ValueError(f"depth {depth.shape} and mask {mask.shape} must be the same (T, H, W)")
    return depth, mask & (depth > 0)


def mask_top(depth, mask, intrinsics, camera):
    """(T,) the world height (m) of the top of each frame's person mask: the
    ``TOP_PERCENTILE``-th percentile of the heights of its valid pixels (``mask`` (T, H, W)
    bool, e.g. the chip's person bits; ``depth`` (T, H, W) mm). NaN where the mask has fewer
    than ``TOP_MIN_PIXELS`` valid pixels. It needs no body-part label, so wrong labels do not
    move it (:class:`FallAlarm`)."""
    depth, mask = _valid_pixels(depth, mask)
    v, u = np.mgrid[0:depth.shape[1], 0:depth.shape[2]]
    out = np.full(len(depth), np.nan)
    for k in range(len(depth)):
        m = mask[k]
        if m.sum() >= TOP_MIN_PIXELS:
            z = camera.camera_to_world(intrinsics.backproject(u[m], v[m], depth[k][m]))[:, 2]
            out[k] = np.percentile(z, TOP_PERCENTILE)
    return out


def mask_at_edge(mask, depth=None):
    """(T,) bool: the person mask (T, H, W) has a pixel (with valid ``depth``, when given)
    within ``EDGE_PX`` of the image's left, right or top edge: its top may be where the image
    ends, not where the person does (:class:`FallAlarm`)."""
    mask = np.asarray(mask, dtype=bool)
    if mask.ndim != 3:
        raise ValueError(f"mask must be (T, H, W), not {mask.shape}")
    if depth is not None:
        mask = mask & (np.asarray(depth) > 0)
    e = EDGE_PX
    return mask[:, :, :e].any(axis=(1, 2)) | mask[:, :, -e:].any(axis=(1, 2)) | mask[:, :e, :].any(
        axis=(1, 2))


def mask_range(depth, mask, intrinsics):
    """(T,) the median radial range (m) of the person mask's valid pixels (``mask`` (T, H, W)
    bool, ``depth`` (T, H, W) z in mm): how far the person is along the camera's rays. NaN
    where the mask has fewer than ``TOP_MIN_PIXELS`` valid pixels (no top there either). The
    fall alarm reads it twice (:class:`FallAlarm`): near the camera's range limit, and as a
    jump from one frame to the next."""
    from .camera import intr_z_over_r
    depth, mask = _valid_pixels(depth, mask)
    if depth.shape[1:] != (intrinsics.height, intrinsics.width):
        raise ValueError(f"frames {depth.shape[2]}x{depth.shape[1]} do not match the intrinsics' "
                         f"{intrinsics.width}x{intrinsics.height}")
    per_mm = 1.0 / (1000.0 * intr_z_over_r(intrinsics))   # z (mm) -> radial range (m)
    out = np.full(len(depth), np.nan)
    for k in range(len(depth)):
        m = mask[k]
        if m.sum() >= TOP_MIN_PIXELS:
            out[k] = np.median(depth[k][m] * per_mm[m])
    return out


@dataclass
class FallAlarm:
    """Causal fall detector over a clip's frames.

    A *drop* at a frame ``k`` that sees the person well (at least ``SEEN_PARTS`` parts): some
    well-seen frame at most ``window_s`` earlier had the upper body (:func:`upper_height`)
    ``drop_m`` or more higher. A drop that is still under way at a well-seen frame with the
    upper body above ``lying_m`` keeps its first frame; a well-seen frame above ``lying_m``
    that is no longer dropping cancels it (the person stopped, e.g. at the bottom of a bend).
    The alarm fires once ``hold_s`` have passed since the drop's first frame and the person
    has been seen only lying low (upper body at most ``lying_m``), or not seen well, for the
    last ``low_s``: the person must end up lying low, or out of sight (a person lying on the
    floor near an SR4000 mounted at 1.2 m is below its field of view). After an alarm it
    re-arms when the person is seen above ``lying_m``.

    Given the person mask's top (:func:`mask_top`, :func:`mask_at_edge`), which needs no part
    label, the alarm uses it twice. A *top drop* at a frame: the mask top is ``top_drop_m`` or
    more below its highest of the ``window_s`` before (frames with a mask top).

    * A key-point drop must be confirmed by a top drop at some frame from its first until
      ``hold_s`` later, else it is cancelled: key points can fall fast where the body does not
      (a slow lie-down whose parts the tree mislabels as the body turns).
    * A top drop at a frame the key points do not see well starts a drop too, unless the mask
      touches the left, right or top edge: a falling person often reaches the image edge or
      loses most part labels before the key points show the drop, while a person walking out
      of the view leaves a low sliver of mask at the edge.

    It also uses the top twice more, for a detected mask (the chip's), which can lose the
    person or jump to something else:

    * Both kinds of drop, and the top drop that confirms a key-point one, are measured only
      over the frames since the last frame without a mask top: a person who walks out of the
      view and a piece of furniture the detection picks up next are not one body that
      dropped. Such a frame does not cancel a drop under way, though: the test that the drop
      goes on looks over the whole ``window_s`` (the detected mask can flicker in the frames
      of a fast fall).
    * A frame the key points do not see well, whose mask top is above ``high_m``, counts as
      the person seen high: a person whose mask reaches that high is not lying on the floor.
    * A frame whose mask top is more than ``top_step_m`` below the previous frame's counts as
      a frame without a mask top: no body's top falls 0.6 m in a frame (18 m/s at 30 frames
      a second), so the mask has lost most of the person there (a still person the
      detection lets go of, leaving a low piece).

    Given the mask's median range too (:func:`mask_range`) and the camera's range limit
    ``max_range_m``, the alarm reads the range twice more:

    * A top drop at a frame whose mask is within ``range_margin_m`` of the range limit does
      not start a drop (as at the image edge): a person walking away past the range loses
      the pixels beyond it, the head's first (they are the farthest along their rays), so the
      mask's top sinks as the person fades out, and they are not seen again.
    * A frame whose mask's range moved more than ``jump_m`` from the previous frame's counts
      as a frame without a mask top: no body moves that far in a frame, so the detected mask
      has handed over from the person to something else (or holds a mix of both), with no
      frame without a mask between.

    The figures were set on the training split and development renders (docs/keypoints.md 4).
    """

    drop_m: float = 0.4
    window_s: float = 0.4
    lying_m: float = 0.6
    hold_s: float = 0.8
    low_s: float = 0.5
    top_drop_m: float = 0.4
    high_m: float = 1.0
    range_margin_m: float = 0.5
    jump_m: float = 1.5
    top_step_m: float = 0.6

    def run(self, world, conf, fps, cut=None, top=None, top_edge=None, top_range=None,
            max_range_m=None):
        """Frame indices at which the alarm fires. ``cut`` (T,) bool: frames where the person
        is cut by the left, right or top edge of the image (:func:`cut_by_edge`); they do
        not count as seeing the person well (walking out of view looks like a drop). ``top``
        (T,) and ``top_edge`` (T,) bool, given together: the mask top's height
        (:func:`mask_top`; NaN = none) and whether the mask touches the edge
        (:func:`mask_at_edge`); without them the key points alone decide. ``top_range``
        (T,) and ``max_range_m``, given together and with the top: the mask's median range
        (m, :func:`mask_range`; NaN = none) and the camera's range limit (m)."""
        h = upper_height(world, conf)
        seen = (np.asarray(conf) >= MIN_CONF).sum(axis=1) >= SEEN_PARTS
        if cut is not None:
            seen &= ~np.asarray(cut, dtype=bool)
        if (top is None) != (top_edge is None):
            raise ValueError("the mask top needs its edge flags: give top and top_edge together")
        if top is not None:
            top = np.asarray(top, dtype=np.float64)
            top_edge = np.asarray(top_edge, dtype=bool)
            if top.shape != h.shape or top_edge.shape != h.shape:
                raise ValueError(f"top {top.shape} and top_edge {top_edge.shape}: the clip has "
                                 f"{len(h)} frames")
            has_top = np.isfinite(top)
            # (a comparison with NaN, a frame without a top, is False)
            sink = np.concatenate([[False], top[:-1] - top[1:] > self.top_step_m])
            has_top &= ~sink                         # the mask lost most of the person
        if (top_range is None) != (max_range_m is None):
            raise ValueError("the mask's range needs the camera's: give top_range and "
                             "max_range_m together")
        if top_range is not None:
            if top is None:
                raise ValueError("top_range needs the mask top: give top and top_edge too")
            rng = np.asarray(top_range, dtype=np.float64)
            if rng.shape != h.shape:
                raise ValueError(f"top_range {rng.shape}: the clip has {len(h)} frames")
            if not max_range_m > 0:
                raise ValueError(f"max_range_m must be > 0, not {max_range_m}")
            # at the range limit, the top may be where the range ends, as at the image edge
            top_edge = top_edge | (rng >= max_range_m - self.range_margin_m)
            jump = np.concatenate([[False], np.abs(np.diff(rng)) > self.jump_m])
            has_top &= ~jump
        win = max(1, int(round(self.window_s * fps)))
        hold = max(1, int(round(self.hold_s * fps)))
        low = max(1, int(round(self.low_s * fps)))
        fired, start, armed, last_high, top_ok = [], None, True, None, False
        def drop_from(k, first):
            # the well-seen frame ``k``'s upper body is drop_m below a well-seen one from ``first``
            prev = [h[a] for a in range(first, k) if seen[a]]
            return bool(seen[k] and prev and max(prev) - h[k] >= self.drop_m)

        since = 0                # drops start from here: after the last frame without a top
        for k in range(len(h)):
            if top is not None and not has_top[k]:
                since = k + 1
            lo = max(since, k - win)
            still = drop_from(k, max(0, k - win))       # keeps a drop under way across a gap
            dropping = still if lo == max(0, k - win) else drop_from(k, lo)
            top_drop = False
            if top is not None and has_top[k]:
                tops = [top[a] for a in range(lo, k) if has_top[a]]
                top_drop = bool(tops) and max(tops) - top[k] >= self.top_drop_m
            if seen[k] and h[k] > self.lying_m:
                last_high = k
                if not still:
                    start = None
                if start is None:
                    armed = True
            elif top is not None and not seen[k] and has_top[k] and top[k] > self.high_m:
                last_high = k
            if armed and start is None and (dropping or (top_drop and not seen[k]
                                                         and not top_edge[k])):
                start, top_ok = k, top is None
            if start is not None and top_drop:
                top_ok = True
            if start is not None and not top_ok and k - start >= hold:
                start = None                 # the key points dropped, the body did not
            if (start is not None and top_ok and k - start >= hold
                    and (last_high is None or k - last_high >= low)):
                fired.append(k)
                start, armed = None, False
        return fired


#: A key point this close (pixels) to the left, right or top edge: the person is cut off.
EDGE_PX = 6


def cut_by_edge(kp, conf, intrinsics):
    """(T,) bool: a present key point (camera coordinates ``kp`` (T, 15, 3)) projects within
    ``EDGE_PX`` of the image's left, right or top edge."""
    uv = intrinsics.project(kp)
    ok = (np.asarray(conf) >= MIN_CONF) & np.isfinite(uv[..., 0])
    u, v = np.where(ok, uv[..., 0], intrinsics.width / 2), np.where(ok, uv[..., 1],
                                                                     intrinsics.height / 2)
    near = (u < EDGE_PX) | (u > intrinsics.width - 1 - EDGE_PX) | (v < EDGE_PX)
    return (near & ok).any(axis=1)


def fall_events(postures):
    """True when a clip's posture labels contain a fall."""
    return bool(np.any(np.asarray(postures) == "falling"))
