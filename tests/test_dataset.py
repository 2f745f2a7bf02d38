"""Clip files, readers, presets and the render / view commands."""

import argparse
import json

import numpy as np
import pytest
from PIL import Image

from sim.camera import SR4000
from sim.dataset import (
    PAPER_LEAD_IN,
    ClipError,
    build_specs,
    default_mocap_dir,
    load_clip,
    paper_specs,
    write_clip,
)
from sim.motion import POSTURES
from sim.render_cmd import add_render_arguments, add_view_arguments, render, view
from sim.scene import ClipSpec


@pytest.fixture(scope="module")
def clip_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("clip") / "c.npz"
    write_clip(path, ClipSpec(motion="walk", frames=3, seed=3, clutter=3, moved_furniture=True),
               None)
    return path


def test_clip_file_holds_every_field(clip_path):
    with np.load(clip_path, allow_pickle=False) as z:
        files = set(z.files)
        dtypes = {k: z[k].dtype for k in files}
    assert {"depth", "amplitude", "parts", "person", "joints", "posture", "meta"} <= files
    assert dtypes["depth"] == np.uint16 and dtypes["amplitude"] == np.uint16
    assert dtypes["parts"] == np.uint8 and dtypes["person"] == np.bool_
    assert dtypes["joints"] == np.float32
    c = load_clip(clip_path)
    assert c.depth.shape == (3, 144, 176) and c.joints.shape == (3, 15, 3)
    assert c.intrinsics == SR4000 and c.fps == 30.0
    assert np.array_equal(c.person, c.parts > 0)
    assert set(c.posture) <= set(POSTURES)
    m = c.meta
    for key in ("intrinsics", "fps", "source", "subject", "scene_seed", "split", "conditions",
                "posture_names", "joint_names"):
        assert key in m, key
    assert m["conditions"]["moved_furniture"] is True and m["split"] == "train"
    assert m["posture_names"] == list(POSTURES)


def test_joints_are_in_camera_coordinates(clip_path):
    c = load_clip(clip_path)
    uv = c.intrinsics.project(c.joints[0])
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < 176) & (uv[:, 1] >= 0) & (uv[:, 1] < 144)
    assert inside.sum() >= 10
    # Joints sit inside the body: behind the visible surface at their pixel, within 0.3 m.
    u, v = np.round(uv[inside]).astype(int).T
    z = c.depth[0][v, u] / 1000.0
    seen = (z > 0) & c.person[0][v, u]
    assert seen.sum() >= 5
    assert (c.joints[0][inside][seen, 2] - z[seen] > -0.05).all()
    assert (c.joints[0][inside][seen, 2] - z[seen] < 0.3).all()


def test_png_folder_reader(tmp_path):
    frames = np.random.default_rng(0).integers(0, 5000, (3, 144, 176)).astype(np.uint16)
    for i, f in enumerate(frames):
        Image.fromarray(f).save(tmp_path / f"{i:04d}.png")
    c = load_clip(tmp_path)
    assert np.array_equal(c.depth, frames) and c.intrinsics == SR4000 and c.parts is None


@pytest.mark.parametrize("make, match", [
    (lambda p: p / "missing.npz", "no such"),
    (lambda p: (p / "junk.npz").write_bytes(b"not a zip") and p / "junk.npz",
     "not a readable .npz clip \\(not a zip archive\\)"),
    (lambda p: (np.save(p / "one.npy", np.zeros(3)), p / "one.npy")[1],
     "not a readable .npz clip \\(not a zip archive\\)"),
    (lambda p: (np.savez(p / "x.npz", foo=np.zeros(3)), p / "x.npz")[1], "missing depth"),
    (lambda p: (np.savez(p / "y.npz", depth=np.zeros((2, 4, 4)), meta=np.array("{}")),
                p / "y.npz")[1], "uint16"),
    (lambda p: p, "no .png"),
    (lambda p: (Image.fromarray(np.zeros((4, 4), np.uint8)).save(p / "a.png"), p)[1], "16-bit"),
    (lambda p: ((p / "a.png").write_bytes(b"garbage"), p)[1], "unreadable PNG"),
])
def test_bad_clip_inputs_give_one_line_errors(tmp_path, make, match):
    with pytest.raises(ClipError, match=match) as e:
        load_clip(make(tmp_path))
    assert isinstance(e.value, ValueError) and "\n" not in str(e.value)


def namespace(add, argv):
    p = argparse.ArgumentParser()
    add(p)
    return p.parse_args(argv)


