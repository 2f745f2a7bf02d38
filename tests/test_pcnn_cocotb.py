"""cocotb on the generated Verilog of the PCNN engine and the detection top: Verilator always,
Icarus when installed."""

import json
import os

import pytest
from cocotb_tools.check_results import get_results
from cocotb_tools.runner import get_runner

from golden.floor import NO_FLOOR
from golden.params import DEFAULT, DETECT_DEFAULT
from hw.toolchain import (
    BUILD,
    REPO,
    VERILATOR_ARGS,
    build_lock,
    config_hash,
    for_icarus,
    have_icarus,
    using_env,
    verilator_env,
)
from hw.tops import verilog_of

SIMS = ["verilator", pytest.param("icarus", marks=pytest.mark.skipif(
    not have_icarus(), reason="Icarus Verilog (iverilog) is not installed"))]


def run_cocotb(sim, top, bench, params, testcase=None, dp=DETECT_DEFAULT, bench_env=None,
               model=None):
    """Build ``top``'s Verilog for ``params`` (and ``dp``; ``model``: a tree model file, its
    bins scaled for the nominal focal lengths) with ``sim`` (cached per configuration) and run
    the cocotb module ``bench`` from tests/ against it."""
    tables = None
    if model is not None:
        from golden.features import nominal_focal
        from golden.tree import Model
        tables = Model.load(model).tables(*nominal_focal(params), params)
        bench_env = {**(bench_env or {}), "PARTS_MODEL": str(model)}
    verilog = verilog_of(top, params, dp, tables)
    if sim == "icarus":
        verilog = for_icarus(verilog)
    build_dir = BUILD / "cocotb" / f"{sim}-{top}-{config_hash(verilog)}"
    # one build and run at a time in a folder (test workers running in parallel share it)
    with build_lock(build_dir):
        src = build_dir / f"{top}.v"
        if not src.exists() or src.read_text() != verilog:
            src.write_text(verilog)
        env = verilator_env() if sim == "verilator" else None
        extra = {"PCNN_WIDTH": str(params.width), "PCNN_HEIGHT": str(params.height),
                 "DETECT_PARAMS": json.dumps(dp.to_dict()), **(bench_env or {})}
        with using_env(env if env is not None else dict(os.environ)):
            runner = get_runner(sim)
            runner.build(sources=[src], hdl_toplevel=top, build_dir=build_dir,
                         build_args=VERILATOR_ARGS if sim == "verilator" else [],
                         timescale=("1ns", "1ps"), log_file=build_dir / "build.log")
            xml = build_dir / f"{bench}-{(testcase or 'all').replace('/', '_')}.xml"
            xml.unlink(missing_ok=True)
            runner.test(test_module=bench, hdl_toplevel=top, build_dir=build_dir,
                        test_dir=REPO / "tests", extra_env=extra, testcase=testcase,
                        timescale=("1ns", "1ps"), results_xml=str(xml),
                        log_file=build_dir / f"{bench}.log")
        # The runner checks results only under pytest and passes when no test ran: check here.
        tests, failed = get_results(xml)
    assert tests > 0, f"no cocotb test of {bench} ran (testcase filter {testcase!r})"
    assert failed == 0, f"{failed} of {tests} cocotb tests of {bench} failed; see {build_dir}"


@pytest.mark.parametrize("sim", SIMS)
def test_pcnn_runner(sim):
    run_cocotb(sim, "pcnn", "cocotb_pcnn", DEFAULT.replace(width=20, height=9))


@pytest.mark.slow
def test_pcnn_full_size_runner():
    """One full 176x144 frame, per-cycle under cocotb + Verilator, gaps and stalls included."""
    run_cocotb("verilator", "pcnn", "cocotb_pcnn", DEFAULT,
               testcase="frames_match_golden/in_gap=0.3/out_stall=0.5")


@pytest.mark.parametrize("sim", SIMS)
def test_detect_runner(sim):
    dp = DETECT_DEFAULT.replace(min_area_cm2=0, max_area_cm2=0, thr=8, flat=8, max_segments=256,
                                floor=tuple([NO_FLOOR] * 9 + [2000] * 3))
    run_cocotb(sim, "detect", "cocotb_detect", DEFAULT.replace(width=24, height=12), dp=dp)


@pytest.mark.slow
def test_detect_full_size_clips_runner(tmp_path):
    """Full-size rendered frames, per cycle under cocotb + Verilator: three frames from each demo
    clip (moved furniture, a second mover, a fall), one camera mounting's floor table."""
    import numpy as np

    from sim.cli import demo_clip
    from sim.dataset import load_clip
    from sim.evaluate import clip_detect_params
    first = demo_clip()
    clips = [load_clip(first)] + [load_clip(first.parent / f"clip_00{k}.npz") for k in (1, 2)]
    conds = [c.meta["conditions"] for c in clips]
    assert conds[0]["moved_furniture"] and conds[1]["second_mover"]
    frames = np.concatenate([c.depth[5:8] for c in clips])
    path = tmp_path / "frames.npz"
    np.savez(path, depth=frames)
    dp = clip_detect_params(clips[0], DETECT_DEFAULT)
    run_cocotb("verilator", "detect", "cocotb_detect", DEFAULT, dp=dp,
               testcase="clips_match_golden", bench_env={"DETECT_FRAMES": str(path)})


@pytest.mark.parametrize("sim", SIMS)
def test_parts_runner(sim, tmp_path):
    """The body-part top with a random three-layer tree (both layer kinds)."""
    import numpy as np
    from test_parts_golden import random_model
    model = random_model(3, np.random.default_rng(11)).save(tmp_path / "model.json")
    dp = DETECT_DEFAULT.replace(min_area_cm2=0, max_area_cm2=0, thr=8, flat=8, max_segments=256,
                                floor=tuple([NO_FLOOR] * 9 + [2000] * 3))
    run_cocotb(sim, "parts", "cocotb_parts", DEFAULT.replace(width=24, height=12), dp=dp,
               model=model)
