"""``pcnnpose``: the one command-line entry point (DESIGN.md 7).

Exit status: 0 success, 1 a failed check (a mismatch), 2 bad usage or bad input (one line on
stderr).
"""

import argparse
import json
import sys
import time
from pathlib import Path

__all__ = ["main"]


class UsageError(ValueError):
    """Bad arguments or input: reported in one line, exit 2."""


def _params(args, engine=True):
    """The commands' parameters; with ``engine`` (the tops built hold the PCNN engine) checked
    against the widths its lanes can take, before anything is rendered or elaborated."""
    from golden.params import command_params
    from hw.pcnn import PcnnEngine
    params = command_params(getattr(args, "width", None), getattr(args, "height", None),
                            getattr(args, "lanes", None))
    problem = PcnnEngine.width_problem(params) if engine else None
    if problem is not None:
        raise UsageError(problem + (" (use --width, or fewer --lanes)" if params.lanes > 1
                                    else " (use --width)"))
    return params


def _write_json(path, obj):
    if path is None:
        return
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, indent=2) + "\n")
    print(f"wrote {path}")


def demo_clip():
    """The default clip of ``pcnnpose sim``: the demo preset's walk through a cluttered room,
    rendered into build/demo on first use."""
    from hw.toolchain import BUILD, build_lock
    path = BUILD / "demo" / "clip_000.npz"
    with build_lock(path.parent):     # a second run at the same time waits for the first's
        if not path.exists():
            from .render_cmd import render
            print(f"rendering the demo clips into {path.parent} (once)")
            render(argparse.Namespace(out=str(path.parent), preset="demo", clips=None,
                                      frames=None, mocap=None, seed=0))
    return path


def _load_frames(args, params):
    """The frames to simulate: a clip file or folder, the rendered demo clip, or the built-in
    stand-in scene; and the clip (None for the stand-in)."""
    import numpy as np
    if args.standin or (args.clip is None and (params.width, params.height) != (176, 144)):
        from .standin import standin_clip
        frames = standin_clip(args.frames, params.width, params.height, seed=args.seed)
        return frames, f"built-in stand-in scene (seed {args.seed})", None
    from .dataset import load_clip
    clip = load_clip(args.clip if args.clip is not None else demo_clip())
    depth = np.asarray(clip.depth)
    if depth.ndim != 3:
        raise UsageError(f"{args.clip}: depth must be (frames, height, width), not {depth.shape}")
    if depth.shape[1:] != (params.height, params.width):
        raise UsageError(f"{args.clip}: frames are {depth.shape[2]}x{depth.shape[1]}, the "
                         f"hardware is configured for {params.width}x{params.height} "
                         "(use --width/--height)")
    if args.frames > depth.shape[0]:
        print(f"note: the clip has {depth.shape[0]} frames; simulating all of them")
    return depth[:args.frames], str(args.clip or demo_clip()), clip


def _load_model(path):
    from golden.tree import Model, ModelError
    try:
        return Model.load(path)
    except ModelError as e:
        raise UsageError(str(e)) from None


def _focal(clip, params):
    """The clip's focal lengths, or the SR4000's nominal ones at this frame size."""
    from golden.features import nominal_focal
    if clip is not None:
        return clip.intrinsics.fx, clip.intrinsics.fy
    return nominal_focal(params)


def nominal_detect_params(params):
    """Detection constants for builds without a clip (Verilog, synthesis): the floor and tall
    tables of a nominal mounting (1.2 m high, pitched down 8 degrees) at the default
    geometry."""
    from golden.floor import FLOOR_MM, floor_rows, tall_rows
    from golden.params import DETECT_DEFAULT

    from .camera import Intrinsics
    if (params.width, params.height) != (176, 144):
        return DETECT_DEFAULT
    i = Intrinsics()
    return DETECT_DEFAULT.replace(
        floor=tuple(int(x) for x in floor_rows(1.2, 8.0, i.fy, i.cy, i.height, FLOOR_MM)),
        tall=tall_rows(1.2, 8.0, i.fy, i.cy, i.height, DETECT_DEFAULT.tall_mm, params))


def cmd_sim(args):
    import numpy as np

    from golden.params import DETECT_DEFAULT
    from golden.pcnn import FrameError

    from .host import Host
    params = _params(args)
    stages = [s.strip() for s in args.stages.split(",") if s.strip()]
    known = ("pcnn", "detect", "parts")
    unknown = [s for s in stages if s not in known]
    if unknown:
        raise UsageError(f"stage(s) not built yet: {', '.join(unknown)} (available: "
                         f"{', '.join(known)})")
    # the whole pipeline is the chip (hw/top.py): the body-part top + frame counter and flags
    top = "top" if "parts" in stages else "detect" if "detect" in stages else "pcnn"
    if args.frames < 1:
        raise UsageError("--frames must be >= 1")
    trace = None
    if args.waves_frame is not None:
        if args.waves is None or args.simulator != "verilator":
            raise UsageError("--waves-frame needs --waves FILE and the verilator simulator")
        if not 0 <= args.waves_frame < args.frames:
            raise UsageError(f"--waves-frame must be one of the {args.frames} frames (0.."
                             f"{args.frames - 1})")
    if args.waves is not None:
        trace = "vcd" if str(args.waves).endswith(".vcd") else "fst"
        if args.simulator != "verilator" and trace != "vcd":
            raise UsageError(f"{args.simulator} writes VCD: give --waves FILE.vcd")
    if not 0 <= args.in_gap < 1 or not 0 <= args.out_stall < 1:
        raise UsageError("--in-gap and --out-stall are probabilities in [0, 1)")
    # the model before the frames: a bad --model fails before the demo clip is rendered
    model = _load_model(args.model) if top == "top" else None
    frames, source, clip = _load_frames(args, params)
    print(f"frames: {len(frames)} from {source}")
    dp = DETECT_DEFAULT
    if top != "pcnn":
        from .evaluate import clip_detect_params
        dp = clip_detect_params(clip, dp, params) if clip is not None else dp
        print("floor gate: " + ("on, from the clip's camera mounting" if dp.floor else
                                "off (no camera mounting recorded)") + "; tall test: " +
              (f"on, {dp.tall_mm} mm" if dp.tall else "off"))
    tables = None
    if top == "top":
        fx, fy = _focal(clip, params)
        tables = model.tables(fx, fy, params)
        print(f"body-part tree: {args.model or 'the shipped model'} ({model.n_layers} layers), "
              f"bins scaled for fx {fx:.1f}, fy {fy:.1f} px")
    try:
        host = Host(args.simulator, params, top=top, dp=dp, trace=trace, tables=tables)
        rep = host.run(frames, in_gap=args.in_gap, out_stall=args.out_stall, seed=args.seed,
                       waves=args.waves, waves_frame=args.waves_frame)
    except FrameError as e:
        raise UsageError(str(e)) from None
    print(rep.text())
    if args.waves:
        what = "" if args.waves_frame is None else f" (frame {args.waves_frame} only)"
        print(f"waves: {args.waves}{what}")
    res = rep.to_json()
    pose = _sim_pose(rep, clip, params, frames) if top == "top" else None
    if pose is not None:
        res["pose"] = pose["json"]
    _write_json(args.json, res)
    if args.images:
        from .images import depth_rgb, labels_rgb, mask_over, parts_rgb, save_row, skeleton_over
        out = Path(args.images)
        for f in rep.frames:
            row = [depth_rgb(frames[f.index]),
                   labels_rgb(f.hw["seg"], background=params.no_segment)]
            if top != "pcnn":
                row.append(mask_over(frames[f.index], f.hw["person"].astype(bool)))
            if top == "top":
                row.append(parts_rgb(f.hw["part"]))
                n = rep.frames.index(f)
                row.append(skeleton_over(frames[f.index], pose["joints_uv"][n],
                                         np.isfinite(pose["joints"][n][:, 0]),
                                         pose["posture"][n]))
            save_row(row, out / f"frame{f.index:03d}_{top}.png")
        what = "depth | segments" + (" | person mask" if top != "pcnn" else "") + (
            " | body parts | joints and posture" if top == "top" else "")
        print(f"images: {out}/frameNNN_{top}.png ({what})")
    return 0 if rep.mismatches == 0 else 1


