"""Golden model of the PCNN segmentation stage (DESIGN.md 3.2). The specification.

Three routines, each independent of the others:

* :func:`literal` simulates the pulse-coupled network iteration by iteration, with fast linking,
  and returns the firing-time map ``T``. This is the definition of the stage.
* :func:`relax` is a bit-exact model of the hardware's sweep engine: in-place raster relaxation
  of ``T = min(t0, max(t1, min_j T_j))`` forward and backward, joint with min-label relaxation of
  segment ids, including the sweep count, the convergence flag and the state left behind when
  ``max_sweeps`` runs out.
* :func:`segments` labels connected components of "fired in the same iteration and linked" and
  names each by its smallest pixel index.

:func:`ref_pcnn` combines them into what the hardware must output for one frame, and
:func:`split_stream` is the frame-boundary rule for a pixel stream with ``first``/``last``
markers.
"""

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from .params import DEFAULT, NEURON_STAGES

__all__ = [
    "FrameError", "check_depth", "stimulus", "first_times", "literal", "relax", "segments",
    "PcnnResult", "ref_pcnn", "pipeline_lag", "sweep_cycles", "frame_cycles", "StreamFrame",
    "split_stream",
]


class FrameError(ValueError):
    """A depth frame that the stage cannot take (shape, dtype or values)."""


def check_depth(depth, params=DEFAULT):
    """Validate one depth frame and return it as a ``(height, width)`` uint16 array.

    Integer arrays of any dtype are accepted when every value is in 0..65535; floats, NaN,
    negative values and wrong shapes raise :class:`FrameError` with a one-line reason.
    """
    if not isinstance(depth, np.ndarray):
        raise FrameError(f"depth frame must be a numpy array, not {type(depth).__name__}")
    want = (params.height, params.width)
    if depth.shape != want:
        raise FrameError(f"depth frame has shape {depth.shape}, expected (height, width) = {want}")
    if depth.dtype.kind == "f":
        if np.isnan(depth).any():
            raise FrameError("depth frame contains NaN; depth is uint16 millimetres, 0 = invalid")
        raise FrameError(f"depth frame has dtype {depth.dtype}, expected uint16 millimetres")
    if depth.dtype.kind not in "ui":
        raise FrameError(f"depth frame has dtype {depth.dtype}, expected uint16 millimetres")
    if depth.dtype != np.uint16:
        if depth.size and depth.min() < 0:
            raise FrameError(f"depth frame has negative values (min {depth.min()})")
        if depth.size and depth.max() > 65535:
            raise FrameError(f"depth frame has values above 65535 (max {depth.max()})")
        depth = depth.astype(np.uint16)
    return depth


def stimulus(depth, params=DEFAULT):
    """Depth (uint16 mm) -> 8-bit stimulus: nearness, 0 for invalid pixels (see PcnnParams)."""
    d = depth.astype(np.int32)
    v = np.maximum(d - params.near_mm, 0) >> params.shift
    s = np.maximum(1, 255 - np.minimum(v, 255))
    return np.where(d == 0, 0, s).astype(np.uint8)


def first_times(s, params=DEFAULT):
    """``(t0, t1)``: the first iteration at which ``S`` (resp. ``S + beta``) reaches the ramp.

    ``n_iter`` means never; invalid pixels (``S = 0``) never fire.
    """
    s = np.asarray(s, dtype=np.int32)
    theta = params.theta0 - params.delta * np.arange(params.n_iter, dtype=np.int32)
    # theta is non-increasing, so "first n with x >= theta[n]" = "number of n with theta[n] > x".
    t0 = (theta[None, :] > s.reshape(-1, 1)).sum(axis=1).reshape(s.shape)
    t1 = (theta[None, :] > (s + params.beta).reshape(-1, 1)).sum(axis=1).reshape(s.shape)
    t0 = np.where(s == 0, params.never, t0)
    t1 = np.where(s == 0, params.never, t1)
    return t0.astype(np.int32), t1.astype(np.int32)


