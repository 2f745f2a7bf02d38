"""The soak run (``pcnnpose soak``): a long stream through the Verilator model of the whole chip
with random stalls on every port, malformed frames mixed in and resets in the middle of frames.

Judged on three things:

* **no mismatch**: between resets the chip must equal ``golden.chip.run_chip`` of the beats it
  was given since the last reset (the frames a reset cut off are lost; every frame whose pixels
  and summary were all out before it is compared, field for field, flags included);
* **no hang**: after the last reset every frame comes out, and a reset never loses more than
  ``MAX_LOST`` frames (the ones in flight in the pipeline);
* **memory stable**: the harness's peak memory is the same for every chunk of the run, and the
  host's does not grow from chunk to chunk.
"""

import resource
import time

import numpy as np

from golden.chip import ChipConfig, run_chip

from .host import STAGES, by_stage, frame_mismatches, split_results

__all__ = ["soak_stream", "run_soak", "MAX_LOST", "KINDS"]

#: malformed-frame kinds mixed into the stream
KINDS = ("short", "long", "junk", "first_inside")

#: Frames a reset may lose: the frame being relaxed by the engine, the one in the selection /
#: part stages and the one leaving through the key-point sums.
MAX_LOST = 3


def soak_stream(frames, n, rng, params, *, bad=0.08, resets=0.03):
    """``n`` frames cycled from ``frames`` as beats, with malformed frames (probability ``bad``
    each, the kind uniform over :data:`KINDS`) and resets inside frames (probability
    ``resets`` per frame). Returns ``(depth, first, last, reset_at, injected)``."""
    px = params.pixels
    parts, reset_at = [], []
    injected = dict.fromkeys(KINDS, 0)
    pos = 0

    def put(depth, last_at):
        nonlocal pos
        m = len(depth)
        first = np.zeros(m, bool)
        first[0] = True
        last = np.zeros(m, bool)
        if last_at is not None:
            last[last_at] = True
        parts.append((np.asarray(depth, np.uint16), first, last))
        pos += m

    def junk(m):
        nonlocal pos
        parts.append((rng.integers(0, 5000, m).astype(np.uint16), np.zeros(m, bool),
                      np.zeros(m, bool)))
        pos += m

    for k in range(n):
        f = np.asarray(frames[k % len(frames)]).ravel()
        start = pos
        kind = KINDS[int(rng.integers(len(KINDS)))] if rng.random() < bad else None
        if kind == "short":
            m = int(rng.integers(1, px))
            put(f[:m], m - 1)
        elif kind == "long":
            put(f, None)
            junk(int(rng.integers(1, 40)))
        elif kind == "junk":
            junk(int(rng.integers(1, 40)))
            put(f, px - 1)
        elif kind == "first_inside":
            put(f[:int(rng.integers(1, px))], None)
        else:
            put(f, px - 1)
        if kind:
            injected[kind] += 1
        if rng.random() < resets and pos - start > 2:
            reset_at.append(int(rng.integers(start + 1, pos - 1)))
    depth, first, last = (np.concatenate(c) for c in zip(*parts))
    return depth, first, last, sorted(set(reset_at)), injected


