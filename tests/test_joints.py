"""The host's joint model (sim/joints.py): its inputs, what it learns, its file."""

import json

import numpy as np
import pytest

from golden.tree import N_PARTS
from sim.camera import Camera, Intrinsics
from sim.joints import (
    MIN_POINTS,
    SWAP,
    JointEnsemble,
    JointModel,
    JointModelError,
    features,
    mirror_rows,
    train_joints,
)
from sim.pose_eval import ClipPose, ClipTruth, joints_eval, with_joints


def _camera():
    return Camera(intrinsics=Intrinsics.from_fov(176, 144), height_m=1.2, pitch_deg=8.0)


def test_features_are_relative_to_the_confidence_weighted_mean():
    world = np.zeros((1, N_PARTS, 3))
    world[0, :, 0] = np.arange(N_PARTS)
    world[0, :, 2] = 1.0
    world[0, 3] = np.nan                      # part 3 has no key point
    conf = np.ones((1, N_PARTS))
    conf[0, 0] = 3.0
    x, ref, n = features(world, conf)
    have = np.arange(N_PARTS) != 3
    w = np.where(have, conf[0], 0)
    mean_x = (world[0, have, 0] * w[have]).sum() / w.sum()
    assert n[0] == N_PARTS - 1 and ref[0] == pytest.approx([mean_x, 0, 1])
    rel = x[0, :3 * N_PARTS].reshape(N_PARTS, 3)
    assert rel[3].tolist() == [0, 0, 0] and rel[0, 0] == pytest.approx(-mean_x)
    assert x[0, 3 * N_PARTS:4 * N_PARTS].tolist() == have.astype(float).tolist()
    assert x[0, 4 * N_PARTS + 3] == 0 and x[0, 4 * N_PARTS:5 * N_PARTS].sum() == pytest.approx(1)
    assert x[0, -1] == 1.0                   # the mean's height


def test_lagged_features_are_the_change_since_lag_frames_back():
    rng = np.random.default_rng(1)
    world = rng.normal(size=(6, N_PARTS, 3))
    conf = rng.uniform(300, 900, size=(6, N_PARTS))
    x0, _, _ = features(world, conf)
    x2, _, _ = features(world, conf, lag=2)
    f = x0.shape[1]
    assert x2.shape == (6, 2 * f) and (x2[:, :f] == x0).all()
    assert (x2[:2, f:] == x0[:2] - x0[0]).all() and (x2[5, f:] == x0[5] - x0[3]).all()


def test_features_reject_other_shapes():
    with pytest.raises(ValueError, match="not"):
        features(np.zeros((4, N_PARTS - 1, 3)), np.zeros((4, N_PARTS - 1)))


#: One body's joints about its centre (world m), the same in every test clip.
_BODY = np.random.default_rng(99).normal(scale=0.3, size=(N_PARTS, 3))


def _items(rng, clips, offset):
    """Clips of one body turning about the vertical and walking about, whose key points are
    the joints moved by a fixed per-joint ``offset`` (world m) plus noise: a bias a model can
    learn to undo."""
    cam = _camera()
    items = []
    for c in range(clips):
        T = 40
        yaw = rng.uniform(0, 2 * np.pi, size=T)
        rot = np.zeros((T, 3, 3))
        rot[:, 0, 0] = rot[:, 1, 1] = np.cos(yaw)
        rot[:, 0, 1], rot[:, 1, 0] = -np.sin(yaw), np.sin(yaw)
        rot[:, 2, 2] = 1
        centre = np.array([rng.uniform(-1, 1), rng.uniform(2, 4), 0])
        truth_w = centre + np.einsum("tij,pj->tpi", rot, _BODY) + rng.normal(
            scale=0.03, size=(T, N_PARTS, 3))
        truth_w[..., 2] += 1.0
        world = truth_w + offset[None] + rng.normal(scale=0.01, size=truth_w.shape)
        conf = rng.uniform(500, 5000, size=(T, N_PARTS))
        kp = cam.world_to_camera(world.reshape(-1, 3)).reshape(world.shape)
        joints = cam.world_to_camera(truth_w.reshape(-1, 3)).reshape(world.shape)
        vis = np.ones((T, N_PARTS), bool)
        clip = ClipTruth(joints, vis, np.ones(T, bool), None, cam.intrinsics, T)
        items.append((clip, ClipPose(kp, conf, world, np.full(T, 500), 0, 30.0,
                                     name=f"c{c}", camera=cam)))
    return items