# The eight neighbour directions as (dy, dx).
_DIRS = [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)]


def _padded(s):
    """Stimulus padded with one ring of invalid pixels, flattened, and the neighbour offsets."""
    h, w = s.shape
    sp = np.zeros((h + 2, w + 2), dtype=np.int32)
    sp[1:-1, 1:-1] = s
    offs = np.array([dy * (w + 2) + dx for dy, dx in _DIRS])
    return sp.ravel(), offs


def literal(s, params=DEFAULT):
    """Firing times of the literal PCNN (DESIGN.md 3.2), iteration by iteration.

    In iteration ``n`` every unfired valid neuron with ``S >= theta[n]`` fires; then, until
    nothing more fires, every unfired valid neuron with ``S + beta >= theta[n]`` and a similar
    8-neighbour that has fired (in this iteration or earlier) fires too. The fast-linking loop
    only visits the neighbours of the neurons that fired in its previous step: a neuron none of
    whose neighbours changed cannot change, so this is the same network with less work.
    """
    h, w = s.shape
    flat, offs = _padded(s)
    size = flat.size
    valid = flat > 0
    # sim[k, i]: pixel i and its neighbour in direction k are both valid and similar.
    nb = np.arange(size)[None, :] + offs[:, None]
    nbc = np.clip(nb, 0, size - 1)
    sim = (valid[None, :] & valid[nbc] & (np.abs(flat[None, :] - flat[nbc]) <= params.tau)
           & (nb >= 0) & (nb < size))
    t = np.full(size, params.never, dtype=np.int32)
    fired = np.zeros(size, dtype=bool)
    for n in range(params.n_iter):
        th = params.theta(n)
        unfired = valid & ~fired
        eligible = unfired & (flat + params.beta >= th)
        if not eligible.any():
            continue
        now = unfired & (flat >= th)
        # Linking from neurons that fired in earlier iterations.
        cand = np.flatnonzero(eligible & ~now)
        if cand.size:
            linked = (sim[:, cand] & fired[nbc[:, cand]]).any(axis=0)
            now[cand[linked]] = True
        frontier = np.flatnonzero(now)
        while frontier.size:
            grow = []
            for k in range(8):
                j = frontier[sim[k, frontier]] + offs[k]
                j = j[eligible[j] & ~now[j]]
                now[j] = True
                grow.append(j)
            frontier = np.concatenate(grow)
        t[now] = n
        fired |= now
    return t.reshape(h + 2, w + 2)[1:-1, 1:-1].copy()


def _similar(s, params):
    """``sim[k]`` (H, W): the neighbour in direction ``_DIRS[k]`` exists, both valid, similar."""
    h, w = s.shape
    out = np.zeros((8, h, w), dtype=bool)
    c = np.asarray(s, dtype=np.int64)
    for k, (dy, dx) in enumerate(_DIRS):
        nbv = _neighbour(c, dy, dx, 0)
        out[k] = (c > 0) & (nbv > 0) & (np.abs(c - nbv) <= params.tau)
    return out


def segments(t, s, params=DEFAULT):
    """Canonical segment ids: connected components of fired neurons with equal firing time and a
    similar-neighbour link, each named by its smallest raster index; ``no_segment`` elsewhere."""
    h, w = t.shape
    idx = np.arange(h * w).reshape(h, w)
    sim = _similar(s, params)
    fired = t < params.never
    rows, cols = [], []
    # Each undirected edge once: E, SW, S, SE.
    for k in (4, 5, 6, 7):
        dy, dx = _DIRS[k]
        ys = slice(0, h - dy)
        xs = slice(max(0, -dx), w - max(0, dx))
        ys2 = slice(dy, h)
        xs2 = slice(max(0, dx), w - max(0, -dx))
        m = (sim[k][ys, xs] & fired[ys, xs] & (t[ys, xs] == t[ys2, xs2]))
        rows.append(idx[ys, xs][m])
        cols.append(idx[ys2, xs2][m])
    r = np.concatenate(rows)
    c = np.concatenate(cols)
    g = coo_matrix((np.ones(r.size, dtype=np.int8), (r, c)), shape=(h * w, h * w))
    _, comp = connected_components(g, directed=False)
    mins = np.full(comp.max() + 1, h * w, dtype=np.int64)
    np.minimum.at(mins, comp, idx.ravel())
    seg = mins[comp].reshape(h, w)
    return np.where(fired, seg, params.no_segment).astype(np.int32)