def _sim_pose(rep, clip, params, frames):
    """Key points in metres, posture and the fall alarm from the hardware's key-point sums
    (and the top of its person mask); prints a line per frame."""
    import numpy as np

    from golden.tree import PART_NAMES

    from .camera import Intrinsics, SensorModel
    from .joints import JointModel, JointModelError
    from .pose_eval import camera_of, max_range_of, stream_pose, sums_of_summary
    from .posture import PostureModel, PostureModelError, mask_at_edge, mask_range, mask_top
    try:
        pm = PostureModel.load()
        jm = JointModel.load()
    except (PostureModelError, JointModelError) as e:
        raise UsageError(str(e)) from None
    if clip is not None:
        intr, cam, fps = clip.intrinsics, camera_of(clip), float(clip.meta.get("fps", 30.0))
        max_range = max_range_of(clip)
    else:
        from .camera import Camera
        intr = Intrinsics.from_fov(params.width, params.height)
        cam, fps, max_range = Camera(intrinsics=intr), 30.0, SensorModel.max_range_m
    sums = [sums_of_summary(f.hw) for f in rep.frames]
    depth = np.stack([frames[f.index] for f in rep.frames])
    person = np.stack([f.hw["person"].astype(bool) for f in rep.frames])
    pose = stream_pose(sums, intr, cam, fps, params, pm, top=mask_top(depth, person, intr, cam),
                       top_edge=mask_at_edge(person, depth), jmodel=jm,
                       top_range=mask_range(depth, person, intr), max_range_m=max_range)
    show = ("head", "torso", "l_hand", "r_hand")
    print("")
    print("joints (camera x, y, z in m: the joint model on the hardware's key-point sums), "
          f"posture (from the key points{', the joints' if pm.reads_joints else ''}"
          f"{', the mask top' if pm.reads_mask else ''}"
          + (f", {pm.delay} frames ahead: live, known {pm.delay} frames late" if pm.delay
             else "") + "), "
          "key points present:")
    print(f"{'frame':>5}  {'posture':<12} " + " ".join(f"{n:>17}" for n in show)
          + "  parts")
    frames_json = []
    def point(p):
        return None if not np.isfinite(p).all() else [round(float(v), 4) for v in p]

    for n, f in enumerate(rep.frames):
        kp, jt = pose["kp"][n], pose["joints"][n]
        cells = []
        for name in show:
            j = PART_NAMES.index(name)
            cells.append(f"{'-':>17}" if not np.isfinite(jt[j]).all() else
                         "{:>5.2f} {:>5.2f} {:>5.2f}".format(*jt[j]))
        print(f"{f.index:>5}  {pose['posture'][n]:<12} " + " ".join(cells)
              + f"  {int(pose['present'][n].sum()):>5}")
        frames_json.append({"frame": f.index, "posture": pose["posture"][n],
                            "keypoints_m": {name: point(kp[j])
                                            for j, name in enumerate(PART_NAMES)},
                            "joints_m": {name: point(jt[j])
                                         for j, name in enumerate(PART_NAMES)}})
    alarms = [rep.frames[k].index for k in pose["alarms"]]
    print("fall alarm: " + (f"fired at frame(s) {alarms}" if alarms else "none"))
    pose["json"] = {"frames": frames_json, "fall_alarm_frames": alarms}
    return pose


def cmd_verilog(args):
    from hw.tops import TOPS, verilog_of
    names = list(TOPS) if args.top == "all" else [args.top]
    for name in names:
        if name not in TOPS:
            raise UsageError(f"unknown top {name!r}; choose from all, {', '.join(TOPS)}")
    params = _params(args, engine=any(TOPS[name].engine for name in names))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for name in names:
        path = out / f"{name}.v"
        path.write_text(verilog_of(name, params, nominal_detect_params(params)))
        print(f"wrote {path} ({TOPS[name].description}, {params.width}x{params.height})")
    return 0


def _inventory(args, params):
    from hw.synth import DEVICES, memory_inventory
    from hw.tops import make_top
    rows = memory_inventory(make_top(args.top, params, nominal_detect_params(params)))
    total = sum(r["dp16kd"] for r in rows)
    have = DEVICES[args.device][4]
    print(f"memories of '{args.top}' at {params.width}x{params.height}, {params.lanes} lane(s) "
          f"(block RAMs estimated, Yosys not run):")
    print(f"{'DP16KD':>6}  {'width':>5} x {'depth':>6}  {'reads':>5}  memory")
    for r in rows:
        print(f"{r['dp16kd']:>6}  {r['width']:>5} x {r['depth']:>6}  {r['read_ports']:>5}  "
              f"{r['path']}")
    groups = {}
    for r in rows:
        key = ".".join(r["path"].split(".")[1:4])
        groups[key] = groups.get(key, 0) + r["dp16kd"]
    print("by stage: " + ", ".join(f"{k} {v}" for k, v in
                                   sorted(groups.items(), key=lambda kv: -kv[1]) if v))
    print(f"total: {total} DP16KD of the {args.device}'s {have}")
    _write_json(args.json, {"top": args.top, "width": params.width, "height": params.height,
                            "lanes": params.lanes, "dp16kd": total, "memories": rows})
    return 0


def _seed_list(text):
    """``--seeds``: ``1,2,3``, ``1-5`` or a mix, distinct integers >= 0."""
    seeds = []
    for part in text.split(","):
        part = part.strip()
        lo, sep, hi = part.partition("-")
        try:
            rng = range(int(lo), int(hi) + 1) if sep else [int(part)]
        except ValueError:
            raise UsageError(f"--seeds takes seeds >= 0 like 1,2,3 or 1-5, not {text!r}") from None
        if sep and int(hi) < int(lo):
            raise UsageError(f"--seeds: empty range {part!r}")
        seeds.extend(rng)
    if len(set(seeds)) != len(seeds):
        raise UsageError(f"--seeds lists a seed twice: {text!r}")
    return seeds


def cmd_synth(args):
    from hw.synth import DEVICES, ROUTERS, TMG_RIPUP, pnr_options_text, synthesize
    from hw.tops import TOPS
    if args.top not in TOPS:
        raise UsageError(f"unknown top {args.top!r}; choose from {', '.join(TOPS)}")
    if args.device not in DEVICES:
        raise UsageError(f"unknown device {args.device!r}; choose from {', '.join(DEVICES)}")
    params = _params(args, engine=TOPS[args.top].engine)
    if args.inventory:
        return _inventory(args, params)
    if args.seed is not None and args.seeds is not None:
        raise UsageError("give --seed N or --seeds LIST, not both")
    if args.seeds is not None:
        seeds = _seed_list(args.seeds)
    else:
        seeds = [1 if args.seed is None else args.seed]
        if seeds[0] < 0:
            raise UsageError(f"--seed must be >= 0, not {seeds[0]}")
    if args.jobs < 1:
        raise UsageError(f"--jobs must be >= 1, not {args.jobs}")
    if args.router not in ROUTERS:
        raise UsageError(f"unknown router {args.router!r}; choose from {', '.join(ROUTERS)}")
    if args.freq <= 0:
        raise UsageError(f"--freq must be > 0 MHz, not {args.freq:g}")
    if args.timeout <= 0:
        raise UsageError(f"--timeout must be > 0 minutes, not {args.timeout:g}")
    if args.min_estimate is not None and args.min_estimate <= 0:
        raise UsageError(f"--min-estimate must be > 0 MHz, not {args.min_estimate:g}")
    if args.timing_weight is not None and args.timing_weight < 0:
        raise UsageError(f"--timing-weight must be >= 0, not {args.timing_weight}")
    r = synthesize(args.top, params, args.device, freq_mhz=args.freq, seeds=seeds,
                   jobs=args.jobs, router=args.router,
                   tmg_ripup=TMG_RIPUP if args.tmg_ripup is None else args.tmg_ripup,
                   timing_weight=args.timing_weight, timeout_s=60 * args.timeout,
                   min_estimate_mhz=args.min_estimate,
                   dp=nominal_detect_params(params))
    if len(r["placements"]) > 1:
        figs = ", ".join(f"seed {q['seed']}: " + (f"{q['fmax_mhz']} MHz" if "error" not in q
                                                  else "did not finish")
                         for q in r["placements"])
        tmg = pnr_options_text(r["tmg_ripup"], r["timing_weight"])
        print(f"placements at a {args.freq:g} MHz target ({args.router}{tmg}): {figs}; "
              f"best: seed {r['seed']}")
    print(f"{r['top']} on {r['device']}: {r['luts']} LUTs ({r['luts_pct']}%), {r['ffs']} FFs, "
          f"{r['brams']} BRAMs ({r['brams_pct']}%), {r['dsps']} DSPs, "
          f"Fmax {r['fmax_mhz']} MHz (seed {r['seed']})")
    h = r.get("headroom")
    if h:
        short = ", ".join(f"{f} MHz {lo}-{hi}" for f, (lo, hi) in h["short_of"].items())
        print(f"timing endpoints too slow (of {h['endpoints'][0]}-{h['endpoints'][1]}; nextpnr's "
              f"slack histogram of this routing, bins of {h['bin_ps']} ps): {short}")
    for f, slow in (r.get("slow") or {}).items():
        stages = ", ".join(f"{k} {n}" for k, n, _ in slow["by_stage"][:6])
        worst = ", ".join(f"{k} {n} ({w} ns)" for k, n, w in slow["by_signal"][:4])
        print(f"  over {1e3 / float(f):.2f} ns ({f} MHz): {slow['endpoints']} endpoints, by "
              f"stage {stages or '-'}; most: {worst or '-'}")
    cached = " (netlist cached)" if r["yosys_cached"] else ""
    print(f"yosys {r['yosys_seconds']} s{cached}, nextpnr {r['nextpnr_seconds']} s; reports in "
          f"{r['report_dir']}")
    _write_json(args.json, r)
    return 0


