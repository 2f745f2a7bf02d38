"""The host driver: streams frames through a simulator of the generated hardware, runs the golden
model on the same frames, and diffs every output, stage by stage.

Example::

    from sim.dataset import load_clip
    from sim.evaluate import clip_detect_params
    from sim.host import Host

    clip = load_clip("build/demo/clip_000.npz")
    dp = clip_detect_params(clip, DETECT_DEFAULT)   # the floor table of this camera mounting
    host = Host("verilator", top="detect", dp=dp)  # builds the model once per configuration
    report = host.run(clip.depth[:4])             # also Host("icarus"), Host("amaranth")
    print(report.text())                          # mismatches per stage, cycles, speed
    assert report.mismatches == 0

``top="pcnn"`` runs the PCNN engine alone.
"""

import time
from dataclasses import dataclass, field

import numpy as np

from golden import pcnn
from golden.params import DEFAULT, DETECT_DEFAULT, PcnnParams

__all__ = ["Host", "Report", "FrameReport", "beats_of", "split_results", "frame_mismatches",
           "by_stage", "SIMULATORS", "STAGES"]

SIMULATORS = ("verilator", "icarus", "amaranth")
#: top -> the stages it contains, in pipeline order
STAGES = {"pcnn": ("pcnn",), "detect": ("pcnn", "detect"), "parts": ("pcnn", "detect", "parts"),
          "top": ("pcnn", "detect", "parts", "chip")}


def beats_of(frames):
    """Well-formed beats (depth, first, last) for a (T, H, W) array or a list of frames."""
    frames = [np.asarray(f) for f in frames]
    depth = np.concatenate([f.ravel() for f in frames]).astype(np.uint16)
    first = np.zeros(depth.size, dtype=bool)
    last = np.zeros(depth.size, dtype=bool)
    pos = 0
    for f in frames:
        first[pos] = True
        pos += f.size
        last[pos - 1] = True
    return depth, first, last


def split_results(out, sums, params):
    """Cut the result stream into frames: a list of dicts with the per-pixel fields as (H, W)
    arrays (``t``, ``seg``, and ``person`` for the detection top) and the summary fields.
    Framing errors of the output stream (markers in the wrong place, a missing pixel) raise
    ``AssertionError``: they are hardware bugs, not data."""
    p = params
    n = len(sums["sweeps"])
    if len(out["t"]) != n * p.pixels:
        raise AssertionError(f"{len(out['t'])} result pixels for {n} frames of {p.pixels}")
    pixel_fields = [f for f in out if f not in ("first", "last")]
    frames = []
    for k in range(n):
        sl = slice(k * p.pixels, (k + 1) * p.pixels)
        first, last = out["first"][sl], out["last"][sl]
        if first[0] != 1 or first.sum() != 1 or last[-1] != 1 or last.sum() != 1:
            raise AssertionError(f"frame {k}: first/last markers misplaced in the result stream")
        fr = {name: int(col[k]) for name, col in sums.items()}
        for f in pixel_fields:
            fr[f] = out[f][sl].reshape(p.height, p.width)
        frames.append(fr)
    return frames


#: field of :func:`frame_mismatches` -> the stage it belongs to
_FIELD_STAGE = {"part": "parts", "weight": "parts", "scale": "parts", "p_cycles": "parts",
                "keypoints": "parts",
                "t": "pcnn", "seg": "pcnn", "s": "pcnn", "sweeps": "pcnn", "converged": "pcnn",
                "cycles": "pcnn", "framing": "pcnn", "flags": "chip", "frame": "chip"}


def by_stage(mismatches, stages):
    """:func:`frame_mismatches`' fields summed per stage of ``stages``."""
    out = dict.fromkeys(stages, 0)
    for name, n in mismatches.items():
        out[_FIELD_STAGE.get(name, "detect")] += n
    return out