def _row_left_to_right(lo, hi, b, linkable, t_old):
    """The left-neighbour recurrence of one row, pixel by pixel as the hardware visits them.

    Firing time: ``T[x] = min(hi[x], max(lo[x], T[x-1]))`` (``T[0] = hi[0]``: there is no left
    neighbour; ``lo = hi`` where the left neighbour is not similar). Label: ``L[x] = min(b[x],
    L[x-1])`` where ``linkable[x]`` (similar left neighbour, the pixel fired) and the left
    neighbour's new ``T`` equals this pixel's old one, else ``b[x]``. Returns ``(T, L)`` as int64
    arrays. (A plain loop: on rows of 176 pixels it is twice as fast as prefix scans.)
    """
    lo, hi, b = lo.tolist(), hi.tolist(), b.tolist()
    linkable, t_old = linkable.tolist(), t_old.tolist()
    t_new = hi[:]
    l_new = b[:]
    v, lab = hi[0], b[0]
    for x in range(1, len(hi)):
        left = v
        v = left if left > lo[x] else lo[x]
        if v > hi[x]:
            v = hi[x]
        t_new[x] = v
        if linkable[x] and left == t_old[x] and lab < b[x]:
            l_new[x] = lab
        else:
            lab = b[x]
    return np.array(t_new, dtype=np.int64), np.array(l_new, dtype=np.int64)


def _neighbour(a, dy, dx, fill):
    """``a`` shifted so that element (y, x) holds ``a[y + dy, x + dx]`` (``fill`` outside)."""
    h, w = a.shape
    p = np.full((h + 2, w + 2), fill, dtype=np.int64)
    p[1:-1, 1:-1] = a
    return p[1 + dy:1 + dy + h, 1 + dx:1 + dx + w]


def _forward_sweep(t, lab, t0, t1, sim, never):
    """One in-place forward raster sweep over (virtual) arrays; returns (changed_t, changed_l).

    Pixel (y, x) sees the new values of the four neighbours already visited (row above, left)
    and the old values of the other four; the left neighbour is a sequential dependency along the
    row, resolved pixel by pixel (:func:`_row_left_to_right`). The four old neighbours (right,
    the row below) are taken for every row at once before the rows are visited: no row has
    changed yet where they are read.
    """
    h, w = t.shape
    big = np.iinfo(np.int64).max
    ch_t = ch_l = False
    t_start = t.astype(np.int64)
    fired_all = t_start < never
    # Minimum over the similar old neighbours, and their label candidates (min is order-free).
    a_old = np.full((h, w), never, dtype=np.int64)
    b_old = np.full((h, w), big, dtype=np.int64)
    for k in (4, 5, 6, 7):
        dy, dx = _DIRS[k]
        nt = _neighbour(t_start, dy, dx, never)
        nl = _neighbour(lab, dy, dx, big)
        m = sim[k]
        a_old = np.where(m, np.minimum(a_old, nt), a_old)
        link = m & fired_all & (nt == t_start)
        b_old = np.where(link, np.minimum(b_old, nl), b_old)
    for y in range(h):
        t_old = t_start[y]
        l_old = lab[y].copy()
        a = a_old[y]
        b = np.minimum(b_old[y], l_old)
        fired = fired_all[y]
        if y > 0:
            # the row above, as this sweep left it
            for k in (0, 1, 2):
                dx = _DIRS[k][1]
                nt = np.full(w, never, dtype=np.int64)
                nl = np.full(w, big, dtype=np.int64)
                src = slice(max(0, dx), w + min(0, dx))
                dst = slice(max(0, -dx), w - max(0, dx))
                nt[dst] = t[y - 1, src]
                nl[dst] = lab[y - 1, src]
                m = sim[k, y]
                a = np.where(m, np.minimum(a, nt), a)
                link = m & fired & (nt == t_old)
                b = np.where(link, np.minimum(b, nl), b)
        hi = np.minimum(t0[y], np.maximum(t1[y], a))
        linked_w = sim[3, y]
        lo = np.where(linked_w, t1[y], hi)
        new_t, new_l = _row_left_to_right(lo, hi, b, linked_w & fired, t_old)
        ch_t |= bool((new_t != t_old).any())
        ch_l |= bool((new_l != l_old).any())
        t[y] = new_t
        lab[y] = new_l
    return ch_t, ch_l


