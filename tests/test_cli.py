"""The command line: exit codes, one-line errors, the JSON fields of DESIGN.md 7."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scenes import needs_mocap

from golden.params import DEFAULT
from golden.pcnn import FrameError
from sim.cli import main
from sim.host import Host

SMALL = ["--width", "24", "--height", "16"]


def test_sim_writes_the_json_fields(tmp_path, capsys):
    out = tmp_path / "s.json"
    img = tmp_path / "img"
    rc = main(["sim", "--frames", "2", *SMALL, "--json", str(out), "--images", str(img),
               "--in-gap", "0.2", "--out-stall", "0.3"])
    assert rc == 0
    j = json.loads(out.read_text())
    for key in ("frames", "mismatches", "mismatches_by_stage", "cycles_per_frame", "sweeps",
                "simulator", "sim_seconds", "sim_frames_per_s"):
        assert key in j
    assert j["frames"] == 2 and j["mismatches"] == 0 and j["simulator"] == "verilator"
    assert set(j["cycles_per_frame"]) == {"pcnn", "detect", "parts", "total"}
    assert j["stages"] == ["pcnn", "detect", "parts", "chip"]
    assert j["mismatches_by_stage"]["parts"] == 0 and j["mismatches_by_stage"]["chip"] == 0
    assert len(list(img.glob("*_top.png"))) == 2
    text = capsys.readouterr().out
    assert "RESULT: bit-exact" in text and "fall alarm:" in text
    # key points and posture per frame, from the hardware's key-point sums
    assert [f["frame"] for f in j["pose"]["frames"]] == [0, 1]
    assert all(set(f["keypoints_m"]) == {"head", "neck", "torso", "l_shoulder", "r_shoulder",
                                          "l_elbow", "r_elbow", "l_hand", "r_hand", "l_hip",
                                          "r_hip", "l_knee", "r_knee", "l_foot", "r_foot"}
               for f in j["pose"]["frames"])
    assert isinstance(j["pose"]["fall_alarm_frames"], list)


def test_sim_detection_stages(tmp_path):
    out = tmp_path / "s.json"
    assert main(["sim", "--frames", "2", *SMALL, "--stages", "pcnn,detect", "--json",
                 str(out)]) == 0
    j = json.loads(out.read_text())
    assert j["stages"] == ["pcnn", "detect"] and set(j["cycles_per_frame"]) == {
        "pcnn", "detect", "total"}


def _tiny_paper(tmp_path):
    import argparse

    from sim.render_cmd import render
    data = tmp_path / "paper"
    render(argparse.Namespace(out=str(data), preset="paper", clips=4, frames=3, mocap=None,
                              seed=0, lead_in=0))
    return data


@needs_mocap
def test_train_and_eval_parts(tmp_path, capsys):
    """Train a small tree on 3 training clips, evaluate it on the test clip with the forest
    baseline and the plots; the JSON fields of DESIGN.md 7."""
    data = _tiny_paper(tmp_path)
    model = tmp_path / "m.json"
    assert main(["train", "--data", str(data), "--out", str(model), "--layers", "2",
                 "--per-frame", "200"]) == 0
    m = json.loads(model.read_text())
    assert m["format"] == "pcnnpose-parts-tree" and len(m["parts"]) == 16
    out = tmp_path / "e.json"
    plots = tmp_path / "plots"
    assert main(["eval", "--task", "parts", "--data", str(data), "--model", str(model),
                 "--baseline", "--plots", str(plots), "--json", str(out)]) == 0
    j = json.loads(out.read_text())
    names = ["head", "neck", "torso", "l_shoulder", "r_shoulder", "l_elbow", "r_elbow",
             "l_hand", "r_hand", "l_hip", "r_hip", "l_knee", "r_knee", "l_foot", "r_foot"]
    assert list(j["per_part"]) == names
    assert len(j["confusion"]) == 15 and all(len(r) == 15 for r in j["confusion"])
    assert j["frames"] == 3 and 0 < j["mean"] < 1
    assert sum(map(sum, j["confusion"])) == j["pixels"]
    assert list(j["baseline"]["per_part"]) == names and j["baseline"]["memory"]["total_bytes"] > 0
    assert [r["layers"] for r in j["layer_sweep"]] == [1, 2]
    assert (plots / "fig7_layers.png").stat().st_size > 1000
    assert (plots / "fig8_parts.png").stat().st_size > 1000
    # the forest trains on the tree's own training pixels: its folders, 200 a frame, the same
    # clips left out
    assert j["training_pixels"] == {"data": [str(data)], "per_frame": 200, "seed": 0,
                                    "held_out_motions": m["training"]["held_out_motions"]}
    # a model whose training folders are not here: --data's training split, said so
    m["training"]["data"] = str(tmp_path / "gone")
    model.write_text(json.dumps(m))
    capsys.readouterr()
    assert main(["eval", "--task", "parts", "--data", str(data), "--model", str(model),
                 "--baseline", "--json", str(out)]) == 0
    assert "not here" in capsys.readouterr().out
    assert json.loads(out.read_text())["training_pixels"]["data"] == [str(data)]


@needs_mocap
def test_eval_joints_posture_all_and_train_posture(tmp_path, capsys):
    """The issue-6 tasks on a tiny paper-preset render: the JSON fields of DESIGN.md 7, and
    a posture tree trained with ``train --task posture`` used by ``eval --posture-model``."""
    data = _tiny_paper(tmp_path)
    out = tmp_path / "j.json"
    assert main(["eval", "--task", "joints", "--data", str(data), "--json", str(out)]) == 0
    j = json.loads(out.read_text())
    assert {"map_10cm", "mean_error_m", "per_joint"} <= set(j) and len(j["per_joint"]) == 15
    assert 0 <= j["map_10cm"] <= 1 and 0 < j["mean_error_m"] < 2 and j["frames"] == 3
    assert j["joint_model"] == "shipped" and len(j["key_points"]["per_joint"]) == 15
    assert j["key_points"]["mean_error_m"] != j["mean_error_m"]
    # the key-point method alone, on the true part labels, is far closer
    assert main(["eval", "--task", "joints", "--data", str(data), "--labels", "truth",
                 "--json", str(tmp_path / "t.json")]) == 0
    t = json.loads((tmp_path / "t.json").read_text())["key_points"]
    assert t["mean_error_m"] < min(0.1, j["key_points"]["mean_error_m"])
    # a joint model trained here (on the tiny render's training clips) is the one scored
    jm = tmp_path / "j.npz"
    assert main(["train", "--task", "joints", "--data", str(data), "--out", str(jm),
                 "--hidden", "8"]) == 0
    assert main(["eval", "--task", "joints", "--data", str(data), "--joint-model", str(jm),
                 "--json", str(tmp_path / "m.json")]) == 0
    m = json.loads((tmp_path / "m.json").read_text())
    assert m["joint_model"] == str(jm) and m["key_points"] == j["key_points"]
    assert m["mean_error_m"] != j["mean_error_m"]
    # two models combined: the mean of their joints (the same model twice: its own)
    ens = tmp_path / "e.npz"
    assert main(["train", "--task", "joints", "--combine", str(jm), str(jm), "--out",
                 str(ens)]) == 0
    assert main(["eval", "--task", "joints", "--data", str(data), "--joint-model", str(ens),
                 "--json", str(tmp_path / "e.json")]) == 0
    e = json.loads((tmp_path / "e.json").read_text())
    assert (e["map_10cm"], e["mean_error_m"]) == (m["map_10cm"], m["mean_error_m"])
    # the test clip's mocap motion is kept out of the joint model's training, and scored apart
    from sim.dataset import clip_header
    from sim.evaluate import clip_paths
    from sim.joints import JointModel, motion_of
    tests = {motion_of(clip_header(p)[0]) for p in clip_paths(data, "test").paths}
    tr = JointModel.load(jm).training
    assert set(tr["held_out_motions"]) == {t for t in tests if t.startswith("bvh:")}
    assert not set(tr["motions"]) & set(tr["held_out_motions"])
    assert sum(g["clips"] for n, g in m["by_motion"].items() if n != "unseen_motions") == 1
    assert m["by_motion"]["unseen_motions"]["map_10cm"] == m["map_10cm"]
    assert "mocap_seen" not in m["by_motion"] and m["by_motion_of"] == str(jm)
    # --motions-of: the groups follow the motions another model file records, not the scored
    # model's (here a copy of jm that claims the test clip's motion)
    other, bare = JointModel.load(jm), JointModel.load(jm)
    other.training = {**other.training, "motions": sorted(tests)}
    other.save(tmp_path / "o.npz")
    assert main(["eval", "--task", "joints", "--data", str(data), "--joint-model", str(jm),
                 "--motions-of", str(tmp_path / "o.npz"), "--json", str(tmp_path / "o.json")]) == 0
    o = json.loads((tmp_path / "o.json").read_text())
    assert o["by_motion_of"] == [str(tmp_path / "o.npz")] and o["map_10cm"] == m["map_10cm"]
    assert o["by_motion"]["mocap_seen"] == m["by_motion"]["mocap_unseen"]
    assert set(o["by_motion"]) == {"mocap_seen"}
    bare.training = {k: v for k, v in bare.training.items() if k != "motions"}
    bare.save(tmp_path / "b.npz")
    capsys.readouterr()
    assert main(["eval", "--task", "joints", "--data", str(data), "--motions-of",
                 str(tmp_path / "o.npz"), str(tmp_path / "b.npz")]) == 2
    assert "does not record the motions" in capsys.readouterr().err
    pm = tmp_path / "p.npz"
    assert main(["train", "--task", "posture", "--data", str(data), "--out", str(pm),
                 "--trees", "5", "--min-leaf", "2"]) == 0
    from sim.posture import PostureModel
    assert PostureModel.load(pm).trees == 5
    assert main(["eval", "--task", "posture", "--data", str(data), "--posture-model", str(pm),
                 "--json", str(out)]) == 0
    j = json.loads(out.read_text())
    assert {"accuracy", "confusion", "fall"} <= set(j) and 0 <= j["accuracy"] <= 1
    assert {"recall", "false_alarms_per_hour"} <= set(j["fall"])
    assert sum(map(sum, j["confusion"])) == j["frames"] == 3
    # --joints: the posture model learns from cross-fitted joints too, and reads them
    pj = tmp_path / "pj.npz"
    assert main(["train", "--task", "posture", "--data", str(data), "--out", str(pj),
                 "--trees", "3", "--min-leaf", "2", "--joints", "--hidden", "8",
                 "--epochs", "2"]) == 0
    pjm = PostureModel.load(pj)
    assert pjm.reads_joints and not PostureModel.load(pm).reads_joints
    assert pjm.training["joints"]["cross_fit"] == 2 and pjm.training["joints"]["epochs"] == 2
    assert main(["eval", "--task", "posture", "--data", str(data), "--posture-model", str(pj),
                 "--joint-model", str(jm), "--json", str(tmp_path / "pj.json")]) == 0
    q = json.loads((tmp_path / "pj.json").read_text())
    assert q["joint_model"] == str(jm) and q["frames"] == 3
    # --boosting: boosted trees, written and read as such
    pb = tmp_path / "pb.npz"
    assert main(["train", "--task", "posture", "--data", str(data), "--out", str(pb),
                 "--boosting", "--iterations", "3", "--min-leaf", "1", "--delay", "2",
                 "--joints", "--mask", "--hidden", "8", "--epochs", "2"]) == 0
    pbm = PostureModel.load(pb)
    assert pbm.kind == "boosting" and pbm.training["iterations"] == 3 and pbm.delay == 2
    assert pbm.reads_mask and pbm.reads_joints
    assert main(["eval", "--task", "posture", "--data", str(data), "--posture-model", str(pb),
                 "--json", str(tmp_path / "pb.json")]) == 0
    assert json.loads((tmp_path / "pb.json").read_text())["frames"] == 3
    assert main(["eval", "--task", "all", "--data", str(data), "--json", str(out)]) == 0
    j = json.loads(out.read_text())
    assert set(j) == {"detection", "parts", "joints", "posture"}
    assert "per_part" in j["parts"] and "pixel" in j["detection"]


@needs_mocap
def test_train_takes_the_training_clips_of_several_folders(tmp_path, capsys):
    """``train --data A B``: the training splits of both folders, each clip once."""
    import shutil
    data = _tiny_paper(tmp_path)
    clips = sorted(data.glob("*.npz"))
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir()
    b.mkdir()
    for k, c in enumerate(clips):
        shutil.copy(c, (a if k % 2 else b) / c.name)
    one, two = tmp_path / "one.npz", tmp_path / "two.npz"
    assert main(["train", "--task", "posture", "--data", str(data), "--out", str(one),
                 "--min-leaf", "5", "--json", str(tmp_path / "o.json")]) == 0
    assert main(["train", "--task", "posture", "--data", str(a), str(b), "--out", str(two),
                 "--min-leaf", "5", "--json", str(tmp_path / "t.json")]) == 0
    t1 = json.loads((tmp_path / "o.json").read_text())["training"]
    t2 = json.loads((tmp_path / "t.json").read_text())["training"]
    assert t2["data"] == [str(a), str(b)] and t1["clips"] == t2["clips"] == 3
    assert t1["frames"] == t2["frames"] and t2["min_leaf"] == 5
    assert main(["train", "--data", str(a), str(b), "--out", str(tmp_path / "m.json"),
                 "--layers", "1", "--per-frame", "50"]) == 0
    assert json.loads((tmp_path / "m.json").read_text())["training"]["data"] == [str(a), str(b)]


def _as_test_clip(src, dst):
    """A copy of clip ``src`` at ``dst`` whose meta puts it in the test split."""
    import numpy as np
    with np.load(src, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(str(arrays["meta"]))
    meta["split"] = "test"
    arrays["meta"] = np.array(json.dumps(meta))
    np.savez_compressed(dst, **arrays)


@needs_mocap
def test_train_leaves_out_the_test_splits_motions(tmp_path, capsys):
    """Every trainer leaves out the training clips that perform a mocap motion of a test split
    of its --data folders, records which, and --all-motions keeps them; the forest baseline
    leaves out the same clips as the tree it is compared with."""
    from sim.dataset import clip_header
    from sim.evaluate import clip_paths
    from sim.joints import motion_of
    data = _tiny_paper(tmp_path)
    train = {p: motion_of(clip_header(p)[0]) for p in clip_paths(data, "train").paths}
    mocap = sorted(p for p, m in train.items() if m.startswith("bvh:"))
    assert mocap, "the tiny render has no mocap training clip"
    # a second folder: its test split performs the first mocap training clip's motion, its
    # training split is a copy of another training clip
    import shutil
    other = tmp_path / "other"
    other.mkdir()
    _as_test_clip(mocap[0], other / "clip_moved.npz")
    shutil.copy(mocap[-1], other / "clip_copy.npz")
    train[other / "clip_copy.npz"] = train[mocap[-1]]
    held = sorted({train[mocap[0]]} | {motion_of(clip_header(p)[0])
                                       for p in clip_paths(data, "test").paths} - {"procedural"})
    left = len(train) - sum(m in held for m in train.values())
    assert left < len(train)
    runs = {"posture": ["--trees", "3"], "joints": ["--hidden", "8"], "parts": ["--layers", "1",
                                                                  "--per-frame", "50"]}
    for task, extra in runs.items():
        for keep in (False, True):
            out = tmp_path / f"{task}{keep}-train.json"
            model = tmp_path / (f"{task}{keep}.json" if task == "parts" else f"{task}{keep}.npz")
            assert main(["train", "--task", task, "--data", str(data), str(other), "--out",
                         str(model), "--json", str(out), *extra,
                         *(["--all-motions"] if keep else [])]) == 0, task
            tr = json.loads(out.read_text())["training"]
            assert tr["held_out_motions"] == ([] if keep else held), task
            if task == "posture":
                assert tr["clips"] == (len(train) if keep else left)
            if task == "joints":
                assert (train[mocap[0]] in tr["motions"]) == keep
            if task == "parts":
                assert tr["frames"] == 3 * (len(train) if keep else left)
    assert "are left out" in capsys.readouterr().out
    # the baseline's pixels: the tree's folders without the clips the tree left out
    ev = tmp_path / "ev.json"
    assert main(["eval", "--task", "parts", "--data", str(data), "--model",
                 str(tmp_path / "partsFalse.json"), "--baseline", "--json", str(ev)]) == 0
    ev = json.loads(ev.read_text())
    assert ev["training_pixels"]["held_out_motions"] == held
    parts = json.loads((tmp_path / "partsFalse.json").read_text())["training"]
    assert ev["baseline"]["training_pixels"] == parts["pixels"]
    assert "without the clips of" in capsys.readouterr().out
    # nothing left to train on: a clear error
    lone = tmp_path / "lone"
    lone.mkdir()
    shutil.copy(mocap[0], lone / "clip_train.npz")
    _as_test_clip(mocap[0], lone / "clip_test.npz")
    assert main(["train", "--task", "posture", "--data", str(lone), "--out",
                 str(tmp_path / "x.npz")]) == 2
    assert "no training clip left" in capsys.readouterr().err


def test_sim_pcnn_stage_alone(tmp_path):
    out = tmp_path / "s.json"
    assert main(["sim", "--frames", "1", *SMALL, "--stages", "pcnn", "--json", str(out)]) == 0
    j = json.loads(out.read_text())
    assert j["stages"] == ["pcnn"] and set(j["cycles_per_frame"]) == {"pcnn", "total"}


def test_eval_detection_writes_the_json_fields(tmp_path, capsys):
    import argparse

    from sim.render_cmd import render
    data = tmp_path / "clips"
    render(argparse.Namespace(out=str(data), preset="demo", clips=1, frames=6, mocap=None,
                              seed=0, lead_in=None))
    out = tmp_path / "e.json"
    assert main(["eval", "--task", "detection", "--data", str(data), "--split", "all",
                 "--json", str(out)]) == 0
    j = json.loads(out.read_text())
    assert set(j["pixel"]) == {"precision", "recall", "f1"}
    assert set(j["frame"]) == {"precision", "recall"}
    assert j["frames"] == 5 and j["warmup_frames"] == 1
    assert "moved_furniture" in j["conditions"]
    assert 0.5 < j["pixel"]["recall"] <= 1 and 0.5 < j["pixel"]["precision"] <= 1
    # a switch changes the result: with no segment able to seed (none is 100 m^2), nothing is
    # found, and nothing is carried
    assert main(["eval", "--task", "detection", "--data", str(data), "--split", "all",
                 "--set", "min_area_cm2=1000000", "--json", str(out)]) == 0
    assert json.loads(out.read_text())["pixel"]["recall"] == 0


@pytest.mark.parametrize("argv, message", [
    (["eval", "--task", "detection", "--data", "/nonexistent"], "neither a clip file"),
    (["eval", "--task", "detection", "--data", ".", "--set", "nope=1"], "--set"),
    (["eval", "--task", "detection", "--data", ".", "--set", "carry=maybe"], "true or false"),
    (["eval", "--task", "detection", "--data", ".", "--set", "thr=x"], "integer"),
    (["eval", "--task", "detection", "--data", ".", "--set", "tall=5"], "tall_mm"),
    (["eval", "--task", "parts", "--data", ".", "--model", "/nonexistent.json"],
     "no such model"),
    (["train", "--data", "/nonexistent", "--out", "/tmp/m.json"], "neither a clip file"),
    (["train", "--data", ".", "--out", "/tmp/m.json", "--layers", "7"], "--layers"),
    (["train", "--task", "posture", "--data", ".", "--out", "/tmp/p.npz", "--max-depth", "-1"],
     "--max-depth"),
    (["train", "--task", "posture", "--data", ".", "--out", "/tmp/p.npz", "--trees", "0"],
     "--trees"),
    (["train", "--task", "posture", "--data", ".", "--out", "/tmp/p.json"], "NPZ file"),
    (["sim", "--model", "/nonexistent.json"], "no such model"),
    (["eval", "--task", "posture", "--data", ".", "--posture-model", "/nonexistent.json"],
     "cannot read"),
    (["eval", "--task", "joints", "--data", ".", "--model", "/nonexistent.json"],
     "no such model"),
    (["eval", "--task", "joints", "--data", ".", "--joint-model", "/nonexistent.npz"],
     "cannot read"),
    (["eval", "--task", "parts", "--data", ".", "--motions-of", "a.npz"], "--task joints"),
    (["eval", "--task", "joints", "--data", ".", "--motions-of", "/nonexistent.npz"],
     "--motions-of: joint model /nonexistent.npz: cannot read"),
    (["train", "--task", "joints", "--data", ".", "--out", "/tmp/j.npz", "--hidden", "a"],
     "--hidden"),
    (["train", "--task", "joints", "--data", ".", "--out", "/tmp/j.npz", "--lag", "-1"],
     "--lag"),
    (["train", "--task", "joints", "--data", ".", "--out", "/tmp/j.npz", "--epochs", "0"],
     "--epochs"),
    (["train", "--task", "joints", "--data", ".", "--out", "/tmp/j.npz", "--joints"],
     "--task posture"),
    (["train", "--task", "posture", "--data", ".", "--out", "/tmp/p.npz", "--joints",
      "--epochs", "0"], "--epochs"),
    (["train", "--task", "posture", "--data", ".", "--out", "/tmp/p.npz", "--epochs", "5"],
     "give them with --joints"),
    (["train", "--task", "joints", "--out", "/tmp/j.npz"], "needs --data"),
    # an option the chosen training does not read is refused, not silently dropped
    (["train", "--task", "posture", "--data", ".", "--out", "/tmp/p.npz", "--mirror"],
     "--mirror/--no-mirror is for train --task joints; --task posture would ignore it"),
    (["train", "--task", "posture", "--data", ".", "--out", "/tmp/p.npz", "--joints",
      "--lag", "2"], "--task posture --joints would ignore it"),
    (["train", "--task", "posture", "--data", ".", "--out", "/tmp/p.npz", "--alpha", "0.1"],
     "--alpha is for train --task joints"),
    (["train", "--data", ".", "--out", "/tmp/m.json", "--trees", "3"],
     "--trees is for train --task posture; --task parts would ignore it"),
    (["train", "--data", ".", "--out", "/tmp/m.json", "--model", "m.json"],
     "--model is for train --task posture or --task joints"),
    (["train", "--task", "joints", "--data", ".", "--out", "/tmp/j.npz", "--per-frame", "30"],
     "--per-frame is for train --task parts"),
    (["train", "--task", "joints", "--out", "/tmp/j.npz", "--combine", "a.npz", "b.npz",
      "--hidden", "8"], "--task joints --combine would ignore it"),
    (["train", "--task", "posture", "--data", ".", "--out", "/tmp/p.npz", "--iterations", "5"],
     "give them with --boosting"),
    (["train", "--task", "posture", "--data", ".", "--out", "/tmp/p.npz", "--boosting",
      "--trees", "5"], "--trees is the forest's"),
    (["train", "--task", "posture", "--data", ".", "--out", "/tmp/p.npz", "--boosting",
      "--rate", "0"], "--rate > 0"),
    (["train", "--data", ".", "--out", "/tmp/m.json", "--boosting"], "--task posture"),
    (["train", "--task", "posture", "--data", ".", "--out", "/tmp/p.npz", "--joints",
      "--mask"], "--mask gives boosted posture trees"),
    (["train", "--task", "posture", "--data", ".", "--out", "/tmp/p.npz", "--boosting",
      "--mask"], "give it with --task posture --joints --boosting"),
    (["train", "--task", "joints", "--data", ".", "--out", "/tmp/j.npz", "--mask"],
     "--mask gives"),
    (["train", "--task", "joints", "--data", ".", "--out", "/tmp/j.npz", "--delay", "4"],
     "--delay is for train --task posture"),
    (["train", "--task", "posture", "--data", ".", "--out", "/tmp/p.npz", "--delay", "-1"],
     "--delay must be 0 to 30 frames"),
    (["train", "--task", "posture", "--data", ".", "--out", "/tmp/p.npz", "--delay", "31"],
     "--delay must be 0 to 30 frames"),
    (["train", "--task", "joints", "--out", "/tmp/j.npz", "--combine", "a.npz"],
     "two or more"),
    (["train", "--task", "joints", "--data", ".", "--out", "/tmp/j.npz", "--combine", "a.npz",
      "b.npz"], "leave out --data"),
    (["train", "--task", "posture", "--out", "/tmp/j.npz", "--combine", "a.npz", "b.npz"],
     "--task joints"),
    (["train", "--task", "joints", "--out", "/tmp/j.npz", "--combine", "/nonexistent.npz",
      "/nonexistent.npz"], "cannot read"),
])
def test_eval_bad_usage(argv, message, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    # the command's name once, as the prefix (not "pcnnpose train: eval: ...")
    assert err.startswith(f"pcnnpose {argv[0]}: ") and err.count(": eval:") == 0


@pytest.mark.parametrize("kind", ["fst", "vcd"])
def test_sim_waves(tmp_path, kind):
    waves = tmp_path / f"w.{kind}"
    assert main(["sim", "--frames", "1", *SMALL, "--waves", str(waves)]) == 0
    assert waves.stat().st_size > 1000


def _vcd_times(path):
    return [int(line[1:]) for line in path.read_text().splitlines() if line.startswith("#")]


def test_sim_waves_of_one_frame(tmp_path):
    """--waves-frame K: the waveform spans frame K only (from its first pixel in to its
    summary out), later than and shorter than the whole run's."""
    whole, one = tmp_path / "all.vcd", tmp_path / "f2.vcd"
    assert main(["sim", "--frames", "3", *SMALL, "--waves", str(whole)]) == 0
    assert main(["sim", "--frames", "3", *SMALL, "--waves", str(one), "--waves-frame", "2"]) == 0
    t_all, t_one = _vcd_times(whole), _vcd_times(one)
    assert t_all[0] <= 2 and t_one[0] > 2 * 24 * 16
    assert t_one[-1] <= t_all[-1] and len(t_one) < 0.8 * len(t_all)


