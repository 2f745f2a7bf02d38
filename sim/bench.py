"""``make bench``: speed of the golden model, the co-simulation and the renderer, and the
hardware's cycles per frame, on a fixed seeded scene set."""

import platform
import time

import numpy as np

from golden import pcnn
from golden.params import DEFAULT

from .standin import standin_clip

__all__ = ["run_bench"]


def _rate(fn, items):
    t = time.perf_counter()
    for x in items:
        fn(x)
    return len(items) / (time.perf_counter() - t)


def run_bench(frames=8, seed=1, log=print):
    """The figures of ``make bench``. The scene set is fixed: the first ``frames`` frames of the
    rendered demo clip (``build/demo/clip_000.npz``, seed 0) and of the stand-in scene (seed
    ``seed``)."""
    from .cli import demo_clip
    from .dataset import load_clip
    p = DEFAULT
    demo = load_clip(demo_clip()).depth[:frames]
    clip = np.concatenate([demo, standin_clip(frames, p.width, p.height, seed=seed)])
    res = {"machine": {"python": platform.python_version(), "cpu": platform.processor() or
                       platform.machine()},
           "scene": f"demo clip_000 frames 0..{frames - 1} + standin_clip(frames={frames}, "
                    f"seed={seed}), {p.width}x{p.height}"}

    stim = [pcnn.stimulus(f, p) for f in clip]
    lit = _rate(lambda s: pcnn.segments(pcnn.literal(s, p), s, p), stim)
    rel = _rate(lambda s: pcnn.relax(s, p), stim)
    full = _rate(lambda f: pcnn.ref_pcnn(f, p), list(clip))
    res["golden"] = {
        "literal_pcnn_frames_per_s": round(lit, 2),
        "sweep_model_frames_per_s": round(rel, 2),
        "ref_pcnn_frames_per_s": round(full, 2),
    }
    log(f"golden: literal PCNN + segments {lit:.1f} frames/s, sweep model {rel:.1f} frames/s, "
        f"full reference (both, checked) {full:.1f} frames/s")

    from .host import Host
    host = Host("verilator", p, log=log)
    host.run(clip[:1])  # warm the build and the page cache
    rep = host.run(clip)
    j = rep.to_json()
    cyc = [f.cycles["total"] for f in rep.frames]
    res["cosim"] = {
        "simulator": "verilator",
        "frames_per_s": j["sim_frames_per_s"],
        "cycles_per_s": j["sim_cycles_per_s"],
        "mismatches": j["mismatches"],
    }
    demo_cyc = cyc[:len(demo)]
    res["cycles"] = {
        "demo_pcnn_per_pixel_mean": round(float(np.mean(demo_cyc)) / p.pixels, 3),
        "demo_pcnn_per_pixel_max": round(max(demo_cyc) / p.pixels, 3),
        "pcnn_per_frame_mean": float(np.mean(cyc)),
        "pcnn_per_frame_max": int(max(cyc)),
        "pcnn_per_pixel_mean": round(float(np.mean(cyc)) / p.pixels, 3),
        "pcnn_per_pixel_max": round(max(cyc) / p.pixels, 3),
        "sweeps_mean": float(np.mean(j["sweeps"])),
        "sweeps": j["sweeps"],
    }
    log(f"co-simulation (Verilator): {j['sim_frames_per_s']} frames/s, "
        f"{j['sim_cycles_per_s']} cycles/s, {j['mismatches']} mismatches")
    log(f"PCNN cycles/frame: mean {np.mean(cyc):.0f} (= {np.mean(cyc) / p.pixels:.2f}/pixel), "
        f"max {max(cyc)}; demo clip {np.mean(demo_cyc) / p.pixels:.2f}/pixel mean, "
        f"{max(demo_cyc) / p.pixels:.2f} max; sweeps {j['sweeps']}")

    try:
        from .render import bench_render
    except ImportError:
        bench_render = None
    if bench_render is not None:
        r = bench_render()
        res["render"] = r
        log(f"renderer: {r.get('render_frames_per_s')} frames/s")
    return res