def _rss_mb():
    """The host's resident memory now (Linux ``/proc``; elsewhere its peak)."""
    import gc
    gc.collect()
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def run_soak(frames=1000, *, params=None, dp=None, tables=None, scenes=None, seed=0, chunk=250,
             in_gap=0.2, out_stall=0.3, sum_stall=0.3, bad=0.08, resets=0.03, log=print):
    """Run the soak; returns its report (a dict). ``scenes``: the frames to cycle (default:
    the stand-in scene, 16 frames)."""
    from golden.params import command_params
    from hw.vsim import VerilatorSim, timeout_cycles

    from .cli import nominal_detect_params
    from .standin import standin_clip
    p = params or command_params()
    dp = dp or nominal_detect_params(p)
    cfg = ChipConfig(p, dp, tables).resolved()
    if scenes is None:
        scenes = standin_clip(16, p.width, p.height, seed=seed + 1)
    sim = VerilatorSim("top", p, dp=dp, tables=cfg.tables, log=log)
    rng = np.random.default_rng(seed)
    rep = {"frames_sent": 0, "frames_checked": 0, "frames_lost_at_reset": 0,
           "max_lost_at_reset": 0, "resets": 0, "injected": dict.fromkeys(KINDS, 0),
           "flags_seen": 0, "mismatches": 0, "mismatches_by_stage": dict.fromkeys(
               STAGES["top"], 0), "cycles": 0, "chunks": [], "width": p.width,
           "height": p.height, "seed": seed, "in_gap": in_gap, "out_stall": out_stall,
           "sum_stall": sum_stall, "failures": []}
    t0 = time.time()
    left = frames
    while left > 0:
        n = min(chunk, left)
        left -= n
        depth, first, last, reset_at, injected = soak_stream(scenes, n, rng, p, bad=bad,
                                                             resets=resets)
        t = time.time()
        out, sums, info = sim.run(depth, first, last, 1 << 40, in_gap=in_gap,
                                  out_stall=out_stall, sum_stall=sum_stall,
                                  seed=int(rng.integers(1 << 30)), reset_at=reset_at,
                                  idle_stop=timeout_cycles(p, 1),
                                  max_cycles=timeout_cycles(p, n + 4 * len(reset_at)))
        sim_s = time.time() - t
        cuts = [0, *reset_at, len(depth)]
        marks = [(0, 0), *info["resets"], (len(out["t"]), len(sums["sweeps"]))]
        for j in range(len(cuts) - 1):
            sl = slice(cuts[j], cuts[j + 1])
            want = run_chip(depth[sl], first[sl], last[sl], cfg)
            (o0, s0), (o1, s1) = marks[j], marks[j + 1]
            n_done = min(s1 - s0, (o1 - o0) // p.pixels)
            final = j == len(cuts) - 2
            lost = len(want) - n_done
            if n_done > len(want) or lost < 0 or (final and lost) or lost > MAX_LOST:
                raise AssertionError(f"chunk {len(rep['chunks'])}, segment {j}: {n_done} "
                                     f"frames out for {len(want)} in (final={final})")
            rep["frames_lost_at_reset"] += lost
            rep["max_lost_at_reset"] = max(rep["max_lost_at_reset"], lost)
            seg_out = {k: v[o0:o0 + n_done * p.pixels] for k, v in out.items()}
            seg_sums = {k: v[s0:s0 + n_done] for k, v in sums.items()}
            hw = split_results(seg_out, seg_sums, p) if n_done else []
            for k, (h, c) in enumerate(zip(hw, want)):
                mm = frame_mismatches(h, c.frame, c.pcnn, c.sel, p, c.parts,
                                      cfg.tables.n_layers, c.index)
                for stage, v in by_stage(mm, STAGES["top"]).items():
                    rep["mismatches_by_stage"][stage] += v
                    rep["mismatches"] += v
                bad_fields = {name: v for name, v in mm.items() if v}
                if bad_fields and len(rep["failures"]) < 10:
                    rep["failures"].append({"chunk": len(rep["chunks"]), "segment": j,
                                            "frame": k, "after_reset": j > 0,
                                            "flags": c.flags, "fields": bad_fields})
                rep["flags_seen"] += int(c.flags != 0)
            rep["frames_checked"] += n_done
        rep["frames_sent"] += n
        rep["resets"] += len(reset_at)
        rep["cycles"] += info["cycles"]
        for k, v in injected.items():
            rep["injected"][k] += v
        rep["chunks"].append({"frames": n, "resets": len(reset_at), "cycles": info["cycles"],
                              "sim_seconds": round(sim_s, 2),
                              "harness_max_rss_mb": round(info.get("max_rss_kb", 0) / 1024, 1),
                              "host_rss_mb": round(_rss_mb(), 1)})
        if log:
            c = rep["chunks"][-1]
            log(f"soak: {rep['frames_sent']}/{frames} frames, {rep['resets']} resets, "
                f"{rep['mismatches']} mismatches; harness peak {c['harness_max_rss_mb']} MB, "
                f"host {c['host_rss_mb']} MB")
    rep["seconds"] = round(time.time() - t0, 1)
    # stable: the harness's peak is the same for every full chunk (within 10 % + 8 MB), and
    # the host's resident memory after the second chunk (the first warms caches and builds)
    # does not grow by more than 10 % + 20 MB to the last
    hr = [c["harness_max_rss_mb"] for c in rep["chunks"] if c["frames"] == chunk]
    host = [c["host_rss_mb"] for c in rep["chunks"]]
    base = host[1] if len(host) > 2 else host[0]
    rep["host_rss_growth_mb"] = round(host[-1] - base, 1)
    rep["memory_stable"] = ((not hr or max(hr) <= 1.1 * min(hr) + 8)
                            and host[-1] <= 1.1 * base + 20)
    rep["passed"] = (rep["mismatches"] == 0 and rep["memory_stable"]
                     and rep["frames_checked"] + rep["frames_lost_at_reset"] > 0)
    return rep