@pytest.mark.parametrize("argv, message", [
    (["sim", "--clip", "/nonexistent/clip.npz"], "no such clip"),
    (["sim", "--waves-frame", "1"], "needs --waves"),
    (["sim", "--frames", "2", "--waves", "/tmp/w.vcd", "--waves-frame", "2"], "one of the 2"),
    (["sim", "--stages", "pcnn,detection"], "not built yet"),
    (["sim", "--frames", "0"], "--frames"),
    (["sim", "--simulator", "amaranth", "--waves", "/tmp/w.fst"], "writes VCD"),
    (["sim", "--out-stall", "1.5"], "probabilities"),
    (["synth", "--top", "nope"], "unknown top"),
    (["bitstream", "--out", "/tmp/x", "--board", "arty"], "unknown board"),
    (["bitstream", "--out", "/tmp/x", "--baud", "115200"], "--baud must divide"),
    (["bench", "--train-data", "/nonexistent"], "no such folder"),
    (["synth", "--device", "XC7A35T"], "unknown device"),
    (["synth", "--seed", "-1"], "--seed must be >= 0"),
    (["synth", "--router", "router3"], "unknown router"),
    (["synth", "--seeds", "1,2,1"], "lists a seed twice"),
    (["synth", "--seeds", "1,x"], "--seeds takes seeds >= 0"),
    (["synth", "--seeds", "4-2"], "empty range"),
    (["synth", "--seeds", "1,2", "--seed", "3"], "not both"),
    (["synth", "--seeds", "1,2", "--jobs", "0"], "--jobs must be >= 1"),
    (["synth", "--freq", "0"], "--freq must be > 0"),
    (["synth", "--timeout", "0"], "--timeout must be > 0"),
    (["synth", "--min-estimate", "-5"], "--min-estimate must be > 0"),
    (["synth", "--timing-weight", "-1"], "--timing-weight must be >= 0"),
    (["sim", "--json", "/proc/pcnnpose-sim.json"], "cannot write"),   # before the simulation
    (["bench", "--json", "/tmp"], "is a folder"),
    (["verilog", "--out", "/tmp", "--top", "nope"], "unknown top"),
])
def test_bad_usage_is_one_line_and_exit_2(argv, message, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1


@pytest.mark.parametrize("argv", [
    ["sim", "--width", "7", "--height", "5"],
    ["verilog", "--top", "top", "--width", "42", "--height", "8", "--lanes", "4", "--out", "OUT"],
    ["soak", "--width", "20", "--height", "8", "--lanes", "4", "--frames", "3"],
])
def test_a_width_the_engine_cannot_take_is_refused_before_any_build(argv, tmp_path):
    """A width the PCNN engine's lanes cannot take: one line on stderr, exit 2, and nothing
    rendered, elaborated or built first (no output, no Amaranth warnings in a fresh
    interpreter run with warnings as errors)."""
    env = dict(os.environ, PYTHONWARNINGS="error")
    out = tmp_path / "out"
    argv = [str(out) if a == "OUT" else a for a in argv]
    r = subprocess.run([sys.executable, "-m", "sim.cli", *argv], capture_output=True,
                       text=True, env=env, cwd=Path(__file__).parent.parent, timeout=120)
    assert r.returncode == 2, r.stderr
    assert r.stdout == ""
    assert len(r.stderr.strip().splitlines()) == 1 and "the engine needs a frame width" in r.stderr
    assert not out.exists()


def test_the_neuron_top_takes_any_width(tmp_path):
    """The neuron top holds no PCNN engine, so the engine's width limit does not apply."""
    assert main(["verilog", "--out", str(tmp_path), "--top", "neuron", "--width", "7",
                 "--height", "5"]) == 0
    assert "module neuron(" in (tmp_path / "neuron.v").read_text()


def test_clip_of_the_wrong_size(tmp_path, capsys):
    folder = tmp_path / "pngs"
    folder.mkdir()
    for k in range(2):
        Image.fromarray(np.full((10, 20), 1500, dtype=np.uint16)).save(folder / f"{k}.png")
    assert main(["sim", "--clip", str(folder)]) == 2
    assert "configured for 176x144" in capsys.readouterr().err


def test_verilog(tmp_path):
    assert main(["verilog", "--out", str(tmp_path), "--top", "pcnn", "--width", "20",
                 "--height", "9"]) == 0
    assert "module pcnn(" in (tmp_path / "pcnn.v").read_text()


def test_host_rejects_bad_frames():
    host = Host("amaranth", DEFAULT.replace(width=16, height=6))
    with pytest.raises(FrameError, match="NaN"):
        host.run([np.full((6, 16), np.nan)])
    with pytest.raises(FrameError, match="shape"):
        host.run([np.zeros((16, 6), dtype=np.uint16)])


@needs_mocap
def test_eval_reads_each_clip_only_when_it_is_reached(tmp_path, monkeypatch):
    """``clip_paths`` picks the split from each file's meta without reading frames, and the pose
    evaluations keep a clip's ground truth, not its frames: a folder of thousands of clips must
    not have to fit in memory (1500 paper-preset clips are ~18 GB of frames)."""
    import sim.dataset
    from golden.tree import Model
    from sim.evaluate import ClipSet, clip_paths
    from sim.pose_eval import ClipTruth, clip_poses, joints_eval, posture_eval
    from sim.posture import PostureModel
    data = _tiny_paper(tmp_path)
    loads = []
    real = sim.dataset.load_clip
    monkeypatch.setattr(sim.dataset, "load_clip", lambda p: loads.append(p) or real(p))
    test = clip_paths(data, "test")
    assert isinstance(test, ClipSet) and len(test) == 1 and loads == []
    every = clip_paths(data, None)
    assert len(every) == 4 and loads == []
    items = clip_poses(every, Model.load())
    assert len(loads) == 4 and all(isinstance(t, ClipTruth) for t, _ in items)
    assert all(not hasattr(t, "depth") for t, _ in items)
    # the figures are those of the whole clips
    whole = [(real(p), pose) for p, (_, pose) in zip(every.paths, items)]
    assert joints_eval(items) == joints_eval(whole)
    pm = PostureModel.load()
    assert posture_eval(items, pm) == posture_eval(whole, pm)
    # a file without ground truth is still refused up front, with a clear message
    np.savez(data / "zz.npz", depth=np.zeros((1, 16, 24), np.uint16),
             meta=np.array(json.dumps({"split": "test"})))
    with pytest.raises(ValueError, match="no ground truth"):
        clip_paths(data, "test")


def test_a_hang_is_reported_as_one_and_exits_1(monkeypatch, capsys):
    """A simulator that runs out of cycles raises TimeoutError, itself an OSError: it must
    reach its own message and exit code, not the file-error one."""
    import sim.cli

    def hangs(args):
        raise TimeoutError("only 1 of 2 frames came out in 5000 cycles")

    monkeypatch.setattr(sim.cli, "cmd_soak", hangs)
    assert main(["soak"]) == 1
    err = capsys.readouterr().err
    assert "hardware did not finish: only 1 of 2 frames" in err


def test_a_file_error_names_the_file(capsys):
    assert main(["verilog", "--out", "/proc/pcnnpose-no-such/dir", "--top", "pcnn"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("pcnnpose verilog: /proc/pcnnpose-no-such") and "Errno" not in err
    assert "No such file or directory" in err and len(err.splitlines()) == 1