def test_the_model_learns_to_undo_a_bias_of_the_key_points():
    rng = np.random.default_rng(0)
    offset = rng.normal(scale=0.15, size=(N_PARTS, 3))
    train = _items(rng, 30, offset)
    test = _items(rng, 6, offset)
    jm = train_joints(train, hidden=(32,), seed=0, mirror=False)   # a bias of one side
    with_joints(test, jm)
    raw = joints_eval(test, "kp")["mean_error_m"]
    got = joints_eval(test, "joints")
    assert raw > 0.15 and got["mean_error_m"] < 0.5 * raw
    assert got["coverage"] == 1.0


def _mirror_world(world):
    return world[:, SWAP] * (-1.0, 1.0, 1.0)


def test_mirror_rows_are_the_features_of_the_mirror_image():
    rng = np.random.default_rng(5)
    world = rng.normal(size=(6, N_PARTS, 3))
    world[2, 7] = np.nan                       # l_hand missing in one frame
    conf = rng.uniform(300, 900, size=(6, N_PARTS))
    for lag in (0, 2):
        x, _, _ = features(world, conf, lag)
        xm, _, _ = features(_mirror_world(world), conf[:, SWAP], lag)
        assert np.allclose(mirror_rows(x)[0], xm, rtol=0, atol=1e-12)
        assert np.allclose(mirror_rows(mirror_rows(x)[0])[0], x, rtol=0, atol=1e-12)
    y = rng.normal(size=(6, 3 * N_PARTS))
    ym = mirror_rows(y=y)[1].reshape(6, N_PARTS, 3)
    assert (ym == _mirror_world(y.reshape(6, N_PARTS, 3))).all()
    assert ym[0, 7].tolist() == [-y[0, 3 * 8], y[0, 3 * 8 + 1], y[0, 3 * 8 + 2]]   # r_hand
    with pytest.raises(ValueError, match="not"):
        mirror_rows(np.zeros((2, 5 * N_PARTS)))
    with pytest.raises(ValueError, match="not"):
        mirror_rows(y=np.zeros((2, 3 * N_PARTS + 1)))


def test_a_mirror_model_gives_a_mirrored_frame_mirrored_joints(tmp_path):
    rng = np.random.default_rng(6)
    items = _items(rng, 3, np.zeros((N_PARTS, 3)))
    jm = train_joints(items, hidden=(16,), seed=0, max_iter=5, mirror=True)
    assert jm.mirror and jm.training["mirror"]
    pose = items[0][1]
    world, conf = pose.world.copy(), pose.conf
    world[:, 0, 0] += 0.4                     # not a symmetric frame
    a = jm.predict_world(world, conf)
    b = jm.predict_world(_mirror_world(world), conf[:, SWAP])
    assert np.allclose(b, _mirror_world(a), rtol=0, atol=1e-9)
    back = JointModel.load(jm.save(tmp_path / "m.npz"))
    assert back.mirror and (back.predict_world(world, conf) == a).all()
    back.mirror = False                       # the same perceptron without the mirror mean
    b = back.predict_world(_mirror_world(world), conf[:, SWAP])
    assert not np.allclose(b, _mirror_world(back.predict_world(world, conf)), atol=1e-3)


def test_a_mirror_model_learns_a_bias_both_sides_share():
    rng = np.random.default_rng(7)
    offset = rng.normal(scale=0.15, size=(N_PARTS, 3))
    offset = 0.5 * (offset + offset[SWAP] * (-1.0, 1.0, 1.0))      # its own mirror image
    train = _items(rng, 30, offset)
    test = _items(rng, 6, offset)
    with_joints(test, train_joints(train, hidden=(32,), seed=0, mirror=True))
    raw = joints_eval(test, "kp")["mean_error_m"]
    assert raw > 0.1 and joints_eval(test, "joints")["mean_error_m"] < 0.5 * raw


def test_frames_with_too_few_key_points_get_no_joints():
    rng = np.random.default_rng(2)
    items = _items(rng, 3, np.zeros((N_PARTS, 3)))
    jm = train_joints(items, hidden=(8,), seed=0, max_iter=5)
    world = items[0][1].world.copy()
    conf = items[0][1].conf.copy()
    world[1, MIN_POINTS - 1:] = np.nan        # frame 1: MIN_POINTS - 1 key points
    out = jm.predict_world(world, conf)
    assert np.isnan(out[1]).all() and np.isfinite(out[0]).all() and np.isfinite(out[2]).all()
    world = items[0][1].world.copy()
    world[1, MIN_POINTS:] = np.nan            # frame 1: MIN_POINTS key points: joints for all
    assert np.isfinite(jm.predict_world(world, conf)[1]).all()


