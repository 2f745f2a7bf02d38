"""Golden model of the detection stage: floor gate, temporal difference, selection."""


import numpy as np
import pytest
from scenes import mover_frames, short_mover_frames

from golden.floor import (
    NO_FLOOR,
    clip_floor_rows,
    clip_tall_rows,
    floor_gate,
    floor_rows,
    tall_pixels,
    tall_rows,
)
from golden.params import DEFAULT, DETECT_DEFAULT, DetectParams
from golden.select import (
    area_bounds,
    compact_ids,
    detect_clip,
    detect_stream,
    reference_frame,
    select,
    select_paper,
)
from golden.tempdiff import TempDiff, flat, quantise, tempdiff
from sim.camera import Camera, Intrinsics
from sim.host import beats_of

SMALL = DEFAULT.replace(width=24, height=12)
LOOSE = DETECT_DEFAULT.replace(min_area_cm2=0, max_area_cm2=0, thr=8, flat=8, min_overlap=1)


# ---- parameters

def test_detect_params_reject_bad_values():
    with pytest.raises(TypeError):
        DetectParams(carry=1)
    with pytest.raises(ValueError):
        DetectParams(rule="nearest")
    with pytest.raises(ValueError):
        DetectParams(thr=DETECT_DEFAULT.qmax)
    with pytest.raises(ValueError):
        DetectParams(max_segments=8)
    with pytest.raises(ValueError):
        DetectParams(max_segments=5000)
    with pytest.raises(TypeError):
        DetectParams(floor=(1, -2))
    with pytest.raises(TypeError):
        DETECT_DEFAULT.replace(nope=1)
    with pytest.raises(ValueError):
        DetectParams(ref_every=0)
    with pytest.raises(ValueError):
        DetectParams(ref_every=256)
    with pytest.raises(TypeError, match="tall"):
        DetectParams(tall=((1, 256),))
    with pytest.raises(TypeError, match="tall"):
        DetectParams(tall=(1, 2))
    with pytest.raises(ValueError, match="tall_mm"):
        DetectParams(tall_mm=-1)
    assert DETECT_DEFAULT.replace(floor=[5, 6]).floor == (5, 6)
    assert DETECT_DEFAULT.to_dict()["floor"] == []
    tall = DETECT_DEFAULT.replace(tall=[[1, 255], [255, 0]])
    assert tall.tall == ((1, 255), (255, 0))
    assert DETECT_DEFAULT.replace(**tall.to_dict()) == tall


# ---- floor gate