def cmd_bitstream(args):
    from golden.chip import ChipConfig
    from hw.bitstream import BOARDS, build_bitstream
    from hw.board import CLOCK_HZ
    if args.board not in BOARDS:
        raise UsageError(f"unknown board {args.board!r}; choose from {', '.join(BOARDS)}")
    if args.baud < 1 or CLOCK_HZ % args.baud or CLOCK_HZ // args.baud < 4:
        raise UsageError(f"--baud must divide the board's {CLOCK_HZ} Hz clock into >= 4 clocks "
                         f"per bit (e.g. 1000000, 500000, 250000)")
    params = _params(args)
    tables = None
    if args.model is not None:
        from golden.features import nominal_focal
        tables = _load_model(args.model).tables(*nominal_focal(params), params)
    cfg = ChipConfig(params, nominal_detect_params(params), tables)
    r = build_bitstream(args.board, args.out, cfg, baud=args.baud, seed=args.seed)
    print(f"{r['bitstream']}: {r['luts']} LUTs, {r['ffs']} FFs, {r['brams']} of "
          f"{r['brams_total']} BRAMs, {r['dsps']} DSPs; Fmax {r['fmax_mhz']} MHz (clock "
          f"{r['clock_mhz']:g} MHz: timing {'met' if r['timing_met'] else 'NOT met'}); "
          f"{r['seconds']} s")
    print(f"serial link: {r['baud']} baud 8N1 on the FTDI port (protocol: hw/board.py); "
          f"load with: openFPGALoader -b ulx3s {r['bitstream']}")
    _write_json(args.json, r)
    return 0 if r["timing_met"] else 1


def cmd_soak(args):
    from .soak import run_soak
    params = _params(args)
    if args.frames < 1 or args.chunk < 1:
        raise UsageError("--frames and --chunk must be >= 1")
    for name in ("in_gap", "out_stall", "bad", "resets"):
        if not 0 <= getattr(args, name) < 1:
            raise UsageError(f"--{name.replace('_', '-')} is a probability in [0, 1)")
    scenes = None
    if params.width == 176 and params.height == 144 and not args.standin:
        from .dataset import load_clip
        from .standin import standin_clip
        demo = load_clip(demo_clip()).depth[:24]
        scenes = list(demo) + list(standin_clip(8, params.width, params.height,
                                                seed=args.seed + 1))
        print(f"scenes: the demo clip's first {len(demo)} frames and 8 stand-in frames, cycled")
    r = run_soak(args.frames, params=params, scenes=scenes, seed=args.seed, chunk=args.chunk,
                 in_gap=args.in_gap, out_stall=args.out_stall, sum_stall=args.out_stall,
                 bad=args.bad, resets=args.resets)
    inj = ", ".join(f"{k} {v}" for k, v in r["injected"].items())
    print(f"soak: {r['frames_sent']} frames of {r['width']}x{r['height']} ({inj}; "
          f"{r['resets']} resets mid-frame), stalls in {args.in_gap} / out {args.out_stall}")
    print(f"  {r['frames_checked']} frames compared with golden: {r['mismatches']} mismatches "
          f"({', '.join(f'{k} {v}' for k, v in r['mismatches_by_stage'].items())}); "
          f"{r['flags_seen']} with error flags, all as golden says")
    print(f"  {r['frames_lost_at_reset']} frames lost in flight at resets (at most "
          f"{r['max_lost_at_reset']} per reset); no hang")
    hr = [c["harness_max_rss_mb"] for c in r["chunks"]]
    print(f"  memory: harness peak {min(hr)}-{max(hr)} MB per {args.chunk}-frame chunk "
          f"({'stable' if r['memory_stable'] else 'NOT stable'}), host resident memory "
          f"changed by {r['host_rss_growth_mb']:+} MB after warm-up; {r['cycles']} cycles in "
          f"{r['seconds']} s")
    for f in r["failures"]:
        print(f"  MISMATCH chunk {f['chunk']} segment {f['segment']} frame {f['frame']}: "
              f"{f['fields']}")
    print("RESULT: " + ("passed" if r["passed"] else "FAILED"))
    _write_json(args.json, r)
    return 0 if r["passed"] else 1


def _detect_overrides(pairs):
    """``--set NAME=VALUE`` pairs -> DetectParams fields with the field's type."""
    from dataclasses import fields

    from golden.params import DETECT_DEFAULT, DetectParams
    types = {f.name: type(getattr(DETECT_DEFAULT, f.name)) for f in fields(DetectParams)}
    out = {}
    for pair in pairs:
        name, eq, value = pair.partition("=")
        name = name.strip()
        tables = ("floor", "tall")      # per clip, from its camera mounting
        if not eq or name not in types or name in tables:
            raise UsageError(f"--set {pair!r}: expected NAME=VALUE with NAME one of "
                             f"{', '.join(n for n in types if n not in tables)}")
        kind = types[name]
        if kind is bool:
            if value.lower() not in ("true", "false", "1", "0", "yes", "no", "on", "off"):
                raise UsageError(f"--set {pair!r}: {name} takes true or false")
            out[name] = value.lower() in ("true", "1", "yes", "on")
        elif kind is int:
            try:
                out[name] = int(value)
            except ValueError:
                raise UsageError(f"--set {pair!r}: {name} takes an integer") from None
        else:
            out[name] = value
    return out


def _training_clips(data, held=()):
    """``(clips, motion)``: the training split of every folder in ``data`` (``--data DIR
    [DIR ...]``) without the clips that perform a motion in ``held``, one
    :class:`sim.evaluate.ClipSet`, and the motion (``sim.joints.motion_of``) of every
    training clip, ``{path: motion}``, each clip's header read once for it."""
    from .dataset import clip_header
    from .evaluate import ClipSet, clip_paths
    from .joints import motion_of
    paths = [p for d in data for p in clip_paths(d, "train").paths]
    motion = {p: motion_of(clip_header(p)[0]) for p in paths}
    held = set(held)
    return ClipSet([p for p in paths if motion[p] not in held]), motion


def _unseen_motion_clips(args, what):
    """``(clips, held, motion)``: the training clips of ``args.data`` minus those whose mocap
    motion is in any of their test splits (``held``), so that every test split holds motions
    the model never saw (``--all-motions`` keeps them all, how the models before session 23
    were trained), and every training clip's motion."""
    from .joints import test_motions
    held = [] if args.all_motions else test_motions(args.data)
    clips, motion = _training_clips(args.data, held)
    if not len(clips):
        raise UsageError("no training clip left once the test splits' motions are held out "
                         "(--all-motions keeps them)")
    if held:
        print(f"train {what}: {len(clips)} training clip(s); {len(motion) - len(clips)} more "
              f"perform a mocap motion of a test split ({', '.join(held)}) and are left out "
              "(--all-motions keeps them)")
    return clips, held, motion