def frame_mismatches(h, frame, ref, sel, params, parts=None, n_layers=None, index=None):
    """``{field: differing values}`` of one result frame ``h`` (from :func:`split_results`)
    against golden: ``frame`` as ``golden.pcnn.split_stream`` cut it, ``ref`` its PCNN result,
    ``sel`` its detection result (None for the PCNN top), ``parts`` its body-part result
    (``golden.tree.PartsResult`` of an ``n_layers`` tree; the body-part top and the chip),
    ``index`` the frame's number since reset (the chip's counter). All zero
    means bit-exact; the host, the tests and the cocotb bench all judge with this one
    function."""
    mm = {
        "t": int((h["t"] != ref.t).sum()),
        "s": int((h["s"] != ref.s).sum()),
        "sweeps": int(h["sweeps"] != ref.sweeps),
        "converged": int(h["converged"] != int(ref.converged)),
        "cycles": int(h["cycles"] - h["stalls"] != ref.cycles),
        "framing": int((h["short"], h["long"], h["dropped"])
                       != (int(frame.short), int(frame.long), frame.dropped)),
    }
    if sel is None:
        mm["seg"] = int((h["seg"] != ref.seg).sum())
        return mm
    from golden.select import select_cycles
    # Segment ids past max_segments come out as no_segment (sel.seg has that rule).
    mm["seg"] = int((h["seg"] != sel.seg).sum())
    mm.update({
        "person": int((h["person"].astype(bool) != sel.mask).sum()),
        "counts": int((h["n_near"], h["n_far"], h["fg_current"])
                      != (sel.n_near, sel.n_far, int(sel.foreground_current))),
        "person_pixels": int(h["person_pixels"] != sel.person_pixels),
        "segments": int((h["segments"], h["overflow"]) != (sel.segments, int(sel.overflow))),
        "d_cycles": int(h["d_cycles"] - h["d_stalls"]
                        != select_cycles(params, 1 if parts is None else 2)),
    })
    if parts is not None:
        from golden.tree import parts_cycles
        mm.update({
            "part": int((h["part"] != parts.part).sum()),
            "weight": int((h["weight"] != parts.weight).sum()),
            "scale": int((h["bucket"], h["roi_pixels"], h["near_sum"])
                         != (parts.bucket or 0, parts.roi_pixels, parts.near_sum)),
            "p_cycles": int(h["p_cycles"] - h["p_stalls"]
                            != parts_cycles(parts, n_layers, params)),
        })
        if "kw_head" in h:
            from golden.keypoints import part_sums
            from golden.tree import PART_NAMES
            ks = part_sums(parts.part, parts.weight, ref.s)
            mm["keypoints"] = sum(
                int(h[f"{prefix}_{name}"] != getattr(ks, attr)[j])
                for j, name in enumerate(PART_NAMES)
                for prefix, attr in (("kw", "w"), ("ku", "wu"), ("kv", "wv"), ("ks", "ws")))
    if "flags" in h:
        from golden.chip import FRAME_BITS, frame_flags
        mm["flags"] = int(h["flags"] != frame_flags(frame, ref, sel, params))
        mm["frame"] = int(h["frame"] != index % (1 << FRAME_BITS))
    return mm


@dataclass
class FrameReport:
    index: int
    mismatches: dict            # stage -> differing values
    cycles: dict                # stage -> busy cycles, "total"
    sweeps: int
    converged: bool
    stalls: int
    hw: dict = field(repr=False)
    ref: object = field(repr=False)


