"""``make bench``: the performance report. The hardware's cycles per pixel per stage and frames
per second at the synthesised Fmax, resources, co-simulation, golden, renderer and training
speed, on a fixed seeded scene set; one JSON and a Markdown table (the README's)."""

import json
import platform
import time
from pathlib import Path

import numpy as np

from golden import pcnn
from golden.params import command_params

from .standin import standin_clip

__all__ = ["run_bench", "markdown"]


def _rate(fn, items):
    t = time.perf_counter()
    for x in items:
        fn(x)
    return len(items) / (time.perf_counter() - t)


def _seed_note(s):
    spread = s.get("fmax_mhz_seeds")
    if not spread:
        return ""
    best = str(s.get("seed"))
    others = sorted(v for k, v in spread.items() if k != best and v is not None)
    unfinished = sum(v is None for v in spread.values())
    parts = []
    if others:
        parts.append(f"the others {others[0]}" + (f"-{others[-1]}" if len(others) > 1 else "")
                     + " MHz")
    if unfinished:
        parts.append(f"{unfinished} did not finish")
    return f" (best of {len(spread)} nextpnr seeds, seed {best}; {', '.join(parts)})"


def _synth_figures(path):
    """Resources from a ``pcnnpose synth --top top --json FILE`` result, if there is one."""
    p = Path(path)
    if not p.exists():
        return None
    r = json.loads(p.read_text())
    keys = ("luts", "ffs", "brams", "dsps", "fmax_mhz", "luts_pct", "brams_pct", "device",
            "seed", "tools")
    out = {k: r.get(k) for k in keys} | {"source": str(p)}
    if len(r.get("placements", [])) > 1:      # pcnnpose synth --seeds: the spread
        out["fmax_mhz_seeds"] = {str(q["seed"]): q["fmax_mhz"] for q in r["placements"]}
    return out


def run_bench(frames=8, seed=1, log=print, synth_json="build/synth-top.json", train_data=None):
    """The figures of ``make bench``. The scene set is fixed: the first ``frames`` frames of the
    rendered demo clip (``build/demo/clip_000.npz``, seed 0) and of the stand-in scene (seed
    ``seed``). ``train_data``: a rendered dataset to time ``pcnnpose train`` on (skipped when
    None)."""
    from .cli import demo_clip
    from .dataset import load_clip
    from .evaluate import clip_detect_params
    p = command_params()
    clip = load_clip(demo_clip())
    demo = clip.depth[:frames]
    mixed = np.concatenate([demo, standin_clip(frames, p.width, p.height, seed=seed)])
    res = {"machine": {"python": platform.python_version(), "cpu": platform.processor() or
                       platform.machine()},
           "scene": f"demo clip_000 frames 0..{frames - 1}; PCNN alone also on "
                    f"standin_clip(frames={frames}, seed={seed}), {p.width}x{p.height}"}

    # ---- golden
    stim = [pcnn.stimulus(f, p) for f in mixed]
    lit = _rate(lambda s: pcnn.segments(pcnn.literal(s, p), s, p), stim)
    rel = _rate(lambda s: pcnn.relax(s, p), stim)
    from golden.chip import ChipConfig, run_chip
    from golden.params import DETECT_DEFAULT

    from .host import Host, beats_of
    dp = clip_detect_params(clip, DETECT_DEFAULT)
    fx, fy = clip.intrinsics.fx, clip.intrinsics.fy
    from golden.tree import Model
    cfg = ChipConfig(p, dp, Model.load().tables(fx, fy, p))
    t = time.perf_counter()
    run_chip(*beats_of(demo), cfg)
    chip_fps = len(demo) / (time.perf_counter() - t)
    res["golden"] = {"literal_pcnn_frames_per_s": round(lit, 2),
                     "sweep_model_frames_per_s": round(rel, 2),
                     "whole_chip_frames_per_s": round(chip_fps, 2)}
    log(f"golden: literal PCNN {lit:.1f} frames/s, sweep model {rel:.1f} frames/s, whole chip "
        f"(every stage, bit-exact reference) {chip_fps:.1f} frames/s")

    # ---- the whole chip in co-simulation: cycles per stage, fps at Fmax, simulation speed
    host = Host("verilator", p, top="top", dp=dp, tables=cfg.tables, log=log)
    host.run(demo[:1])  # warm the build and the page cache
    rep = host.run(demo)
    j = rep.to_json()
    px = p.pixels
    per_stage = {s: [f.cycles[s] for f in rep.frames[1:]] for s in ("pcnn", "detect", "parts")}
    res["chip"] = {
        "frames": len(demo),
        "mismatches": j["mismatches"],
        "cycles_per_pixel_mean": {s: round(float(np.mean(v)) / px, 3)
                                  for s, v in per_stage.items()},
        "cycles_per_pixel_max": {s: round(max(v) / px, 3) for s, v in per_stage.items()},
        "interval_cycles_per_pixel": j["interval_cycles_per_pixel"],
        "steady_interval_cycles_per_pixel": j["steady_interval_cycles_per_pixel"],
        "fmax_mhz": j["fmax_mhz"],
        "fps_at_fmax": j["fps_at_fmax"],
        "fps_at_fmax_worst_frame": j["fps_at_fmax_worst_frame"],
        "cosim_frames_per_s": j["sim_frames_per_s"],
        "cosim_cycles_per_s": j["sim_cycles_per_s"],
        "note": "stage cycles exclude frame 0 (no previous frame: no person, no part work)",
    }
    c = res["chip"]
    log(f"whole chip (Verilator, {len(demo)} demo frames): {j['mismatches']} mismatches; "
        f"cycles/pixel mean {c['cycles_per_pixel_mean']}, steady-state interval "
        f"{c['steady_interval_cycles_per_pixel']} (with fill and drain "
        f"{c['interval_cycles_per_pixel']}); {c['fps_at_fmax']} frames/s at {c['fmax_mhz']} "
        f"MHz; co-simulation {c['cosim_frames_per_s']} frames/s")

    # ---- the PCNN engine alone (the bottleneck stage), on the mixed set
    host = Host("verilator", p, log=log)
    host.run(mixed[:1])
    rp = host.run(mixed)
    jp = rp.to_json()
    cyc = [f.cycles["total"] for f in rp.frames]
    res["pcnn"] = {"cosim_frames_per_s": jp["sim_frames_per_s"],
                   "cosim_cycles_per_s": jp["sim_cycles_per_s"], "mismatches": jp["mismatches"],
                   "cycles_per_pixel_mean": round(float(np.mean(cyc)) / px, 3),
                   "cycles_per_pixel_max": round(max(cyc) / px, 3), "sweeps": jp["sweeps"]}
    log(f"PCNN alone: {res['pcnn']['cycles_per_pixel_mean']} cycles/pixel mean, "
        f"{res['pcnn']['cycles_per_pixel_max']} max; co-simulation {jp['sim_frames_per_s']} "
        f"frames/s")

    res["resources"] = _synth_figures(synth_json)
    if res["resources"] is None:
        log(f"resources: no {synth_json} (pcnnpose synth --top top --json {synth_json}, "
            "about 15 min)")

    from .render import bench_render
    r = bench_render()
    res["render"] = r
    log(f"renderer: {r['render_frames_per_s']:.1f} frames/s")

    if train_data is not None:
        from .evaluate import clip_paths
        from .parts_eval import part_frames, train_model
        frames_tr = part_frames(clip_paths(train_data, "train"))
        model = train_model(frames_tr, layers=6, seed=0)
        res["training"] = {"data": str(train_data), "layers": 6,
                           "pixels": model.training["pixels"],
                           "seconds": model.training["seconds"]}
        log(f"training the part tree on {train_data}: {model.training['seconds']} s for "
            f"{model.training['pixels']} pixels")
    return res