def _hidden(args):
    """The joint perceptron's hidden layer widths, ``--hidden N,N`` (default ``HIDDEN``)."""
    from .joints import HIDDEN
    try:
        return HIDDEN if args.hidden is None else tuple(int(v) for v in args.hidden.split(","))
    except ValueError:
        raise UsageError(f"--hidden {args.hidden!r}: give widths like 256,128") from None


def _cross_fit_settings(args):
    """``(hidden, epochs)`` of ``train --task posture --joints``'s two joint perceptrons."""
    from .joints import CROSS_FIT_EPOCHS
    hidden = _hidden(args)
    epochs = CROSS_FIT_EPOCHS if args.epochs is None else args.epochs
    if not hidden or min(hidden) < 1 or epochs < 1:
        raise UsageError("--hidden widths and --epochs must be >= 1")
    return hidden, epochs


def _train_posture(args):
    from .pose_eval import clip_poses, posture_data
    from .posture import MAX_DELAY, train_posture
    if args.trees < 1 or args.max_depth < 0 or args.min_leaf < 1:
        raise UsageError("--trees and --min-leaf must be >= 1, --max-depth >= 0 (0: no limit)")
    if args.iterations < 1 or not args.rate > 0 or args.max_leaves < 2:
        raise UsageError("--iterations must be >= 1, --rate > 0, --max-leaves >= 2")
    if not 0 <= args.delay <= MAX_DELAY:
        raise UsageError(f"--delay must be 0 to {MAX_DELAY} frames, not {args.delay}")
    if Path(args.out).suffix.lower() != ".npz":
        raise UsageError(f"--out {args.out}: a posture model is an NPZ file (give P.npz)")
    hidden, epochs = _cross_fit_settings(args) if args.joints else (None, None)
    model = _parts_model(args.model)
    clips, held, _ = _unseen_motion_clips(args, "posture")
    items = clip_poses(clips, model, progress=True)
    joints = record = None
    if args.joints:
        from .joints import cross_fit
        if len(items) < 2:
            raise UsageError("--joints cross-fits two joint models: it needs at least two "
                             "training clips")
        t = time.time()
        joints, half = cross_fit(items, hidden=hidden, epochs=epochs, seed=args.seed,
                                 log=lambda line: print(line, flush=True))
        record = {"cross_fit": 2, "hidden": list(hidden), "epochs": epochs, "mirror": True,
                  "seed": args.seed + 1, "first_half_clips": int(half.sum()),
                  "seconds": round(time.time() - t, 1)}
    X, y = posture_data(items, joints, args.delay, args.mask)
    t = time.time()
    try:
        pm = train_posture(X, y, trees=args.trees, max_depth=args.max_depth,
                           min_leaf=args.min_leaf, seed=args.seed,
                           kind="boosting" if args.boosting else "forest",
                           iterations=args.iterations, rate=args.rate, leaves=args.max_leaves,
                           delay=args.delay)
    except ValueError as e:
        raise UsageError(str(e)) from None
    pm.training.update({"data": [str(d) for d in args.data], "held_out_motions": held,
                        "parts_model": str(args.model or "shipped"), "clips": len(clips),
                        "nodes": pm.nodes, "fit_seconds": round(time.time() - t, 1)})
    if record:
        pm.training["joints"] = record
    path = pm.save(args.out)
    kind = ("one tree" if pm.trees == 1 else f"a forest of {pm.trees} trees"
            if pm.kind == "forest" else f"{pm.trees} boosted trees ({args.iterations} rounds)")
    if pm.delay:
        kind += f", {pm.delay} frames of look-ahead"
    print(f"wrote {path}: posture model, {kind}, {pm.nodes} nodes ({pm.leaves} leaves), from "
          f"{len(X)} frames of {len(clips)} training clip(s), fitted in "
          f"{pm.training['fit_seconds']} s")
    _write_json(args.json, {"model": str(path), "training": pm.training})
    return 0


def _combine_joints(args):
    from .joints import JointEnsemble, JointModel, JointModelError
    if args.data:
        raise UsageError("--combine trains nothing: leave out --data")
    if len(args.combine) < 2:
        raise UsageError("--combine needs two or more joint models")
    if Path(args.out).suffix.lower() != ".npz":
        raise UsageError(f"--out {args.out}: a joint model is an NPZ file (give J.npz)")
    try:
        ens = JointEnsemble([JointModel.load(m) for m in args.combine])
    except JointModelError as e:
        raise UsageError(str(e)) from None
    path = ens.save(args.out)
    print(f"wrote {path}: joint model averaging {len(ens.members)} perceptrons ("
          + ", ".join(f"{'x'.join(map(str, m.training.get('hidden', ['?'])))}"
                      f"{' with mirror images' if m.mirror else ''}" for m in ens.members)
          + f") from {', '.join(args.combine)}")
    _write_json(args.json, {"model": str(path), "training": ens.training})
    return 0


def _train_joints(args):
    from .joints import LAG, train_joints
    from .pose_eval import clip_poses
    hidden = _hidden(args)
    lag = LAG if args.lag is None else args.lag
    if not hidden or min(hidden) < 1 or lag < 0:
        raise UsageError("--hidden widths must be >= 1 and --lag >= 0")
    if not args.alpha > 0:
        raise UsageError("--alpha must be > 0")
    if args.epochs is not None and args.epochs < 1:
        raise UsageError("--epochs must be >= 1")
    model = _parts_model(args.model)
    clips, held, motion = _unseen_motion_clips(args, "joints")
    t = time.time()
    items = clip_poses(clips, model, progress=True)
    jm = train_joints(items, hidden=hidden, lag=lag, seed=args.seed, alpha=args.alpha,
                      mirror=args.mirror, epochs=args.epochs,
                      log=lambda line: print(line, flush=True))
    jm.training.update({"data": [str(d) for d in args.data], "clips": len(clips),
                        "parts_model": str(args.model or "shipped"),
                        "held_out_motions": held,
                        "motions": sorted({motion[p] for p in clips.paths}),
                        "seconds": round(time.time() - t, 1)})
    path = jm.save(args.out)
    print(f"wrote {path}: joint model {'x'.join(map(str, hidden))}, lag {lag}, "
          f"{'with' if jm.mirror else 'without'} mirror images, from "
          f"{jm.training['frames']} frames of {len(clips)} training clip(s), "
          f"{jm.training['iterations']} epochs, {jm.training['seconds']} s")
    _write_json(args.json, {"model": str(path), "training": jm.training})
    return 0


def _parts_model(path):
    from golden.tree import Model, ModelError
    try:
        return Model.load(path)
    except ModelError as e:
        raise UsageError(str(e)) from None


#: ``train``'s options that only some of its kinds of training read: option -> (its flag,
#: the kinds that read it). A kind is the task, ``posture --joints`` or ``joints --combine``.
_TRAIN_OPTIONS = {
    "layers": ("--layers", ("parts",)),
    "per_frame": ("--per-frame", ("parts",)),
    "model": ("--model", ("posture", "posture --joints", "joints")),
    "trees": ("--trees", ("posture", "posture --joints")),
    "max_depth": ("--max-depth", ("posture", "posture --joints")),
    "min_leaf": ("--min-leaf", ("posture", "posture --joints")),
    "hidden": ("--hidden", ("joints", "posture --joints")),
    "epochs": ("--epochs", ("joints", "posture --joints")),
    "iterations": ("--iterations", ("posture", "posture --joints")),
    "rate": ("--rate", ("posture", "posture --joints")),
    "max_leaves": ("--max-leaves", ("posture", "posture --joints")),
    "delay": ("--delay", ("posture", "posture --joints")),
    "lag": ("--lag", ("joints",)),
    "alpha": ("--alpha", ("joints",)),
    "mirror": ("--mirror/--no-mirror", ("joints",)),
}