@dataclass
class Report:
    simulator: str
    params: PcnnParams
    frames: list
    sim_seconds: float
    golden_seconds: float
    build_seconds: float
    sim_cycles: int
    top: str = "pcnn"
    summary_at: list | None = None   # cycle of each summary's handshake (Verilator only)

    @property
    def stages(self):
        return STAGES[self.top]

    @property
    def mismatches_by_stage(self):
        return {s: sum(f.mismatches[s] for f in self.frames) for s in self.stages}

    @property
    def mismatches(self):
        return sum(self.mismatches_by_stage.values())

    @property
    def cycles_per_frame(self):
        keys = list(self.frames[0].cycles) if self.frames else ["total"]
        return {k: max(f.cycles[k] for f in self.frames) for k in keys}

    @property
    def interval_cycles(self):
        """Sustained cycles per frame of the whole run (all stages overlapped, the last frame's
        drain included)."""
        return self.sim_cycles / len(self.frames) if self.frames else 0

    @property
    def summary_gaps(self):
        """Cycles between consecutive summaries (Verilator's harness records when each came
        out; the input is offered as fast as the chip takes it). None without summary times
        or with fewer than 2 frames."""
        at = self.summary_at
        if not at or len(at) < 2 or len(at) != len(self.frames):
            return None
        return [b - a for a, b in zip(at, at[1:])]

    @property
    def steady_interval_cycles(self):
        """Cycles per frame in the steady state: from the first frame's summary to the last's,
        over the frames between (the pipeline's fill and the last frame's drain left out)."""
        gaps = self.summary_gaps
        return sum(gaps) / len(gaps) if gaps else None

    @property
    def slowest_interval_cycles(self):
        """The longest summary-to-summary interval of the run."""
        gaps = self.summary_gaps
        return max(gaps) if gaps else None

    @property
    def throughput_cycles(self):
        """The frame interval the frames/s figures use: the steady one where known."""
        return self.steady_interval_cycles or self.interval_cycles

    @property
    def fmax_mhz(self):
        """The recorded Fmax of this top and lane count (``hw.synth.MEASURED_FMAX_MHZ``), at
        the frame size it was measured at (176x144); None otherwise."""
        from hw.synth import MEASURED_FMAX_MHZ
        if (self.params.width, self.params.height) != (176, 144):
            return None
        return MEASURED_FMAX_MHZ.get((self.top, self.params.lanes))

    def to_json(self):
        n = len(self.frames)
        fmax = self.fmax_mhz
        # the slowest frame: its summary-to-summary interval where known (it includes the
        # waits between stages), else the busiest stage's cycles of the slowest frame
        worst = self.slowest_interval_cycles or (self.cycles_per_frame["total"]
                                                 if self.frames else 0)
        steady = self.steady_interval_cycles
        return {
            "top": self.top,
            "stages": list(self.stages),
            "frames": n,
            "mismatches": self.mismatches,
            "mismatches_by_stage": self.mismatches_by_stage,
            "cycles_per_frame": self.cycles_per_frame,
            "cycles_per_pixel": {k: round(v / self.params.pixels, 3)
                                 for k, v in self.cycles_per_frame.items()},
            "interval_cycles": round(self.interval_cycles, 1),
            "interval_cycles_per_pixel": round(self.interval_cycles / self.params.pixels, 3),
            "steady_interval_cycles": (round(steady, 1) if steady else None),
            "steady_interval_cycles_per_pixel": (round(steady / self.params.pixels, 3)
                                                 if steady else None),
            "slowest_interval_cycles": self.slowest_interval_cycles,
            "fmax_mhz": fmax,
            "fps_at_fmax": (round(fmax * 1e6 / self.throughput_cycles, 1)
                            if fmax and self.throughput_cycles else None),
            "fps_at_fmax_worst_frame": round(fmax * 1e6 / worst, 1) if fmax and worst else None,
            "sweeps": [f.sweeps for f in self.frames],
            "converged": [f.converged for f in self.frames],
            "simulator": self.simulator,
            "sim_seconds": round(self.sim_seconds, 3),
            "sim_frames_per_s": round(n / self.sim_seconds, 3) if self.sim_seconds else None,
            "sim_cycles_per_s": round(self.sim_cycles / self.sim_seconds) if self.sim_seconds
            else None,
            "golden_seconds": round(self.golden_seconds, 3),
            "build_seconds": round(self.build_seconds, 1),
            "width": self.params.width,
            "height": self.params.height,
        }

    def text(self):
        j = self.to_json()
        p = self.params
        stages = self.stages
        timed = [s for s in stages if s != "chip"]   # the chip's own logic adds no cycles
        head = "  ".join(f"{s + ' cyc':>10}" for s in timed)
        lines = [
            f"pcnnpose sim: {j['frames']} frame(s) of {p.width}x{p.height} through "
            f"{self.simulator} ({', '.join(stages)}), compared with the golden model",
            "",
            f"{'frame':>5}  {'sweeps':>6}  {'conv':>4}  {head}  {'cyc/px':>6}  {'stalls':>6}  "
            + ("person  " if "detect" in stages else "") + "mismatches",
        ]
        for f in self.frames:
            mm = ", ".join(f"{s}={v}" for s, v in f.mismatches.items())
            cyc = "  ".join(f"{f.cycles[s]:>10}" for s in timed)
            person = f"{f.hw['person'].sum():>6}  " if "detect" in stages else ""
            lines.append(f"{f.index:>5}  {f.sweeps:>6}  {'yes' if f.converged else 'NO':>4}  "
                         f"{cyc}  {f.cycles['total'] / p.pixels:>6.2f}  {f.stalls:>6}  "
                         f"{person}{mm}")
        lines += [
            "",
            f"mismatches: {j['mismatches']} ("
            + ", ".join(f"{k} {v}" for k, v in j["mismatches_by_stage"].items()) + ")",
            f"busiest stage's cycles per frame (max; stalls excluded): "
            f"{j['cycles_per_frame']['total']} = {j['cycles_per_pixel']['total']} cycles/pixel",
            f"whole-run interval (first beat in to last summary out, over the frames; fill "
            f"and drain included): "
            f"{j['interval_cycles']} cycles/frame = {j['interval_cycles_per_pixel']} cycles/pixel",
            (f"steady-state interval (first summary to last, fill and drain left out): "
             f"{j['steady_interval_cycles']} cycles/frame = "
             f"{j['steady_interval_cycles_per_pixel']} cycles/pixel; slowest frame "
             f"{j['slowest_interval_cycles']}" if j["steady_interval_cycles"]
             else "steady-state interval: needs Verilator and at least 2 frames"),
            (f"at the recorded Fmax of {j['fmax_mhz']} MHz (hw.synth.MEASURED_FMAX_MHZ, "
             f"{self.top}, {self.params.lanes} lanes): "
             f"{j['fps_at_fmax']} frames/s in the steady state, "
             f"{j['fps_at_fmax_worst_frame']} at the slowest frame" if j["fmax_mhz"] else
             "frames/s at Fmax: no Fmax recorded for this top and frame size"),
            f"simulation: {j['sim_seconds']} s for {j['frames']} frame(s) = "
            f"{j['sim_frames_per_s']} frames/s ({j['sim_cycles_per_s']} cycles/s); "
            f"golden {j['golden_seconds']} s",
        ]
        lines.append("RESULT: " + ("bit-exact" if j["mismatches"] == 0 else "MISMATCH"))
        return "\n".join(lines)