def relax(s, params=DEFAULT):
    """Bit-exact model of the hardware sweep engine.

    Returns ``(t, labels, sweeps, converged)``. Sweep 1 runs forward while the frame streams in,
    then sweeps alternate backward / forward. Every sweep updates firing times and labels
    together; labels only count once a whole sweep left every firing time unchanged, so a sweep
    that follows one that changed a firing time starts its labels afresh from the pixel index.
    The engine stops after the first sweep that changes nothing and started from valid labels,
    or after ``max_sweeps``.
    """
    h, w = s.shape
    t0, t1 = first_times(s, params)
    sim = _similar(s, params)
    idx = np.arange(h * w, dtype=np.int64).reshape(h, w)
    t = t0.astype(np.int64)
    lab = idx.copy()
    labels_valid = True
    sweeps = 0
    converged = False
    # The backward sweep is the forward sweep on the frame turned by 180 degrees; the
    # neighbourhood and the direction table are symmetric under that turn (k <-> 7 - k).
    sim_rot = sim[::-1, ::-1, ::-1]
    for k in range(1, params.max_sweeps + 1):
        if not labels_valid:
            lab = idx.copy()
        if k % 2 == 1:
            ch_t, ch_l = _forward_sweep(t, lab, t0, t1, sim, params.never)
        else:
            tr, lr = t[::-1, ::-1].copy(), lab[::-1, ::-1].copy()
            ch_t, ch_l = _forward_sweep(tr, lr, t0[::-1, ::-1], t1[::-1, ::-1], sim_rot,
                                        params.never)
            t, lab = tr[::-1, ::-1].copy(), lr[::-1, ::-1].copy()
        sweeps = k
        if labels_valid and not ch_t and not ch_l:
            converged = True
            break
        labels_valid = not ch_t
    return t.astype(np.int32), lab.astype(np.int32), sweeps, converged


def pipeline_lag(params=DEFAULT):
    """How many pixel groups (``lanes`` pixels each) the engine's last stage runs behind its fetch:
    3 cycles of frame-store read latency, a row plus one group of window, the neuron's 6 stages,
    the lane-composition stages (``ceil(log2 lanes)``, at least 1) and one to prepare the link
    tests."""
    compose = max(1, (params.lanes - 1).bit_length())
    return params.width // params.lanes + 1 + 3 + NEURON_STAGES + compose + 1


def sweep_cycles(params=DEFAULT, *, ingest=False):
    """Clock cycles of one sweep pass without stalls: a group of ``lanes`` pixels per cycle plus
    the pipeline's lag; the first sweep takes its pixels from the input, one per cycle, through a
    one-group queue (one cycle more)."""
    lag = pipeline_lag(params)
    return params.pixels + lag + 1 if ingest else params.pixels // params.lanes + lag