def _train_options(args):
    """Refuse an option the chosen training would ignore (bad usage, not silently dropped),
    then fill in the defaults of the options left out."""
    from .joints import ALPHA, MIRROR
    from .posture import (
        BOOST_ITERATIONS,
        BOOST_LEAVES,
        BOOST_RATE,
        POSTURE_DEPTH,
        POSTURE_MIN_LEAF,
        POSTURE_TREES,
    )
    if args.combine is not None and args.task != "joints":
        raise UsageError("--combine combines joint models: give it with --task joints")
    if args.joints and args.task != "posture":
        raise UsageError("--joints gives the posture model the joints: give it with --task "
                         "posture")
    if args.task == "posture" and not args.joints and (args.hidden is not None
                                                        or args.epochs is not None):
        raise UsageError("--hidden and --epochs shape the joint perceptrons of a posture "
                         "model: give them with --joints")
    if args.boosting and args.task != "posture":
        raise UsageError("--boosting trains boosted posture trees: give it with --task posture")
    if args.mask and (args.task != "posture" or not args.joints or not args.boosting):
        raise UsageError("--mask gives boosted posture trees on the joints the person mask's "
                         "top: give it with --task posture --joints --boosting")
    if args.boosting and args.trees is not None:
        raise UsageError("--trees is the forest's: boosted trees grow --iterations rounds")
    given = [f for f, name in (("--iterations", "iterations"), ("--rate", "rate"),
                               ("--max-leaves", "max_leaves")) if getattr(args, name) is not None]
    if given and args.task == "posture" and not args.boosting:
        raise UsageError(f"{', '.join(given)} shape boosted posture trees: give them with "
                         "--boosting")
    kind = {("posture", True): "posture --joints"}.get((args.task, args.joints), args.task)
    if args.task == "joints" and args.combine is not None:
        kind = "joints --combine"
    for name, (flag, kinds) in _TRAIN_OPTIONS.items():
        if getattr(args, name) is not None and kind not in kinds:
            readers = [k for k in kinds if k.split()[0] == k or k.split()[0] not in kinds]
            raise UsageError(f"{flag} is for train --task {' or --task '.join(readers)}; "
                             f"--task {kind} would ignore it: leave it out")
    defaults = {"layers": 6, "per_frame": 300, "trees": POSTURE_TREES,
                "max_depth": POSTURE_DEPTH, "min_leaf": POSTURE_MIN_LEAF, "alpha": ALPHA,
                "mirror": MIRROR, "iterations": BOOST_ITERATIONS, "rate": BOOST_RATE,
                "max_leaves": BOOST_LEAVES, "delay": 0}
    for name, value in defaults.items():
        if getattr(args, name) is None:
            setattr(args, name, value)


def cmd_train(args):
    from tqdm import tqdm

    from golden.tree import MAX_LAYERS

    from .parts_eval import part_frames, train_model
    _train_options(args)
    if args.task == "joints" and args.combine is not None:
        return _combine_joints(args)
    if not args.data:
        raise UsageError("train needs --data DIR [DIR ...]")
    if args.task == "posture":
        return _train_posture(args)
    if args.task == "joints":
        return _train_joints(args)
    if not 1 <= args.layers <= MAX_LAYERS:
        raise UsageError(f"--layers must be 1..{MAX_LAYERS}, not {args.layers}")
    if args.per_frame < 1:
        raise UsageError("--per-frame must be >= 1")
    clips, held, _ = _unseen_motion_clips(args, "parts")
    frames = part_frames(clips, progress=True)
    print(f"train: {len(frames)} frames of {len(clips)} training clip(s) from "
          f"{', '.join(map(str, args.data))}")
    bar = tqdm(total=args.layers, desc="layers", unit="layer")
    model = train_model(frames, layers=args.layers, seed=args.seed, per_frame=args.per_frame,
                        log=tqdm.write, progress=lambda k, n: bar.update(1))
    bar.close()
    model.training["data"] = str(args.data[0]) if len(args.data) == 1 else [
        str(d) for d in args.data]
    model.training["held_out_motions"] = held
    path = model.save(args.out)
    tr = model.training
    print(f"wrote {path}: {model.n_layers} layers, {4 ** model.n_layers} leaves "
          f"({tr['leaves_empty']} empty, given their parent's class), {tr['pixels']} training "
          f"pixels, {tr['seconds']} s")
    _write_json(args.json, {"model": str(path), "training": tr})
    return 0


def _tree_training(model, args):
    """``(folders, per_frame, seed, held)`` of the pixels the tree was trained on, for the
    forest baseline and Fig. 7: ``--train-data`` if given, else the folders the model file
    records when they are all here, else ``--data``'s training split (with a note); ``held``
    are the motions whose clips the training left out, as the model file records them."""
    from .parts_eval import TRAIN_PER_FRAME
    tr = model.training or {}
    per_frame, seed = int(tr.get("per_frame", TRAIN_PER_FRAME)), int(tr.get("seed", 0))
    held = [str(m) for m in tr.get("held_out_motions") or ()]
    if args.train_data:
        return [Path(d) for d in args.train_data], per_frame, seed, held
    rec = tr.get("data")
    rec = [rec] if isinstance(rec, str) else list(rec or [])
    if rec and all(Path(d).is_dir() for d in rec):
        return [Path(d) for d in rec], per_frame, seed, held
    print(f"note: the model's training data ({', '.join(rec) or 'not recorded'}) is not here; "
          f"the baseline and Fig. 7 use the training split of {args.data} (--train-data DIR "
          "to choose)")
    return [Path(args.data)], per_frame, seed, held


def _eval_parts(args):
    from .evaluate import clip_paths
    from .parts_eval import layer_sweep, part_frames, parts_eval, plots
    model = _parts_model(args.model)
    split = None if args.split == "all" else args.split
    test = part_frames(clip_paths(args.data, split), roi=args.roi, progress=True)
    need_train = args.baseline or args.plots
    train = pixels = None
    if need_train:
        folders, per_frame, seed, held = _tree_training(model, args)
        train = part_frames(_training_clips(folders, held)[0], progress=True)
        pixels = {"data": [str(d) for d in folders], "per_frame": per_frame, "seed": seed,
                  "held_out_motions": held}
        print(f"baseline / Fig. 7 training pixels: the training split of "
              f"{', '.join(pixels['data'])}, {per_frame} a frame, seed {seed}"
              + (f", without the clips of {len(held)} test motion(s)" if held else ""))
    print(f"eval parts: {len(test)} frames of split {args.split} from {args.data}, model "
          f"{args.model or 'shipped'} ({model.n_layers} layers), ROI {args.roi}")
    res = parts_eval(train, test, model, baseline=args.baseline,
                     **({k: pixels[k] for k in ("per_frame", "seed")} if pixels else {}))
    res.update({"task": "parts", "split": args.split, "data": str(args.data), "roi": args.roi,
                "model": str(args.model or "shipped")})
    if pixels:
        res["training_pixels"] = pixels
    print(f"mean per-part accuracy {res['mean']} (pixel accuracy {res['pixel_accuracy']}, "
          f"{res['pixels']} pixels)" + (f"; forest baseline {res['baseline']['mean']}"
                                        if "baseline" in res else ""))
    for name, acc in res["per_part"].items():
        b = f"  forest {res['baseline']['per_part'][name]}" if "baseline" in res else ""
        print(f"  {name:>10}: {acc}{b}")
    if args.plots:
        res["layer_sweep"] = layer_sweep(train, test, model, seed=pixels["seed"],
                                         per_frame=pixels["per_frame"])
        for p in plots(args.plots, res["layer_sweep"], res):
            print(f"wrote {p}")
    return res


def _eval_detection(args):
    from golden.params import DEFAULT, DETECT_DEFAULT

    from .evaluate import clip_paths, detection_eval
    split = None if args.split == "all" else args.split
    try:
        dp = DETECT_DEFAULT.replace(**_detect_overrides(args.set))
    except (TypeError, ValueError) as e:
        raise UsageError(f"--set: {e}") from None
    clips = clip_paths(args.data, split)
    print(f"eval detection: {len(clips)} clip(s) of split {args.split} from {args.data}")
    res = detection_eval(clips, DEFAULT, dp, floor=not args.no_floor, progress=True)
    res["task"] = "detection"
    res["split"] = args.split
    res["data"] = str(args.data)
    px, fr = res["pixel"], res["frame"]
    print(f"pixel: precision {px['precision']} recall {px['recall']} F1 {px['f1']}; frame "
          f"(IoU >= 0.5): precision {fr['precision']} recall {fr['recall']}; "
          f"{res['frames']} frames scored, {res['warmup_frames']} warm-up")
    for name, c in res["conditions"].items():
        print(f"  {name:>16}: pixel P {c['pixel']['precision']} R {c['pixel']['recall']}, "
              f"frame P {c['frame']['precision']} R {c['frame']['recall']} "
              f"({c['frames']} frames)")
    return res