class Host:
    """Streams frames through one simulator backend and checks them against golden.

    Parameters
    ----------
    simulator : "verilator" | "icarus" | "amaranth"
    params : PcnnParams
    top : "top" (the whole chip, ``hw/top.py``), "parts" (the same without the frame counter
        and flags), "detect" (floor gate, temporal difference, PCNN, selection) or "pcnn"
    dp : DetectParams of the detection top (its floor table is a build constant)
    tables : golden.tree.Tables of the body-part top (default: the shipped model at the
        SR4000's nominal focal lengths; ``Model.tables(fx, fy)`` for a clip's camera)
    log : callable for progress lines, or None
    trace : None, "fst" or "vcd": build the Verilator model with tracing (for ``waves``)
    """

    def __init__(self, simulator="verilator", params: PcnnParams = DEFAULT, *, top="pcnn",
                 dp=DETECT_DEFAULT, log=print, trace=None, tables=None):
        if simulator not in SIMULATORS:
            raise ValueError(f"unknown simulator {simulator!r}; choose from "
                             f"{', '.join(SIMULATORS)}")
        if top not in STAGES:
            raise ValueError(f"unknown top {top!r}; choose from {', '.join(STAGES)}")
        self.simulator = simulator
        self.params = params
        self.top = top
        self.dp = dp
        if top in ("parts", "top") and tables is None:
            from hw.tops import default_tables
            tables = default_tables(params)
        self.tables = tables
        if simulator == "verilator":
            from hw.vsim import VerilatorSim
            self.backend = VerilatorSim(top, params, dp=dp, trace=trace, log=log, tables=tables)
        elif simulator == "icarus":
            from hw.isim import IcarusSim
            self.backend = IcarusSim(top, params, dp=dp, log=log, tables=tables)
        else:
            from .pysim import AmaranthSim
            self.backend = AmaranthSim(top, params, dp=dp, tables=tables)

    def run(self, frames, *, in_gap=0.0, out_stall=0.0, seed=0, waves=None, waves_frame=None):
        """Stream ``frames`` through the simulator and compare; ``waves`` a waveform file
        (FST or VCD), ``waves_frame`` limits it to that frame (Verilator)."""
        frames = [pcnn.check_depth(np.asarray(f), self.params) for f in frames]
        if not frames:
            raise ValueError("no frames to simulate")
        p = self.params
        depth, first, last = beats_of(frames)
        kw = {}
        if waves is not None:
            kw = {"trace_file": waves} if self.simulator == "verilator" else {"vcd_file": waves}
            if waves_frame is not None:
                if self.simulator != "verilator":
                    raise ValueError("a waveform of one frame needs the verilator simulator")
                if not 0 <= waves_frame < len(frames):
                    raise ValueError(f"waves_frame {waves_frame} is not one of the "
                                     f"{len(frames)} frames")
                kw["trace_frame"] = waves_frame
        out, sums, info = self.backend.run(depth, first, last, len(frames), in_gap=in_gap,
                                           out_stall=out_stall, seed=seed, **kw)
        hw = split_results(out, sums, p)
        t = time.time()
        partss = [None] * len(hw)
        if self.top in ("parts", "top"):
            from golden.chip import ChipConfig, run_chip
            chip = run_chip(depth, first, last, ChipConfig(p, self.dp, self.tables))
            cut = [c.frame for c in chip]
            refs = [c.pcnn for c in chip]
            sels = [c.sel for c in chip]
            partss = [c.parts for c in chip]
        elif self.top == "detect":
            from golden.select import detect_stream
            cut, refs, sels = detect_stream(depth, first, last, p, self.dp)
        else:
            cut = pcnn.split_stream(depth, first, last, p)
            refs = [pcnn.ref_pcnn(f.depth, p) for f in cut]
            sels = [None] * len(refs)
        golden_seconds = time.time() - t
        reports = []
        n_layers = self.tables.n_layers if self.tables is not None else None
        for k, (h, f, r, sel, prt) in enumerate(zip(hw, cut, refs, sels, partss)):
            mism = by_stage(frame_mismatches(h, f, r, sel, p, prt, n_layers, k),
                            STAGES[self.top])
            busy = h["cycles"] - h["stalls"]
            cycles = {"pcnn": busy}
            if sel is not None:
                cycles["detect"] = h["d_cycles"] - h["d_stalls"]
            if prt is not None:
                cycles["parts"] = h["p_cycles"] - h["p_stalls"]
            # the stages overlap across frames: the slowest one sets the frame interval
            cycles["total"] = max(cycles.values())
            reports.append(FrameReport(index=k, mismatches=mism, cycles=cycles,
                                       sweeps=h["sweeps"], converged=bool(h["converged"]),
                                       stalls=h["stalls"], hw=h, ref=(r, sel, prt)))
        return Report(simulator=self.simulator, params=p, frames=reports,
                      sim_seconds=info["seconds"], golden_seconds=golden_seconds,
                      build_seconds=getattr(self.backend, "build_seconds", 0.0),
                      sim_cycles=info["cycles"], top=self.top,
                      summary_at=info.get("summary_at"))