def frame_cycles(sweeps, params=DEFAULT):
    """Busy cycles of the engine for one frame (stall cycles excluded): the sweeps and two cycles
    after each, one for the last group's change flags to settle and one to decide. The output
    pass (one pixel a cycle) is not in it: it runs beside the next frame's ingest (the frame
    store's read port is free while the ingest only writes)."""
    return sweep_cycles(params, ingest=True) + 2 + (sweeps - 1) * (sweep_cycles(params) + 2)


@dataclass
class PcnnResult:
    """What the stage outputs for one frame."""

    t: np.ndarray          # (H, W) int32 firing times, n_iter = never
    seg: np.ndarray        # (H, W) int32 canonical segment ids, no_segment where never fired
    sweeps: int
    converged: bool
    cycles: int            # busy cycles (stalls excluded)
    s: np.ndarray | None = None   # (H, W) uint8 stimulus, passed on with the results


def ref_pcnn(depth, params=DEFAULT, *, check=True):
    """The golden output of the PCNN stage for one depth frame.

    The firing times and segments are those of :func:`literal` and :func:`segments`; the sweep
    count comes from :func:`relax`. When the sweeps did not converge the hardware outputs the
    state it reached, so that is returned instead. With ``check`` the relaxation's fixed point is
    compared with the literal network (they must agree; a difference is a golden-model bug).
    """
    depth = check_depth(depth, params)
    s = stimulus(depth, params)
    tr, lr, sweeps, converged = relax(s, params)
    if converged:
        t = literal(s, params)
        seg = segments(t, s, params)
        if check:
            lseg = np.where(tr < params.never, lr, params.no_segment)
            if not (np.array_equal(t, tr) and np.array_equal(seg, lseg)):
                raise AssertionError("golden relaxation disagrees with the literal PCNN")
    else:
        t = tr
        seg = np.where(tr < params.never, lr, params.no_segment).astype(np.int32)
    return PcnnResult(t=t, seg=seg, sweeps=sweeps, converged=converged,
                      cycles=frame_cycles(sweeps, params), s=s)


@dataclass
class StreamFrame:
    """One frame as the hardware cuts it out of a pixel stream."""

    depth: np.ndarray      # (H, W) uint16; pixels after an early end are 0 (invalid)
    short: bool            # ended early: `last` before the final pixel, or a new `first`
    long: bool             # the final pixel came without `last`
    dropped: int           # beats discarded while waiting for this frame's `first`


def split_stream(depth, first, last, params=DEFAULT):
    """Cut a stream of beats (1-D arrays of equal length) into frames, as the hardware does.

    * While waiting for a frame, beats without ``first`` are dropped (and counted).
    * A frame ends at a beat with ``last`` or after ``width*height`` beats, whichever comes first.
      Ending early sets ``short`` and fills the rest with invalid pixels. Reaching the final pixel
      without ``last`` sets ``long``; the rest of that over-long frame is then dropped by the rule
      above.
    * A beat with ``first`` inside a frame ends that frame as ``short`` and starts the next one.

    A frame still open when the beats run out is not returned (the hardware is waiting for it).
    """
    depth = np.asarray(depth)
    first = np.asarray(first, dtype=bool)
    last = np.asarray(last, dtype=bool)
    if not (depth.ndim == first.ndim == last.ndim == 1 and
            depth.size == first.size == last.size):
        raise FrameError("depth, first and last must be 1-D arrays of the same length")
    p = params.pixels
    frames = []
    dropped = 0
    i, n = 0, depth.size
    while i < n:
        if not first[i]:
            dropped += 1
            i += 1
            continue
        buf = np.zeros(p, dtype=np.uint16)
        f = 0
        short = long_ = False
        done = False
        while i < n:
            if first[i] and f > 0:
                short = done = True
                break
            buf[f] = depth[i]
            f += 1
            i += 1
            if last[i - 1]:
                short = f < p
                done = True
                break
            if f == p:
                long_ = done = True
                break
        if not done:
            break
        frames.append(StreamFrame(buf.reshape(params.height, params.width), short, long_,
                                  dropped))
        dropped = 0
    return frames