def test_a_saved_model_loads_to_the_same_predictions(tmp_path):
    rng = np.random.default_rng(3)
    items = _items(rng, 4, np.zeros((N_PARTS, 3)))
    jm = train_joints(items, hidden=(16, 8), lag=2, seed=0, max_iter=5)
    p = jm.save(tmp_path / "j.npz")
    back = JointModel.load(p)
    pose = items[0][1]
    assert back.lag == 2 and back.training == jm.training
    got = back.predict_world(pose.world, pose.conf)
    assert (got == jm.predict_world(pose.world, pose.conf)).all()


def test_the_shipped_model_loads():
    jm = JointModel.load()              # since session 26 the mean of three perceptrons
    assert isinstance(jm, JointEnsemble)
    assert [m.mirror for m in jm.members] == [False, True, True]
    assert all(m.training["frames"] > 10000 and len(m.weights) >= 2 for m in jm.members)
    assert jm.members[2].training["epochs_fixed"] and jm.members[2].training["iterations"] == 30
    assert set(jm.training["motions"]) == set().union(*(m.training["motions"]
                                                         for m in jm.members))


def test_an_ensemble_averages_its_members_and_round_trips(tmp_path):
    rng = np.random.default_rng(8)
    items = _items(rng, 4, rng.normal(scale=0.1, size=(N_PARTS, 3)))
    a = train_joints(items, hidden=(8,), seed=0, max_iter=3)
    b = train_joints(items, hidden=(6, 4), seed=1, max_iter=3, mirror=True)
    a.training["motions"], b.training["motions"] = ["bvh:a.bvh"], ["bvh:b.bvh", "procedural"]
    ens = JointEnsemble([a, JointEnsemble([b, a])])          # nested: flattened
    assert len(ens.members) == 3
    assert ens.training["motions"] == ["bvh:a.bvh", "bvh:b.bvh", "procedural"]
    _, pose = items[0]
    want = (2 * a.predict_world(pose.world, pose.conf) + b.predict_world(pose.world, pose.conf)) / 3
    assert np.allclose(ens.predict_world(pose.world, pose.conf), want, rtol=0, atol=1e-12)
    back = JointModel.load(ens.save(tmp_path / "e.npz"))
    assert isinstance(back, JointEnsemble) and [m.mirror for m in back.members] == [
        False, True, False]
    assert back.training == ens.training
    cam = pose.camera
    assert (back.predict_camera(pose.world, pose.conf, cam)
            == ens.predict_camera(pose.world, pose.conf, cam)).all()
    with pytest.raises(ValueError, match="at least two"):
        JointEnsemble([a])