def _eval_pose(args, tasks):
    """``--task joints`` / ``posture``: key points of every frame of the clips (lead-in too:
    the fall alarm needs it), scored on the scored frames."""
    from .evaluate import clip_paths
    from .joints import JointModel, JointModelError
    from .pose_eval import clip_poses, joints_eval, posture_eval, with_joints
    from .posture import PostureModel, PostureModelError
    model = _parts_model(args.model)
    pmodel = jmodel = None
    motions_of = getattr(args, "motions_of", None)
    if "joints" in tasks:
        try:
            jmodel = JointModel.load(args.joint_model)
        except JointModelError as e:
            raise UsageError(str(e)) from None
        trained = _trained_motions(motions_of) if motions_of else None
    if "posture" in tasks:
        try:
            pmodel = PostureModel.load(args.posture_model)
            if pmodel.reads_joints and jmodel is None:
                jmodel = JointModel.load(args.joint_model)
        except (PostureModelError, JointModelError) as e:
            raise UsageError(str(e)) from None
    split = None if args.split == "all" else args.split
    clips = clip_paths(args.data, split)
    print(f"eval {'+'.join(tasks)}: {len(clips)} clip(s) of split {args.split} from "
          f"{args.data}, ROI {args.roi}, {args.labels} part labels")
    items = clip_poses(clips, model, roi=args.roi, progress=True, labels=args.labels)
    out = {}
    common = {"split": args.split, "data": str(args.data), "roi": args.roi,
              "labels": args.labels,
              "model": str(args.model or "shipped")}
    if "joints" in tasks:
        with_joints(items, jmodel)
        r = joints_eval(items, "joints")
        k = joints_eval(items, "kp")
        out["joints"] = {"task": "joints", **r, **common,
                         "joint_model": str(args.joint_model or "shipped"),
                         "key_points": {f: k[f] for f in (
                             "map_10cm", "accuracy_10cm", "mean_error_m", "coverage",
                             "per_joint", "per_joint_map")},
                         "by_motion": _joints_by_motion(items, jmodel, trained),
                         "by_motion_of": ([str(m) for m in motions_of] if motions_of
                                          else str(args.joint_model or "shipped"))}
        for what, f in (("joints", r), ("key points", k)):
            print(f"{what}: mAP@10cm {f['map_10cm']} (fraction within 10 cm "
                  f"{f['accuracy_10cm']}), mean error {f['mean_error_m']} m over "
                  f"{f['visible_joints']} visible joints of {f['frames']} frames (coverage "
                  f"{f['coverage']})")
        for name, e in r["per_joint"].items():
            print(f"  {name:>10}: {e} m, AP {r['per_joint_map'][name]} (key point "
                  f"{k['per_joint'][name]} m, AP {k['per_joint_map'][name]})")
        for group, g in out["joints"]["by_motion"].items():
            print(f"  {group}: {g['clips']} clip(s), joints mAP@10cm {g['map_10cm']}, mean "
                  f"error {g['mean_error_m']} m (key points {g['key_points_map_10cm']}, "
                  f"{g['key_points_mean_error_m']} m)")
    if "posture" in tasks:
        r = posture_eval(items, pmodel, jmodel=jmodel)
        out["posture"] = {"task": "posture", **r, **common,
                          "posture_model": str(args.posture_model or "shipped"),
                          "joint_model": (str(args.joint_model or "shipped")
                                          if pmodel.reads_joints else None)}
        f = r["fall"]
        print(f"posture: accuracy {r['accuracy']} over {r['frames']} frames "
              f"({r['accuracy_seen']} over the {r['frames_seen']} where the person is seen); "
              "fall alarm: "
              f"{f['detected']}/{f['fall_clips']} falls, {f['false_alarms']} false alarm(s) "
              f"in {f['non_fall_hours']} h of other clips ({f['false_alarms_per_hour']} per h)")
        if f["starts_mid_fall"]:
            print(f"  {len(f['starts_mid_fall'])} fall clip(s) start mid-fall (their first frame "
                  f"is falling: {', '.join(f['starts_mid_fall'])}); recall over the others "
                  f"{f['recall_onset_seen']}")
        for name, a in r["per_class"].items():
            print(f"  {name:>12}: {a}")
    return out


def _trained_motions(paths):
    """Every motion the joint models in ``paths`` (``eval --motions-of``) trained on, so
    that two models can be scored on the same groups of clips; a model file that does not
    record its motions (before session 23) cannot say which clips it saw."""
    from .joints import JointModel, JointModelError
    out = set()
    for path in paths:
        try:
            tr = JointModel.load(path).training
        except JointModelError as e:
            raise UsageError(f"--motions-of: {e}") from None
        members = tr.get("members", [tr])
        if any("motions" not in m for m in members):
            raise UsageError(f"--motions-of: joint model {path} does not record the motions it "
                             "trained on")
        out |= {str(v) for m in members for v in m["motions"]}
    return out


def _joints_by_motion(items, jmodel, trained=None):
    """The joints figures by the motion the clips perform: ``procedural`` (the renderer's own,
    new parameters in every clip), ``mocap_unseen`` (a BVH motion the joint model was not
    trained on), ``unseen_motions`` (those two together), ``mocap_seen`` (one it was, by
    another body in another scene: a pose prior may remember it), ``other``. ``trained``: the
    motions counted as seen instead of the model's own (``eval --motions-of``)."""
    from .pose_eval import joints_eval
    if trained is None:
        trained = set(jmodel.training.get("motions", ()))
    groups = {}
    for clip, pose in items:
        m = clip.motion
        g = m if m in ("procedural", "other") else (
            "mocap_seen" if m in trained else "mocap_unseen")
        groups.setdefault(g, []).append((clip, pose))
    groups["unseen_motions"] = groups.get("procedural", []) + groups.get("mocap_unseen", [])
    out = {}
    for g in ("procedural", "mocap_unseen", "unseen_motions", "mocap_seen", "other"):
        if groups.get(g):
            r, k = joints_eval(groups[g], "joints"), joints_eval(groups[g], "kp")
            out[g] = {"clips": len(groups[g]), "frames": r["frames"],
                      **{f: r[f] for f in ("map_10cm", "accuracy_10cm", "mean_error_m")},
                      **{f"key_points_{f}": k[f] for f in ("map_10cm", "mean_error_m")}}
    return out


def cmd_eval(args):
    if args.motions_of:
        if args.task not in ("joints", "all"):
            raise UsageError("--motions-of groups the joints figures: it needs --task joints "
                             "or all")
        _trained_motions(args.motions_of)          # a bad file fails before the long work
    if args.task == "parts":
        res = _eval_parts(args)
        _write_json(args.json, res)
        return 0
    if args.task == "detection":
        _write_json(args.json, _eval_detection(args))
        return 0
    if args.task in ("joints", "posture"):
        res = _eval_pose(args, (args.task,))[args.task]
        _write_json(args.json, res)
        return 0
    # all
    res = {"detection": _eval_detection(args), "parts": _eval_parts(args)}
    res.update(_eval_pose(args, ("joints", "posture")))
    _write_json(args.json, res)
    return 0


def cmd_bench(args):
    from .bench import markdown, run_bench
    if args.train_data is not None and not Path(args.train_data).is_dir():
        raise UsageError(f"--train-data {args.train_data}: no such folder")
    res = run_bench(frames=args.frames, log=print, synth_json=args.synth_json,
                    train_data=args.train_data)
    table = markdown(res)
    print("\n" + table)
    _write_json(args.json, res)
    if args.markdown:
        Path(args.markdown).parent.mkdir(parents=True, exist_ok=True)
        Path(args.markdown).write_text(table)
        print(f"wrote {args.markdown}")
    return 0


def _geometry(p):
    p.add_argument("--width", type=int, default=None, help="frame width (default 176)")
    p.add_argument("--height", type=int, default=None, help="frame height (default 144)")
    p.add_argument("--lanes", type=int, default=None, choices=(1, 2, 4),
                   help="pixels the engine updates per clock (default 4 where the width is a "
                   "multiple of 4 and at least 44, as at 176x144; else 2)")


