"""``hw.toolchain.run_tool``: the build tools' logs and errors."""

import shlex
import sys
from pathlib import Path

import pytest

from hw.toolchain import ToolError, run_tool

# The child checks its own log: the line it printed must already be in the file while it runs.
_SELF_CHECK = ("import pathlib, sys; print('placing', flush=True); "
               "sys.exit(0 if 'placing' in pathlib.Path(sys.argv[1]).read_text() else 3)")


def test_the_log_is_written_while_the_tool_runs(tmp_path):
    """A place and route stopped by hand or by a timeout must leave its log so far."""
    log = tmp_path / "nextpnr.log"
    out = run_tool([sys.executable, "-c", _SELF_CHECK, str(log)], log=log, what="child")
    assert out == log.read_text() == "placing\n"


def test_a_failing_tool_reports_the_tail_of_its_output(tmp_path):
    log = tmp_path / "t.log"
    cmd = [sys.executable, "-c", "import sys; print('\\n'.join(map(str, range(40)))); "
           "sys.exit(5)"]
    with pytest.raises(ToolError) as e:
        run_tool(cmd, log=log, what="child")
    msg = str(e.value)
    assert "child failed with exit 5" in msg and str(log) in msg
    assert msg.splitlines()[-1] == "39" and "\n24\n" not in msg     # the last 15 lines only
    assert log.read_text().splitlines() == [str(i) for i in range(40)]
    with pytest.raises(ToolError, match="exit 5"):
        run_tool(cmd, what="child")                                  # no log: still the tail


def test_a_silent_failure_says_so_and_how_to_rerun(tmp_path):
    """A tool that fails without a word (a Yosys run under -q did once) still gets a message
    that says what to run."""
    cmd = [sys.executable, "-c", "import sys; sys.exit(1)"]
    with pytest.raises(ToolError) as e:
        run_tool(cmd, log=tmp_path / "quiet.log", what="child")
    msg = str(e.value)
    assert "child failed with exit 1" in msg and "no output" in msg and "sys.exit(1)" in msg
    # the command can be pasted into a shell: its arguments come back as they were
    shown = msg.split("run it by hand: ", 1)[1].rstrip(")")
    assert shlex.split(shown) == cmd


@pytest.mark.parametrize("backend", ["verilator", "icarus"])
def test_a_build_stopped_midway_leaves_no_model(tmp_path, monkeypatch, backend):
    """The simulators' builds are cached by the existence of the model; a build that fails or
    is stopped after the compiler began writing its output must not leave a file there that the
    next run takes for a finished model."""
    import hw.isim
    import hw.vsim
    from golden.params import DEFAULT
    mod, cls = (hw.vsim, hw.vsim.VerilatorSim) if backend == "verilator" else (
        hw.isim, hw.isim.IcarusSim)
    calls = []

    def stopped(cmd, *, cwd=None, env=None, log=None, what=None):
        calls.append(what)
        out = Path(cmd[cmd.index("-o") + 1])
        out = out if out.is_absolute() else Path(cwd) / "obj" / out
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text("half a model")
        raise ToolError(f"{what} stopped")

    monkeypatch.setattr(mod, "BUILD", tmp_path)
    monkeypatch.setattr(mod, "run_tool", stopped)
    params = DEFAULT.replace(width=20, height=6)
    for attempt in (1, 2):
        with pytest.raises(ToolError):
            cls("pcnn", params, log=None)
        assert len(calls) == attempt            # the second run builds again


def test_a_tool_that_runs_too_long_is_stopped(tmp_path):
    log = tmp_path / "nextpnr.log"
    cmd = [sys.executable, "-c", "import time; print('routing', flush=True); time.sleep(30)"]
    with pytest.raises(ToolError, match=r"child did not finish in 0.5 s and was stopped"):
        run_tool(cmd, log=log, what="child", timeout=0.5)
    assert log.read_text() == "routing\n"           # the log so far is kept


def test_a_tool_is_stopped_when_its_stop_callable_says_why(tmp_path):
    """``stop`` is polled while the tool runs; its reason stops the tool (a placement whose
    estimate is too low is not worth routing) and the log so far stays."""
    import time
    log = tmp_path / "nextpnr.log"
    cmd = [sys.executable, "-c", "import time; print('placed', flush=True); time.sleep(30)"]
    polls = []

    def stop():
        polls.append(1)
        return "estimate too low" if "placed" in log.read_text() else None

    t = time.monotonic()
    with pytest.raises(ToolError, match=r"child was stopped: estimate too low \(its log so far"):
        run_tool(cmd, log=log, what="child", stop=stop, poll_s=0.1)
    assert time.monotonic() - t < 20 and polls
    assert log.read_text() == "placed\n"
    out = run_tool([sys.executable, "-c", "print('done')"], log=log, what="child",
                   stop=lambda: None, poll_s=0.1)
    assert out == "done\n"                     # a stop that never fires changes nothing
    with pytest.raises(ValueError, match="needs a log"):
        run_tool(cmd, what="child", stop=stop)


def test_build_lock_lets_one_builder_at_a_time_into_a_folder(tmp_path):
    """Two parallel users of one cache folder (test workers, two ``pcnnpose sim`` runs): the
    first builds, the second waits and then finds the build; without the lock both build (and
    write into the same folder at once)."""
    import threading
    import time

    from hw.toolchain import build_lock

    d = tmp_path / "cache"
    made = tmp_path / "cache" / "model"
    builds, inside, errors = [], [], []

    def user(name):
        try:
            with build_lock(d):
                inside.append(name)
                if len(inside) != 1:
                    errors.append(f"{inside} in the folder at once")
                if not made.exists():
                    builds.append(name)
                    time.sleep(0.3)      # a slow build: the other thread arrives meanwhile
                    made.write_text(name)
                inside.remove(name)
        except Exception as e:          # reported by the main thread
            errors.append(repr(e))

    threads = [threading.Thread(target=user, args=(n,)) for n in ("a", "b")]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    assert len(builds) == 1 and made.read_text() == builds[0]
    assert (d / ".lock").exists()


def test_a_finished_verilator_build_keeps_only_what_runs(tmp_path, monkeypatch):
    """A cached model keeps its harness, not the build's precompiled headers and objects (two
    headers of about 70 MB each per full-size model filled a CI machine's disk); the pruned
    model still runs and matches golden."""
    import numpy as np

    import hw.vsim
    from golden.params import DEFAULT
    from sim.host import Host
    monkeypatch.setattr(hw.vsim, "BUILD", tmp_path)
    params = DEFAULT.replace(width=20, height=6)
    c = Host("verilator", params, top="pcnn", log=None)
    obj = c.backend.exe.parent
    left = sorted(p.name for pattern in hw.vsim.PRUNED for p in obj.glob(pattern))
    assert left == []
    assert sum(f.stat().st_size for f in obj.iterdir()) < 30e6
    rng = np.random.default_rng(5)
    frames = rng.integers(0, 4096, size=(2, 6, 20)).astype(np.uint16)
    assert c.run(frames).mismatches == 0