def markdown(res):
    """The README's performance table from a :func:`run_bench` result."""
    c, pc, r = res["chip"], res["pcnn"], res["render"]
    rows = [
        ("cycles per pixel, per stage (demo clip, mean / max)",
         "; ".join(f"{s} {c['cycles_per_pixel_mean'][s]} / {c['cycles_per_pixel_max'][s]}"
                   for s in c["cycles_per_pixel_mean"])),
        ("sustained cycles per pixel, whole chip (stages overlapped; steady state, and over the "
         "whole run with fill and drain)",
         f"{c['steady_interval_cycles_per_pixel']}; {c['interval_cycles_per_pixel']}"),
        ("frames per second at Fmax", f"{c['fps_at_fmax']} in the steady state, "
         f"{c['fps_at_fmax_worst_frame']} at the slowest frame ({c['fmax_mhz']} MHz)"),
        ("PCNN engine alone, cycles per pixel (demo + stand-in, mean / max)",
         f"{pc['cycles_per_pixel_mean']} / {pc['cycles_per_pixel_max']}"),
        ("co-simulation (Verilator), whole chip / PCNN alone",
         f"{c['cosim_frames_per_s']} / {pc['cosim_frames_per_s']} full frames/s"),
        ("golden: whole chip / literal PCNN / sweep model",
         f"{res['golden']['whole_chip_frames_per_s']} / "
         f"{res['golden']['literal_pcnn_frames_per_s']} / "
         f"{res['golden']['sweep_model_frames_per_s']} frames/s"),
        ("renderer", f"{r['render_frames_per_s']:.1f} frames/s"),
    ]
    if res.get("resources"):
        s = res["resources"]
        rows.insert(3, ("resources (LFE5U-85F)", f"{s['luts']} LUTs ({s['luts_pct']} %), "
                        f"{s['ffs']} FFs, {s['brams']} BRAMs ({s['brams_pct']} %), "
                        f"{s['dsps']} DSPs; Fmax {s['fmax_mhz']} MHz" + _seed_note(s)))
    if "training" in res:
        t = res["training"]
        rows.append(("training the part tree (6 layers)", f"{t['seconds']} s for "
                     f"{t['pixels']} pixels of {t['data']}"))
    lines = ["| what | figure |", "|---|---|"] + [f"| {a} | {b} |" for a, b in rows]
    return "\n".join(lines) + "\n"