def build_parser():
    from .joints import ALPHA, HIDDEN, MIRROR
    from .posture import (
        BOOST_ITERATIONS,
        BOOST_LEAVES,
        BOOST_RATE,
        POSTURE_DEPTH,
        POSTURE_MIN_LEAF,
        POSTURE_TREES,
    )
    ap = argparse.ArgumentParser(
        prog="pcnnpose",
        description="PCNN depth-camera posture accelerator: simulate, build, render, bench.")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("sim", help="stream frames through the hardware and compare with golden")
    p.add_argument("--clip", default=None, help="clip (.npz or PNG folder); default: the "
                   "rendered demo clip (build/demo/clip_000.npz)")
    p.add_argument("--standin", action="store_true", help="use the built-in stand-in scene "
                   "instead of a clip (also the default for non-default --width/--height)")
    p.add_argument("--frames", type=int, default=4, help="frames to simulate (default 4)")
    p.add_argument("--stages", default="pcnn,detect,parts", help="comma-separated stages: "
                   "pcnn; pcnn,detect; or pcnn,detect,parts (default: the whole pipeline built "
                   "so far)")
    p.add_argument("--model", default=None, help="body-part tree model file (pcnnpose train); "
                   "default: the shipped golden/models/parts.json")
    p.add_argument("--simulator", choices=["verilator", "icarus", "amaranth"], default="verilator",
                   help="verilator (fast), icarus or amaranth (small frames)")
    _geometry(p)
    p.add_argument("--json", default=None, help="write the figures as JSON")
    p.add_argument("--images", default=None, help="write PNGs of depth, segments and the "
                   "person mask here")
    p.add_argument("--waves", default=None, help="dump a waveform of the run: FILE.fst (Verilator) "
                   "or FILE.vcd (Verilator or Amaranth)")
    p.add_argument("--waves-frame", type=int, default=None, help="with --waves: only this "
                   "frame, from its first pixel in to its summary out (Verilator)")
    p.add_argument("--in-gap", type=float, default=0.0, help="probability of an input gap "
                   "per cycle (default 0)")
    p.add_argument("--out-stall", type=float, default=0.0, help="probability of output "
                   "backpressure per cycle (default 0)")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_sim)

    p = sub.add_parser("verilog", help="write Verilog of a top-level design")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--top", default="all", help="top name or 'all' (default)")
    _geometry(p)
    p.set_defaults(func=cmd_verilog)

    p = sub.add_parser("synth", help="synthesise and place a top for an ECP5 (YoWASP)")
    p.add_argument("--top", default="pcnn")
    p.add_argument("--device", default="LFE5U-85F")
    p.add_argument("--freq", type=float, default=100, help="target clock, MHz (default 100)")
    p.add_argument("--seed", type=int, default=None,
                   help="nextpnr's placement seed (default 1)")
    p.add_argument("--seeds", default=None, metavar="LIST",
                   help="place and route at each of these seeds (e.g. 1,2,3 or 1-5) from one "
                   "Yosys netlist and report the best: one seed's Fmax can be 15 MHz off "
                   "another's (docs/chip.md 6)")
    p.add_argument("--jobs", type=int, default=1,
                   help="placements run at once with --seeds (default 1; each takes a core)")
    p.add_argument("--timeout", type=float, default=90, metavar="MIN",
                   help="stop a placement after this many minutes (default 90: router2 can "
                   "diverge and route for ever; the chip's placements that route take 10-13 "
                   "min here); with --seeds the other seeds go on")
    p.add_argument("--min-estimate", type=float, default=None, metavar="MHZ",
                   help="stop a placement right after placing when nextpnr's estimate (its "
                   "log's first Max frequency line) is under MHZ, and go on with the next seed "
                   "(at 84-87 MHz no placement of the chip estimated under 70 finished routing, "
                   "docs/chip.md 6)")
    p.add_argument("--router", default="router2",
                   help="nextpnr's router, router1 or router2 (default router2: it routes the "
                   "whole chip at 70 MHz "
                   "in 7 min, where router1, nextpnr's own default, did not converge in 40)")
    p.add_argument("--tmg-ripup", action=argparse.BooleanOptionalAction, default=None,
                   help="nextpnr's timing-driven rip-up while routing (default off): +0.2 to "
                   "+1.4 MHz on the chip's placements at the same target, and it routes further "
                   "at a higher one (86.59 MHz at an 86 MHz target), but at a target out of "
                   "reach it may route until --timeout "
                   "(docs/chip.md 6)")
    p.add_argument("--timing-weight", type=int, default=None, metavar="N",
                   help="the placer's timing weight (nextpnr's --placer-heap-timingweight; "
                   "default: nextpnr's, 10). At 40 four of ten of the chip's placements "
                   "estimated over 70 MHz, against two of twelve at 10, and each placed in 2/3 "
                   "of the time (docs/chip.md 6)")
    p.add_argument("--inventory", action="store_true", help="list the top's memories and the "
                   "block RAMs each takes (an estimate; no Yosys run)")
    _geometry(p)
    p.add_argument("--json", default=None)
    p.set_defaults(func=cmd_synth)

    p = sub.add_parser("bitstream", help="build a bitstream of the whole chip behind a serial "
                       "port for a board (amaranth-boards + YoWASP)")
    p.add_argument("--board", default="ulx3s-85f", help="ulx3s-85f (default), ulx3s-45f, ...")
    p.add_argument("--out", required=True, help="build folder (the .bit, reports, "
                   "bitstream.json)")
    p.add_argument("--baud", type=int, default=1_000_000, help="serial rate (default 1000000)")
    p.add_argument("--model", default=None, help="body-part tree model file (default: shipped)")
    p.add_argument("--seed", type=int, default=1, help="nextpnr placement seed (default 1)")
    _geometry(p)
    p.add_argument("--json", default=None)
    p.set_defaults(func=cmd_bitstream)

    p = sub.add_parser("soak", help="a long co-simulation of the whole chip with stalls, "
                       "malformed frames and resets mid-frame, checked against golden")
    p.add_argument("--frames", type=int, default=1000, help="frames to send (default 1000)")
    p.add_argument("--chunk", type=int, default=250, help="frames per simulator run "
                   "(default 250; memory is compared across chunks)")
    p.add_argument("--bad", type=float, default=0.08, help="probability of a malformed frame "
                   "(default 0.08)")
    p.add_argument("--resets", type=float, default=0.03, help="probability of a reset inside "
                   "a frame (default 0.03)")
    p.add_argument("--in-gap", type=float, default=0.2)
    p.add_argument("--out-stall", type=float, default=0.3, help="output and summary "
                   "backpressure probability (default 0.3)")
    p.add_argument("--standin", action="store_true", help="stand-in scenes only (default at "
                   "176x144: the demo clip and stand-in frames)")
    p.add_argument("--seed", type=int, default=0)
    _geometry(p)
    p.add_argument("--json", default=None)
    p.set_defaults(func=cmd_soak)

    p = sub.add_parser("eval", help="measure accuracy on rendered clips with ground truth")
    p.add_argument("--task", required=True,
                   choices=["detection", "parts", "joints", "posture", "all"],
                   help="detection: person mask precision/recall (docs/detection.md); parts: "
                   "per-part pixel accuracy and confusion (docs/parts.md); joints: 3D key-point "
                   "error and mAP@10cm; posture: posture accuracy and the fall alarm "
                   "(docs/keypoints.md); all: every task, one JSON object per task")
    p.add_argument("--data", required=True, help="folder of clips (pcnnpose render) or one clip")
    p.add_argument("--split", default="test", help="clips of this split only: test "
                   "(default, held-out subjects), train, or all")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="override a detection constant (golden.params.DetectParams), e.g. "
                   "--set carry=false --set thr=0; repeatable")
    p.add_argument("--no-floor", action="store_true", help="switch the floor gate off")
    p.add_argument("--model", default=None, help="parts: the tree model (default: the shipped "
                   "golden/models/parts.json)")
    p.add_argument("--roi", choices=["truth", "detected"], default="truth", help="parts, "
                   "joints, posture: classify the true person pixels (default: the classifier "
                   "alone) or the golden detection's mask")
    p.add_argument("--labels", choices=["tree", "truth"], default="tree", help="joints, "
                   "posture: the body-part tree's labels (default) or the true part labels "
                   "(the key-point method alone)")
    p.add_argument("--posture-model", default=None, help="posture: the posture model "
                   "(pcnnpose train --task posture; default: the shipped "
                   "golden/models/posture.npz; the single tree's JSON files of before session "
                   "23 load too)")
    p.add_argument("--joint-model", default=None, help="joints (and posture, for a posture "
                   "model that reads the joints): the joint model that turns "
                   "the key points into joints (pcnnpose train --task joints; default: the "
                   "shipped golden/models/joints.npz); the JSON's key_points field scores the "
                   "key points themselves")
    p.add_argument("--motions-of", nargs="+", default=None, metavar="MODEL", help="joints: "
                   "count a clip's motion as seen (by_motion's mocap_seen) when any of these "
                   "joint models trained on it, instead of the scored model: scores two models "
                   "on the same groups of clips (default: the scored model's own motions)")
    p.add_argument("--baseline", action="store_true", help="parts: also train and score the "
                   "Shotton-style forest (golden/forest.py) on the same pixels")
    p.add_argument("--plots", default=None, help="parts: write Fig. 7 and Fig. 8 (PNG) here "
                   "(Fig. 8 compares with the baseline when --baseline is given)")
    p.add_argument("--train-data", nargs="+", default=None, metavar="DIR", help="parts: the "
                   "folders whose training split the baseline and Fig. 7 train on (default: "
                   "the ones the model file records, else --data)")
    p.add_argument("--json", default=None)
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("train", help="train the body-part tree (or the posture forest, or the "
                       "joint model) on a rendered dataset's training split")
    p.add_argument("--data", nargs="+", metavar="DIR", help="folder(s) of clips (pcnnpose "
                   "render --preset paper); their training splits are used (required but with "
                   "--combine)")
    p.add_argument("--out", required=True, help="model file to write (parts: JSON; posture "
                   "and joints: NPZ)")
    p.add_argument("--task", choices=["parts", "posture", "joints"], default="parts",
                   help="parts: the body-part tree (default); posture: the posture forest on the "
                   "key points of the body-part model --model; joints: the joint model "
                   "(sim/joints.py) on the same key points")
    p.add_argument("--model", default=None, help="posture and joints: the body-part model "
                   "whose key points they learn from (default: the shipped one)")
    p.add_argument("--layers", type=int, default=None, help="parts: tree layers, 1..6 "
                   "(default 6)")
    p.add_argument("--seed", type=int, default=0, help="the seed of the pixel draw, the "
                   "forest or the MLP (default 0)")
    p.add_argument("--per-frame", type=int, default=None, help="parts: training pixels drawn "
                   "per frame (default 300)")
    p.add_argument("--trees", type=int, default=None, help="posture: trees of the "
                   f"random forest (default {POSTURE_TREES}; 1: one decision tree on every "
                   "frame, the model shipped until session 23)")
    p.add_argument("--max-depth", type=int, default=None, help="posture: tree depth "
                   f"(default {POSTURE_DEPTH}; 0: no limit)")
    p.add_argument("--min-leaf", type=int, default=None, help="posture: frames "
                   f"per leaf at least (default {POSTURE_MIN_LEAF})")
    p.add_argument("--boosting", action="store_true", help="posture: gradient-boosted trees "
                   "(scikit-learn's histogram boosting, exported) instead of the random "
                   "forest (how the shipped model is trained since session 29)")
    p.add_argument("--iterations", type=int, default=None, help="posture with --boosting: "
                   f"rounds, one tree per class each (default {BOOST_ITERATIONS})")
    p.add_argument("--rate", type=float, default=None, help="posture with --boosting: the "
                   f"learning rate (default {BOOST_RATE})")
    p.add_argument("--max-leaves", type=int, default=None, help="posture with --boosting: "
                   f"leaves of a tree at most (default {BOOST_LEAVES})")
    p.add_argument("--delay", type=int, default=None, metavar="N", help="posture: a "
                   "look-ahead of N frames: a frame's posture also reads the features of the "
                   "frame N later, so a live stream knows it N frames late (default 0; the "
                   "shipped model: 4)")
    p.add_argument("--mask", action="store_true", help="posture with --joints --boosting: "
                   "also learn from the person mask's top (its height, above the upper body "
                   "and the hands, at the image edge; the fall alarm's second view), which "
                   "the model then reads from the mask the chip gives (how the shipped one "
                   "is trained)")
    p.add_argument("--joints", action="store_true", help="posture: also learn from the "
                   "joints of a joint model, cross-fitted: two perceptrons (--hidden, mirror "
                   "images, --epochs, default 30), each trained on half of the training clips "
                   "and giving the other half's joints; the model then reads the joint "
                   "model's joints wherever it is used (how the shipped one is trained)")
    p.add_argument("--hidden", default=None, metavar="N,N", help="joints (and posture with "
                   f"--joints): hidden layer widths (default {','.join(map(str, HIDDEN))})")
    p.add_argument("--lag", type=int, default=None, help="joints: also feed the change "
                   "since this many frames back (default 0: none)")
    p.add_argument("--alpha", type=float, default=None, help="joints: the MLP's L2 penalty "
                   f"(default {ALPHA})")
    p.add_argument("--mirror", action=argparse.BooleanOptionalAction, default=None,
                   help="joints: train on each frame and its left-right mirror image too, and "
                   "average each frame's joints with its mirror image's (default: "
                   f"{'on' if MIRROR else 'off'})")
    p.add_argument("--epochs", type=int, default=None, metavar="N", help="joints: train "
                   "exactly N epochs and keep the last (default: stop early once a held-out "
                   "tenth stops improving); a tenth of the clips is still held out and scored "
                   "each epoch (posture with --joints: each perceptron's epochs, default 30)")
    p.add_argument("--combine", nargs="+", default=None, metavar="M", help="joints: train "
                   "nothing; write one model that averages the joints of the joint models M "
                   "(two or more, e.g. two fits with and without --mirror)")
    p.add_argument("--all-motions", action="store_true", help="train on every training clip, "
                   "also those performing a mocap motion of a test split of --data (by "
                   "default they are left out, so that every test split holds unseen motions)")
    p.add_argument("--json", default=None)
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("bench", help="the performance report: cycles per stage, fps at Fmax, "
                       "resources, co-simulation, golden, renderer and training speed")
    p.add_argument("--frames", type=int, default=8, help="frames per measurement (default 8)")
    p.add_argument("--synth-json", default="build/synth-top.json", help="resources from this "
                   "`pcnnpose synth --top top --json` result (default build/synth-top.json)")
    p.add_argument("--train-data", default=None, help="also time training the part tree on "
                   "this rendered dataset's training split (e.g. build/paper)")
    p.add_argument("--markdown", default=None, help="write the performance table here")
    p.add_argument("--json", default=None)
    p.set_defaults(func=cmd_bench)

    try:
        from . import render_cmd
    except ImportError:
        render_cmd = None
    if render_cmd is not None:
        p = sub.add_parser("render", help="render synthetic SR4000 clips with ground truth")
        render_cmd.add_render_arguments(p)
        p.set_defaults(func=render_cmd.render)
        p = sub.add_parser("view", help="draw one frame of a clip: depth, mask, parts, joints")
        render_cmd.add_view_arguments(p)
        p.set_defaults(func=render_cmd.view)
    return ap


def _check_outputs(args):
    """A ``--json`` file that cannot be written is reported before the work, not after an
    hour of it."""
    path = getattr(args, "json", None)
    if path is None:
        return
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.is_dir():
        raise UsageError(f"--json {path} is a folder")
    existed = path.exists()
    try:
        with open(path, "a"):
            pass
    except OSError as e:
        raise UsageError(f"--json {path}: cannot write ({e.strerror})") from None
    if not existed:
        path.unlink()


def main(argv=None):
    from golden.pcnn import FrameError
    from hw.toolchain import ToolError
    ap = build_parser()
    args = ap.parse_args(argv)
    try:
        _check_outputs(args)
        return args.func(args)
    except TimeoutError as e:
        # (before OSError, of which TimeoutError is a subclass)
        print(f"pcnnpose {args.command}: hardware did not finish: {e}", file=sys.stderr)
        return 1
    except OSError as e:
        what = f"{e.filename}: {e.strerror}" if e.filename and e.strerror else str(e)
        print(f"pcnnpose {args.command}: {what}", file=sys.stderr)
        return 2
    except (UsageError, FrameError, ValueError, ToolError) as e:
        print(f"pcnnpose {args.command}: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"pcnnpose {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