def test_bad_ensemble_files_are_refused_with_a_reason(tmp_path):
    rng = np.random.default_rng(9)
    items = _items(rng, 2, np.zeros((N_PARTS, 3)))
    a = train_joints(items, hidden=(4,), seed=0, max_iter=2)
    p = JointEnsemble([a, a]).save(tmp_path / "e.npz")
    with np.load(p) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(bytes(arrays["meta"]).decode())

    def variant(name, meta=meta, drop=None):
        out = {k: v for k, v in arrays.items() if k != drop}
        out["meta"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
        np.savez(tmp_path / name, **out)
        return tmp_path / name
    with pytest.raises(JointModelError, match="two or more members"):
        JointModel.load(variant("one.npz", dict(meta, members=meta["members"][:1])))
    with pytest.raises(JointModelError, match="another version"):
        JointModel.load(variant("v.npz", dict(meta, version=2)))
    with pytest.raises(JointModelError, match="not a pcnnpose-joint-mlp"):
        JointModel.load(variant("f.npz", dict(meta, members=[meta["members"][0], {"x": 1}])))
    with pytest.raises(JointModelError, match="missing"):
        JointModel.load(variant("w.npz", drop="m1_w0"))


def _corrupt(tmp_path, **change):
    rng = np.random.default_rng(4)
    jm = train_joints(_items(rng, 2, np.zeros((N_PARTS, 3))), hidden=(4,), seed=0, max_iter=2,
                      mirror=True)
    p = jm.save(tmp_path / "ok.npz")
    with np.load(p) as z:
        arrays = {k: z[k] for k in z.files}
    arrays.update(change)
    bad = tmp_path / "bad.npz"
    np.savez(bad, **arrays)
    return bad


def test_bad_model_files_are_refused_with_a_reason(tmp_path):
    with pytest.raises(JointModelError, match="cannot read"):
        JointModel.load(tmp_path / "none.npz")
    (tmp_path / "text.npz").write_text("hello")
    with pytest.raises(JointModelError, match=r"not an NPZ file \(not a zip archive\)"):
        JointModel.load(tmp_path / "text.npz")
    (tmp_path / "cut.npz").write_bytes(b"PK\x03\x04cut short")
    with pytest.raises(JointModelError, match="not an NPZ"):
        JointModel.load(tmp_path / "cut.npz")
    np.save(tmp_path / "one.npy", np.zeros(3))
    with pytest.raises(JointModelError, match=r"not an NPZ file \(not a zip archive\)"):
        JointModel.load(tmp_path / "one.npy")
    other = np.frombuffer(json.dumps({"format": "x"}).encode(), np.uint8)
    with pytest.raises(JointModelError, match="not a pcnnpose-joint-mlp"):
        JointModel.load(_corrupt(tmp_path, meta=other))
    with pytest.raises(JointModelError, match="inconsistent"):
        JointModel.load(_corrupt(tmp_path, b0=np.zeros(3, np.float32)))
    with pytest.raises(JointModelError, match="non-finite"):
        JointModel.load(_corrupt(tmp_path, w0=np.full((5 * N_PARTS + 1, 4), np.nan, np.float32)))
    with pytest.raises(JointModelError, match="missing"):
        JointModel.load(_drop(tmp_path, "w1"))
    meta = json.loads(bytes(np.load(_corrupt(tmp_path))["meta"]).decode())
    with pytest.raises(JointModelError, match="'mirror' is not"):
        JointModel.load(_corrupt(tmp_path, meta=np.frombuffer(
            json.dumps(dict(meta, mirror="yes")).encode(), np.uint8)))
    del meta["mirror"]                         # a file from before session 24: no mirror mean
    old = JointModel.load(_corrupt(tmp_path, meta=np.frombuffer(json.dumps(meta).encode(),
                                                                  np.uint8)))
    assert old.mirror is False


def _drop(tmp_path, key):
    p = _corrupt(tmp_path)
    with np.load(p) as z:
        arrays = {k: z[k] for k in z.files if k != key}
    np.savez(p, **arrays)
    return p


def test_the_motion_of_a_clip_is_its_bvh_file_whatever_the_cut():
    from sim.joints import motion_of
    assert motion_of({"source": "synthetic bvh:002_03.bvh@0.872s"}) == "bvh:002_03.bvh"
    assert motion_of({"source": "synthetic bvh:002_03.bvh@4.100s"}) == "bvh:002_03.bvh"
    assert motion_of({"source": "synthetic procedural:walk"}) == "procedural"
    assert motion_of({"source": "png:/some/folder"}) == "other" == motion_of({})


def test_mirror_training_judges_on_whole_held_out_clips_and_their_mirror_images():
    from sklearn.metrics import r2_score

    from sim.joints import training_rows
    rng = np.random.default_rng(3)
    items = _items(rng, 20, rng.normal(scale=0.15, size=(N_PARTS, 3)))
    lines = []
    jm = train_joints(items, hidden=(16,), seed=0, max_iter=8, mirror=True, log=lines.append)
    t = jm.training
    assert len(lines) == 8 and lines[-1].startswith("joint model epoch 8: held-out R^2")
    assert t["held_out"] == "clips" and t["held_out_frames"] == 2 * 40     # two whole clips
    assert len(t["held_out_r2"]) == t["iterations"] == 8
    # the clips judged on are these two (seed 0's draw) with their mirror images: the kept
    # perceptron scores the best epoch's R^2 on them
    held = [items[i] for i in np.random.default_rng(0).permutation(20)[:2]]
    x, y = training_rows(held)
    xm, ym = mirror_rows(x, y)
    x, y = np.concatenate([x, xm]), np.concatenate([y, ym])
    assert r2_score(y, jm._forward(x)) == pytest.approx(max(t["held_out_r2"]), abs=2e-4)


def test_held_out_early_stopping_keeps_the_best_epochs_weights():
    from sklearn.neural_network import MLPRegressor

    from sim.joints import _fit_held_out
    rng = np.random.default_rng(5)
    x = rng.normal(size=(300, 6))
    y = x @ rng.normal(size=(6, 2)) + rng.normal(scale=0.5, size=(300, 2))
    xv = rng.normal(size=(100, 6))
    yv = xv @ rng.normal(size=(6, 2))          # another map: training soon stops helping
    mlp = MLPRegressor(hidden_layer_sizes=(32,), learning_rate_init=0.05, random_state=0)
    out = _fit_held_out(mlp, x, y, xv, yv, max_iter=200, patience=4)
    scores = out["held_out_r2"]
    assert out["epochs"] == len(scores) < 200 and out["best_epoch"] <= len(scores) - 5
    assert scores[out["best_epoch"] - 1] == max(scores)
    assert all(s < max(scores) + 1e-4 for s in scores[out["best_epoch"]:])   # why it stopped
    assert mlp.score(xv, yv) == pytest.approx(max(scores), abs=1e-5)          # the best kept


def test_a_fixed_epoch_count_runs_every_epoch_and_keeps_the_last():
    from sklearn.neural_network import MLPRegressor

    from sim.joints import _fit_held_out
    rng = np.random.default_rng(5)
    x = rng.normal(size=(300, 6))
    y = x @ rng.normal(size=(6, 2)) + rng.normal(scale=0.5, size=(300, 2))
    xv = rng.normal(size=(100, 6))
    yv = xv @ rng.normal(size=(6, 2))          # another map: the held-out R^2 soon falls
    mlp = MLPRegressor(hidden_layer_sizes=(32,), learning_rate_init=0.05, random_state=0)
    out = _fit_held_out(mlp, x, y, xv, yv, max_iter=40, patience=4, fixed=True)
    scores = out["held_out_r2"]
    assert out["epochs"] == len(scores) == 40 and out["kept"] == "last epoch"
    assert max(scores) > scores[-1] + 1e-3             # early stopping would have kept another
    assert mlp.score(xv, yv) == pytest.approx(scores[-1], abs=1e-5)


def test_training_for_fixed_epochs_holds_out_whole_clips_without_mirror_images():
    from sklearn.metrics import r2_score

    from sim.joints import training_rows
    rng = np.random.default_rng(3)
    items = _items(rng, 20, rng.normal(scale=0.15, size=(N_PARTS, 3)))
    lines = []
    jm = train_joints(items, hidden=(16,), seed=0, epochs=6, log=lines.append)
    t = jm.training
    assert not jm.mirror and t["epochs_fixed"] and t["kept"] == "last epoch"
    assert len(lines) == t["iterations"] == len(t["held_out_r2"]) == 6
    assert t["held_out"] == "clips" and t["held_out_frames"] == 2 * 40     # no mirror twins
    held = [items[i] for i in np.random.default_rng(0).permutation(20)[:2]]
    x, y = training_rows(held)
    assert r2_score(y, jm._forward(x)) == pytest.approx(t["held_out_r2"][-1], abs=2e-4)
    with pytest.raises(ValueError, match="epochs must be >= 1"):
        train_joints(items, hidden=(4,), epochs=0)


def test_cross_fitted_joints_come_from_the_model_that_did_not_see_the_clip(monkeypatch):
    """``cross_fit``: two perceptrons, one per half of the clips (disjoint, covering them all),
    each giving the other half's joints, with mirror images and a fixed epoch count."""
    import sim.joints as sj
    trained = []

    class Fake:
        def __init__(self, k):
            self.k = k

        def predict_world(self, world, conf):
            return np.full(np.shape(world), float(self.k))

    def fake_train(items, **kw):
        trained.append(({pose.name for _, pose in items}, kw))
        return Fake(len(trained) - 1)

    monkeypatch.setattr(sj, "train_joints", fake_train)
    items = [(None, ClipPose(np.zeros((2, N_PARTS, 3)), np.ones((2, N_PARTS)),
                             np.zeros((2, N_PARTS, 3)), np.zeros(2), 0, 30.0, name=f"c{i}"))
             for i in range(7)]
    joints, half = sj.cross_fit(items, hidden=(8,), epochs=3, seed=5)
    (a, kw), (b, _) = trained
    assert a | b == {f"c{i}" for i in range(7)} and not a & b and len(a) == half.sum() == 3
    assert kw["mirror"] and kw["epochs"] == 3 and kw["hidden"] == (8,) and kw["seed"] == 6
    for (_, pose), j in zip(items, joints):
        k = int(j[0, 0, 0])
        assert pose.name not in trained[k][0]
    with pytest.raises(ValueError, match="two"):
        sj.cross_fit(items[:1])