def test_render_demo_and_view(tmp_path, capsys):
    out = tmp_path / "demo"
    args = namespace(add_render_arguments, ["--out", str(out), "--clips", "2", "--frames", "2",
                                            "--mocap", str(tmp_path / "none")])
    assert render(args) == 0
    assert "procedural motion only" in capsys.readouterr().err
    index = json.loads((out / "index.json").read_text())
    assert [c["file"] for c in index["clips"]] == ["clip_000.npz", "clip_001.npz"]
    assert (out / "clip_000.png").stat().st_size > 0
    # The first demo clip is a person walking in a cluttered room.
    c0 = load_clip(out / "clip_000.npz")
    assert c0.meta["conditions"]["motion"] == "walk"
    assert len(c0.meta["conditions"]["furniture"]) >= 4
    png = tmp_path / "v.png"
    assert view(namespace(add_view_arguments, [str(out / "clip_001.npz"), "--frame", "1",
                                               "--out", str(png)])) == 0
    with Image.open(png) as im:
        assert im.width > 4 * 176 and im.mode == "RGB"
    with pytest.raises(ValueError, match="out of range"):
        view(namespace(add_view_arguments, [str(out / "clip_001.npz"), "--frame", "5",
                                            "--out", str(png)]))


def test_bad_render_arguments(tmp_path):
    with pytest.raises(ValueError, match="mocap folder"):
        build_specs("paper", 0, str(tmp_path / "none"), None, None)
    with pytest.raises(ValueError, match="--clips"):
        build_specs("demo", 0, None, 0, None)
    with pytest.raises(ValueError, match="preset"):
        build_specs("big", 0, None, None, None)


def test_demo_without_bvh_files_says_so(tmp_path, capsys):
    """A mocap folder that is missing or holds no BVH file: the demo renders procedural motion
    only and says why on stderr (an empty folder used to pass without a word)."""
    (tmp_path / "notes.txt").write_text("")
    specs, mocap = build_specs("demo", 0, str(tmp_path), None, None)
    assert mocap is None and not any(s.bvh for s in specs)
    assert "has no .bvh files" in capsys.readouterr().err
    build_specs("demo", 0, str(tmp_path / "none"), None, None)
    assert "not found" in capsys.readouterr().err
    (tmp_path / "002_01.bvh").write_text("")
    specs, mocap = build_specs("demo", 0, str(tmp_path), None, None)
    assert mocap == tmp_path and any(s.bvh == "002_01.bvh" for s in specs)


def test_paper_preset_split(tmp_path):
    for i in range(12):
        (tmp_path / f"{i:03d}_01.bvh").write_text("")
    specs = paper_specs(0, tmp_path, None, None)
    lead = PAPER_LEAD_IN
    assert len(specs) == 150 and all(s.frames == 10 + lead for s in specs)
    assert all(s.extra["lead_in"] == lead for s in specs)
    train = [s for s in specs if s.split == "train"]
    test = [s for s in specs if s.split == "test"]
    assert sum(s.frames - lead for s in train) == 1200
    assert sum(s.frames - lead for s in test) == 300
    assert all(s.frames == 10 for s in paper_specs(0, tmp_path, None, None, lead_in=0))
    assert not {s.subject.subject for s in train} & {s.subject.subject for s in test}
    train_bvh = {s.bvh for s in train if s.bvh}
    test_bvh = {s.bvh for s in test if s.bvh}
    assert train_bvh and test_bvh and not train_bvh & test_bvh
    assert len({s.seed for s in specs}) == 150


def test_mocap_folder_default(monkeypatch, tmp_path):
    monkeypatch.setenv("PCNNPOSE_MOCAP", str(tmp_path))
    assert default_mocap_dir() == tmp_path
    monkeypatch.delenv("PCNNPOSE_MOCAP")
    assert default_mocap_dir().parts[-2:] == ("shared", "mocap")


def test_a_clip_write_stopped_midway_leaves_no_clip(tmp_path, monkeypatch):
    """``pcnnpose sim`` renders its demo clip on first use and then takes the file as finished:
    a render stopped while writing must not leave a truncated clip under the final name."""
    import sim.dataset as ds

    def broken(f, **arrays):
        f.write(b"PK\x03\x04 partial")
        raise KeyboardInterrupt

    monkeypatch.setattr(ds.np, "savez_compressed", broken)
    path = tmp_path / "clip_000.npz"
    with pytest.raises(KeyboardInterrupt):
        write_clip(path, ClipSpec(motion="walk", frames=2, seed=1), None)
    assert not path.exists()