def test_floor_rows_match_camera_geometry():
    """A point at the row threshold depth lies floor_mm above the floor, by the camera model."""
    intr = Intrinsics()
    cam = Camera(intrinsics=intr, height_m=1.3, pitch_deg=9.0)
    rows = floor_rows(cam.height_m, cam.pitch_deg, intr.fy, intr.cy, intr.height, 60)
    assert rows[0] == NO_FLOOR          # the top rows look above the horizon
    for v in range(intr.height):
        if rows[v] == NO_FLOOR:
            continue
        for u in (0, intr.width // 2, intr.width - 1):    # no roll: the row decides alone
            p = intr.backproject(u, v, float(rows[v]))
            z = cam.camera_to_world(p)[2]
            assert 0.0595 <= z <= 0.0601, (u, v, z)


def test_floor_gate_drops_the_floor_only():
    rows = np.array([NO_FLOOR, 3000, 2000], dtype=np.uint16)
    d = np.array([[4000, 100, 0], [2999, 3000, 5000], [1999, 2000, 0]], dtype=np.uint16)
    g = floor_gate(d, rows)
    assert g.tolist() == [[4000, 100, 0], [2999, 0, 0], [1999, 0, 0]]
    with pytest.raises(ValueError):
        floor_gate(d, rows[:2])


def test_clip_floor_rows_from_meta():
    intr = Intrinsics()
    meta = {"camera": {"height_m": 1.1, "pitch_deg": 6.0}}
    assert clip_floor_rows(meta, intr).shape == (intr.height,)
    assert clip_floor_rows({}, intr) is None


@pytest.mark.parametrize("height_m, pitch_deg", [(1.3, 9.0), (0.8, 2.0)])
def test_tall_rows_match_camera_geometry(height_m, pitch_deg):
    """A pixel counts as tall where it lies 900 mm or more above the floor, by the camera model,
    to within the stimulus's 32 mm depth steps (a camera lower than 900 mm: above the horizon,
    from a depth on)."""
    from golden.pcnn import stimulus
    intr = Intrinsics()
    cam = Camera(intrinsics=intr, height_m=height_m, pitch_deg=pitch_deg)
    rows = tall_rows(height_m, pitch_deg, intr.fy, intr.cy, intr.height, 900, DEFAULT)
    depths = np.arange(600, 7000, 40)
    every = tall_pixels(np.tile(stimulus(depths.astype(np.uint16), DEFAULT), (intr.height, 1)),
                        rows)
    seen = set()
    for v in range(0, intr.height, 3):
        got = every[v]
        for z_mm, g in zip(depths, got):
            z = cam.camera_to_world(intr.backproject(intr.width // 2, v, float(z_mm)))[2]
            if abs(z - 0.9) > 0.035:
                assert g == (z > 0.9), (v, z_mm, z)
                seen.add(bool(g))
    assert seen == {True, False}
    assert not tall_pixels(np.zeros((intr.height, 3)), rows).any()      # invalid: never
    meta = {"camera": {"height_m": height_m, "pitch_deg": pitch_deg}}
    assert clip_tall_rows(meta, intr, 900, DEFAULT) == rows
    assert clip_tall_rows(meta, intr, 0, DEFAULT) == () == clip_tall_rows({}, intr, 900, DEFAULT)
    with pytest.raises(ValueError, match="tall"):
        tall_pixels(np.zeros((4, 3)), rows)


def test_a_new_seed_must_be_tall_once_someone_is_found():
    p = DEFAULT.replace(width=9, height=6)
    seg = np.zeros((6, 9), dtype=np.int64)
    seg[:, 3:6] = 3
    seg[:, 6:] = 6
    t = np.full(seg.shape, 5)
    s = np.full(seg.shape, 200)
    s[0, 4] = 230                             # segment 3: one pixel near enough in row 0
    near = np.zeros(seg.shape, bool)
    near[3, 1] = near[3, 4] = True            # segments 0 and 3 arrived
    tall = tuple([(220, 255)] + [(255, 0)] * 5)
    dp = LOOSE.replace(tall=tall)
    prev = np.zeros(seg.shape, bool)
    prev[:, 6:] = True                        # segment 6: last frame's person, carried
    sel = select(seg, t, _td(near), prev, p, dp, s)
    assert not sel.mask[:, :3].any() and sel.mask[:, 3:].all()
    assert select(seg, t, _td(near), prev, p, dp.replace(tall=()), s).mask.all()
    assert select(seg, t, _td(near), None, p, dp, s).mask[:, :6].all()     # nobody found yet
    prev[0, 0] = True                         # segment 0 was (partly) the person
    assert select(seg, t, _td(near), prev, p, dp, s).mask.all()
    with pytest.raises(ValueError, match="stimulus"):
        select(seg, t, _td(near), None, p, dp)


def test_a_short_mover_is_not_a_seed():
    """The person (the block of ``mover_frames``, stimulus about 224 from row 2 down) is found;
    then a short block starts moving near the floor: with the tall range over the top rows it
    never joins the mask, without the test it does."""
    p = DEFAULT.replace(width=32, height=12)
    frames = np.stack(short_mover_frames(12, 32, 8, 2))
    short = np.zeros((12, 32), bool)
    short[:, 22:] = True
    top = tuple([(200, 240)] * 4 + [(255, 0)] * 8)
    sels = detect_clip(frames, p, LOOSE.replace(tall=top))
    assert all(sel.person_pixels >= 30 for sel in sels[2:])
    assert not any((sel.mask & short).any() for sel in sels)
    off = detect_clip(frames, p, LOOSE)
    assert any((sel.mask & short).any() for sel in off)


# ---- temporal difference

def test_quantise_saturates_and_marks_invalid():
    dp = DETECT_DEFAULT
    q = quantise(np.array([0, 15, 16, 65535]), dp)
    assert q.tolist() == [dp.qmax, 0, 1, dp.qmax - 1]


def test_no_previous_frame_means_no_difference():
    d = mover_frames(12, 24, 1, 0)[0]
    td = tempdiff(d, None, LOOSE)
    assert not td.e.any() and not td.near.any()


def test_paper_xor_is_thr_zero_without_flat():
    """thr = 0, flat = 0: E is exactly the XOR of truncated depths (paper eq. 1)."""
    rng = np.random.default_rng(3)
    a = rng.integers(1, 6000, (12, 24)).astype(np.uint16)
    b = rng.integers(1, 6000, (12, 24)).astype(np.uint16)
    dp = DETECT_DEFAULT.replace(thr=0, flat=0)
    td = tempdiff(a, b, dp)
    xor = ((a.astype(int) >> dp.q) ^ (b.astype(int) >> dp.q)) != 0
    assert np.array_equal(td.e, xor)


def test_arrival_and_uncovered_wall():
    """A block moving right: E marks its leading edge as near, the uncovered wall as gone."""
    a, b = mover_frames(12, 24, 2, 1, step=4, holes=0)
    td = tempdiff(b, a, LOOSE)
    # block columns 2..6 in frame 0, 6..10 in frame 1 (rows 2..9)
    assert td.near[3:9, 8:10].all()           # arrived, inside the block, flat
    assert td.gone[3:8, 3:5].all()            # uncovered wall behind it (row 8 touches the floor)
    assert not td.e[:, 14:].any()             # the static wall: noise below the margin
    assert td.n_near > 0 and td.n_far > 0


def test_flat_rejects_flicker_at_edges():
    """A mixed pixel at a static edge changes by a lot but is not on a smooth surface."""
    d0 = np.full((9, 12), 3000, np.uint16)
    d0[:, 6:] = 1500
    d1 = d0.copy()
    d1[4, 5] = 2200                           # flying pixel between the two surfaces
    assert tempdiff(d1, d0, LOOSE.replace(flat=0)).e[4, 5]
    assert not tempdiff(d1, d0, LOOSE).e.any()


def test_flat_prev_for_pixels_that_were_invalid():
    """Invalid -> valid counts only inside a wholly invalid window (dark surfaces flicker)."""
    d1 = np.full((9, 12), 2000, np.uint16)
    d0 = d1.copy()
    d0[4, 4] = 0                              # one dropped-out pixel on a surface
    d0[:, 8:] = 0                             # a region with nothing in range
    td = tempdiff(d1, d0, LOOSE)
    assert not td.e[4, 4]
    assert td.near[4, 9] and td.near[4, 10]
    td = tempdiff(d1, d0, LOOSE.replace(flat_prev=False))
    assert td.near[4, 4]
    td = tempdiff(d1, d0, LOOSE.replace(invalid_far=False))
    assert not td.e.any()


def test_flat_needs_the_window_inside_the_frame():
    q = np.zeros((5, 6), dtype=np.int32)
    f = flat(q, LOOSE)
    assert not f[0].any() and not f[-1].any() and not f[:, 0].any() and not f[:, -1].any()
    assert f[1:-1, 1:-1].all()


# ---- selection

def _td(near, gone=None):
    near = np.asarray(near, dtype=bool)
    gone = np.zeros_like(near) if gone is None else np.asarray(gone, dtype=bool)
    return TempDiff(near | gone, near, None)


def _two_segments(h=6, w=8):
    seg = np.full((h, w), DEFAULT.no_segment, dtype=np.int64)
    seg[:, :4] = 0
    seg[:, 4:] = 4
    t = np.full((h, w), 5)
    return seg, t


def test_seed_needs_more_arrivals_than_departures():
    seg, t = _two_segments()
    p = DEFAULT.replace(width=8, height=6)
    near = np.zeros(seg.shape, bool)
    near[0, 0] = near[1, 5] = True
    gone = np.zeros(seg.shape, bool)
    gone[2, 5] = gone[3, 5] = True
    dp = LOOSE.replace(carry=False)
    sel = select(seg, t, _td(near, gone), None, p, dp)
    assert sel.mask[:, :4].all() and not sel.mask[:, 4:].any()
    sel = select(seg, t, _td(near, gone), None, p, dp.replace(seed_net=False))
    assert sel.mask.all()


def test_carry_keeps_a_still_segment_but_not_uncovered_background():
    seg, t = _two_segments()
    p = DEFAULT.replace(width=8, height=6)
    prev = np.zeros(seg.shape, bool)
    prev[:, :4] = True                        # last frame's person: segment 0
    prev[:3, 4:] = True                       # ... and half of segment 4
    nothing = _td(np.zeros(seg.shape, bool))
    sel = select(seg, t, nothing, prev, p, LOOSE)
    assert sel.mask.all() and sel.carried == 2 and sel.seeds == 0
    gone = np.zeros(seg.shape, bool)
    gone[:, 5] = True                         # segment 4 appeared by getting farther
    sel = select(seg, t, _td(np.zeros(seg.shape, bool), gone), prev, p, LOOSE)
    assert sel.mask[:, :4].all() and not sel.mask[:, 4:].any()
    prev[2, 4] = False                        # now less than half of segment 4 was the person
    sel = select(seg, t, nothing, prev, p, LOOSE)
    assert not sel.mask[:, 4:].any()
    assert not select(seg, t, nothing, prev, p, LOOSE.replace(carry=False)).mask.any()


def test_area_bounds_follow_depth():
    lo, hi = area_bounds(DEFAULT, DETECT_DEFAULT)
    assert len(lo) == DEFAULT.n_iter
    assert all(a >= b for a, b in zip(hi, hi[1:]))          # later firing = farther = fewer px
    # 1.2 m^2 at the depth of firing time 10, by Z^2 / (fx fy)
    from golden.select import band_depth_mm
    z = band_depth_mm(DEFAULT)[10]
    assert abs(hi[10] - 12000 * DETECT_DEFAULT.fxfy / (z / 10) ** 2) <= 1
    lo, hi = area_bounds(DEFAULT, DETECT_DEFAULT.replace(min_area_cm2=0, max_area_cm2=0))
    assert set(lo) == {0} and set(hi) == {65535}


def test_area_bound_rejects_a_wall_sized_segment():
    seg, t = _two_segments()
    p = DEFAULT.replace(width=8, height=6)
    near = np.ones(seg.shape, bool)
    big = DETECT_DEFAULT.replace(min_area_cm2=0, max_area_cm2=100, carry=False)
    t = np.full(seg.shape, 0)                 # nearest band: 100 cm^2 is about 1300 px
    assert select(seg, t, _td(near), None, p, big).mask.all()
    t = np.full(seg.shape, 30)                # 8 m away: 100 cm^2 is under 8 px
    assert not select(seg, t, _td(near), None, p, big).mask.any()


def test_hit_counter_saturates_like_the_hardware():
    p = DEFAULT.replace(width=8, height=6)
    seg = np.zeros((6, 8), dtype=np.int64)    # one segment of 48 pixels
    t = np.full(seg.shape, 5)
    near = np.zeros(seg.shape, bool)
    near.ravel()[:20] = True                  # 20 arrivals
    gone = np.zeros(seg.shape, bool)
    gone.ravel()[20:36] = True                # 16 departures
    dp = LOOSE.replace(carry=False)
    assert select(seg, t, _td(near, gone), None, p, dp).mask.all()       # 20 > 16
    # 4-bit counters stop at 15: 15 > 15 is false, in golden as in the hardware
    assert not select(seg, t, _td(near, gone), None, p, dp.replace(cbits=4)).mask.any()


def test_compact_ids_number_segments_in_raster_order_and_overflow():
    p = DEFAULT.replace(width=32, height=20)
    seg = np.arange(p.pixels).reshape(20, 32)  # every pixel its own segment: 640 of them
    dp = DETECT_DEFAULT.replace(max_segments=256)
    cid, roots, overflow = compact_ids(seg, p, dp)
    assert overflow and roots.tolist() == list(range(255))
    assert cid.ravel()[:255].tolist() == list(range(255))
    assert (cid.ravel()[255:] == -1).all()
    t = np.zeros(seg.shape, dtype=np.int64)
    sel = select(seg, t, _td(np.ones(seg.shape, bool)), None, p,
                 dp.replace(min_area_cm2=0, max_area_cm2=0, min_overlap=1))
    assert sel.overflow and sel.segments == 256
    assert sel.mask.ravel()[:255].all() and not sel.mask.ravel()[255:].any()
    assert (sel.seg.ravel()[255:] == p.no_segment).all()


def test_select_paper_follows_the_foreground_frame():
    seg, _ = _two_segments()
    prev_seg = np.zeros_like(seg)
    p = DEFAULT.replace(width=8, height=6)
    e = np.zeros(seg.shape, bool)
    e[:, 6] = True
    dp = DETECT_DEFAULT.replace(rule="paper", min_overlap=3)
    sel = select_paper(seg, prev_seg, TempDiff(e, e, None), p, dp)   # frame t nearer
    assert sel.foreground_current and sel.mask[:, 4:].all() and not sel.mask[:, :4].any()
    sel = select_paper(seg, prev_seg, TempDiff(e, np.zeros_like(e), None), p, dp)
    assert not sel.foreground_current and sel.mask.all()             # frame t-1's segment 0
    with pytest.raises(ValueError):
        select(seg, np.zeros_like(seg), TempDiff(e, e, None), None, p, dp)


# ---- the stage over clips

def test_a_person_who_stops_moving_stays_detected():
    """Moves for 4 frames, then stands still for 60 (2 s at 30 fps)."""
    frames = mover_frames(12, 24, 64, 4, still_from=4, holes=0.01)
    sels = detect_clip(np.stack(frames), SMALL, LOOSE)
    block = np.zeros((12, 24), bool)
    block[2:10, 10:15] = True
    for k in range(4, 64):
        m = sels[k].mask
        assert (m & block).sum() >= 0.9 * block.sum(), k
        assert (m & ~block).sum() <= 0.1 * block.sum(), k
    no_carry = detect_clip(np.stack(frames), SMALL, LOOSE.replace(carry=False))
    assert not no_carry[40].mask.any()


def test_a_slow_mover_is_seen_against_an_older_reference_frame():
    """A block moving one pixel a frame: between consecutive frames its new column is always an
    edge (no smooth window), so nothing arrives; against a reference frame rewritten every 4
    frames it has moved 2-3 pixels, arrives, and is carried through the frames after each
    rewrite."""
    frames = np.stack(mover_frames(12, 24, 9, 3, step=1, holes=0))
    every, one_dp = LOOSE.replace(ref_every=4), LOOSE.replace(ref_every=1)
    assert [reference_frame(k, every) for k in range(9)] == [None, 0, 0, 0, 0, 4, 4, 4, 4]
    assert [reference_frame(k, one_dp) for k in range(3)] == [None, 0, 1]
    assert reference_frame(7, every.replace(rule="paper")) == 6
    one = detect_clip(frames, SMALL, one_dp)
    assert not any(s.n_near or s.person_pixels for s in one)
    four = detect_clip(frames, SMALL, every)
    assert [s.n_near > 0 for s in four] == [False, False, True, True, True, False, True, True,
                                            True]
    assert all(s.person_pixels >= 40 for s in four[2:])      # the block's 8 x 5 pixels


def test_detect_stream_follows_the_framing_rule():
    frames = mover_frames(12, 24, 3, 5)
    d, f, l = beats_of(frames)
    cut, refs, sels = detect_stream(d, f, l, SMALL, LOOSE)
    assert len(cut) == len(refs) == len(sels) == 3
    whole = detect_clip(np.stack(frames), SMALL, LOOSE)
    for a, b in zip(sels, whole):
        assert np.array_equal(a.mask, b.mask)
    # a frame cut short: the rest is invalid, and the next frame is compared with it
    keep = np.ones(d.size, bool)
    keep[SMALL.pixels // 2:SMALL.pixels] = False
    d2, f2, l2 = d[keep], f[keep], l[keep]
    l2[SMALL.pixels // 2 - 1] = True
    cut, _, sels = detect_stream(d2, f2, l2, SMALL, LOOSE)
    assert cut[0].short and (cut[0].depth.ravel()[SMALL.pixels // 2:] == 0).all()
    assert len(sels) == 3


def test_floor_gate_separates_feet_from_the_floor():
    """A block standing on a floor band at its own depth: without the gate the floor joins its
    segment and the person mask; with it, the floor (and the block's last row on it) is gone."""
    frames = np.stack(mover_frames(12, 24, 6, 6, holes=0, block_mm=2040))
    floor = np.zeros((12, 24), bool)
    floor[9:] = True
    off = detect_clip(frames, SMALL, LOOSE)
    assert (off[5].mask & floor).sum() > 24
    rows = tuple([NO_FLOOR] * 9 + [2000] * 3)
    on = detect_clip(frames, SMALL, LOOSE.replace(floor=rows))
    assert not (on[5].mask & floor).any()
    assert on[5].mask[2:9].sum() >= 0.9 * 5 * 7


def test_selection_cell_code_fits_ten_bits_at_the_defaults():
    """The hardware's per-pixel code (segment number, or a firing time for a pixel without
    one) is 10 bits at the defaults, so a cell with the stimulus is 18 bits: two block RAMs a
    bank (docs/chip.md 6). 1024 segments would need 11."""
    assert DETECT_DEFAULT.code_bits(DEFAULT.never) == 10
    assert DETECT_DEFAULT.replace(max_segments=1024).code_bits(DEFAULT.never) == 11
    assert DETECT_DEFAULT.replace(max_segments=256).code_bits(DEFAULT.never) == 9
