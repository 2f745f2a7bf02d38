"""The one parameter object shared by the golden model, the hardware and the host.

Nothing here imports Amaranth: the hardware reads these numbers, never the other way round.
"""

from dataclasses import asdict, dataclass, fields

__all__ = ["PcnnParams", "DEFAULT", "DetectParams", "DETECT_DEFAULT"]


def _bits(n):
    """Bits needed to hold the unsigned value ``n``."""
    return max(1, int(n).bit_length())


@dataclass(frozen=True)
class PcnnParams:
    """Frame geometry, stimulus mapping and PCNN network constants.

    Stimulus (8 bits, nearer = larger, 0 = invalid and never fires)::

        S = 0                                              if depth == 0
        S = max(1, 255 - min(255, max(0, depth - near_mm) >> shift))   otherwise

    Threshold ramp ``theta[n] = theta0 - n*delta`` for ``n = 0 .. n_iter-1``; ``T = n_iter`` means
    "never fired". A neuron fires spontaneously when ``S >= theta[n]``; it is captured through
    fast linking when ``S + beta >= theta[n]`` and an 8-neighbour ``j`` with ``|S - S_j| <= tau``
    has fired (in this iteration or before).

    ``max_sweeps`` bounds the hardware's relaxation sweeps (and the golden sweep model's); a frame
    that needs more is flagged as not converged. ``lanes`` is how many pixels the hardware updates
    per clock in its sweeps (1, 2 or 4); it changes the cycle count, never a result.
    """

    width: int = 176
    height: int = 144
    near_mm: int = 500
    shift: int = 5
    theta0: int = 255
    delta: int = 8
    n_iter: int = 32
    beta: int = 24
    tau: int = 3
    max_sweeps: int = 64
    lanes: int = 2

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, int) or isinstance(v, bool):
                raise TypeError(f"PcnnParams.{f.name} must be an int, not {v!r}")
        if self.width < 3 or self.height < 3:
            raise ValueError(f"frame must be at least 3x3, not {self.width}x{self.height}")
        if self.width * self.height >= (1 << 16) - 1:
            raise ValueError(f"frame {self.width}x{self.height} too large: segment ids are 16-bit")
        if not 0 <= self.near_mm < 65536:
            raise ValueError(f"near_mm must be in 0..65535, not {self.near_mm}")
        if not 0 <= self.shift <= 15:
            raise ValueError(f"shift must be in 0..15, not {self.shift}")
        if not 1 <= self.n_iter <= 63:
            raise ValueError(f"n_iter must be in 1..63, not {self.n_iter}")
        if self.delta < 0:
            raise ValueError(f"delta must be >= 0, not {self.delta}")
        if not 1 <= self.theta0 <= 255:
            raise ValueError(f"theta0 must be in 1..255, not {self.theta0}")
        # An invalid pixel has S = 0; it must never reach the ramp, so every threshold stays >= 1.
        if self.theta0 - (self.n_iter - 1) * self.delta < 1:
            raise ValueError(
                f"threshold ramp reaches {self.theta0 - (self.n_iter - 1) * self.delta} < 1 "
                f"(theta0={self.theta0}, delta={self.delta}, n_iter={self.n_iter})")
        if not 0 <= self.beta <= 255:
            raise ValueError(f"beta must be in 0..255, not {self.beta}")
        if not 0 <= self.tau <= 255:
            raise ValueError(f"tau must be in 0..255, not {self.tau}")
        if not 1 <= self.max_sweeps <= 255:
            raise ValueError(f"max_sweeps must be in 1..255, not {self.max_sweeps}")
        if self.lanes not in (1, 2, 4):
            raise ValueError(f"lanes must be 1, 2 or 4, not {self.lanes}")

    # Derived widths, used by the hardware layouts.
    @property
    def pixels(self):
        return self.width * self.height

    @property
    def never(self):
        """The firing time of a neuron that never fires."""
        return self.n_iter

    @property
    def t_bits(self):
        return _bits(self.n_iter)

    @property
    def seg_bits(self):
        return 16

    @property
    def no_segment(self):
        """Segment id of pixels that never fired (invalid depth or below the ramp)."""
        return (1 << self.seg_bits) - 1

    def theta(self, n):
        return self.theta0 - n * self.delta

    def replace(self, **kw):
        d = asdict(self)
        unknown = set(kw) - set(d)
        if unknown:
            raise TypeError(f"unknown PcnnParams field(s): {', '.join(sorted(unknown))}")
        d.update(kw)
        return PcnnParams(**d)

    def to_dict(self):
        return asdict(self)


DEFAULT = PcnnParams()


NEURON_STAGES = 6
"""Pipeline stages of the PCNN engine's neuron datapath (``hw.pcnn.Neuron.LATENCY``; 5 until
session 36). The engine's lag and its narrowest frame follow from it."""


def min_width(lanes):
    """The narrowest frame the PCNN engine takes with ``lanes`` lanes: the groups between its
    window and its last stage (the neuron's stages, the lane composition, the link tests'
    preparation) and two more must fit in a row (``hw.pcnn.PcnnEngine.width_problem``)."""
    compose = max(1, (lanes - 1).bit_length())
    return lanes * (NEURON_STAGES + compose + 1 + 2)


def default_lanes(width):
    """The lane count the commands use when none is given: 4 where the engine can take it (a
    width that is a multiple of 4 and at least ``min_width(4)``, 44), else 2 (even and at least
    20), else 1. Four lanes take the PCNN engine, the whole chip's slowest stage, from about 5.8
    to 4.0 cycles per pixel at full size (docs/chip.md 6). ``DEFAULT`` itself keeps 2 (the lane
    count of every small-frame test and of the engine's own synthesis figure)."""
    for lanes in (4, 2):
        if width >= min_width(lanes) and width % lanes == 0:
            return lanes
    return 1


def command_params(width=None, height=None, lanes=None):
    """``DEFAULT`` with the given geometry and lanes, the lanes :func:`default_lanes` of the
    width when not given: the parameters the commands (sim, synth, bitstream, bench, soak) run
    with."""
    w = DEFAULT.width if width is None else width
    h = DEFAULT.height if height is None else height
    return DEFAULT.replace(width=w, height=h, lanes=default_lanes(w) if lanes is None else lanes)


@dataclass(frozen=True)
class DetectParams:
    """Constants of the detection stage: floor gate, temporal difference (DESIGN.md 3.1) and
    person selection (3.3). The numbers were chosen on the paper preset's training clips only
    (docs/detection.md). Every switch here exists in the golden model and in the hardware,
    except ``rule = "paper"`` (the paper's own rule, kept in golden as the baseline).

    Floor gate (``golden.floor``): ``floor`` holds one depth threshold per row (empty: off); a
    pixel with ``depth >= floor[v]`` is on or within ``floor_mm`` of the floor and is set
    invalid before anything else sees it.

    Temporal difference, with ``Q(d) = qmax`` for invalid ``d`` (or ``d = 0``) else
    ``min(d >> q, qmax - 1)``, ``qmax = 2**qbits - 1``::

        raw  = |Q(D(t)) - Q(D(t-1))| > thr          (thr = 0: the paper's XOR of truncated depths)
        raw &= flat_t                               (flat > 0: max - min of Q(D(t)) over the 3x3
                                                     window, inside the frame, is <= flat)
        raw &= flat_p | Q(D(t-1)) != qmax           (flat_prev: the same test on D(t-1), asked
                                                     only of pixels that were invalid)
        raw &= Q(D(t)) != qmax & Q(D(t-1)) != qmax  (only without invalid_far)
        E = raw;  near = E & Q(D(t)) < Q(D(t-1));  gone = E & ~near

    ``D(t-1)`` is the *reference frame*: with ``ref_every = N`` the frame store is rewritten
    only by the frames whose index since reset is a multiple of N, so frame t is compared with
    frame ``N * ((t - 1) // N)`` (N = 1: the previous frame, the paper). A person who moves a
    fraction of a pixel a frame (standing still, far away) has moved a few pixels after N
    frames; the hardware keeps the same single frame store. ``rule = "paper"`` always compares
    consecutive frames.

    ``flat``: mixed ("flying") pixels flicker at every depth edge from frame to frame, so a change
    counts only where frame t has a smooth surface. ``flat_prev``: dark or distant surfaces drop
    in and out of validity; an invalid pixel counts as "nothing there before" only inside a
    wholly invalid window. ``invalid_far``: an invalid pixel reads as the farthest depth, so a
    person stepping in front of an out-of-range wall arrives.

    Selection, per segment ``s`` of frame t's PCNN segmentation (firing time ``T[s]``):
    ``size`` pixels, ``hit`` pixels in ``near``, ``gone`` pixels in ``gone`` (both saturating at
    ``2**cbits - 1``), ``kept`` pixels inside the previous frame's person mask.

    * seed:  ``hit >= min_overlap`` and (``seed_net``) ``hit > gone`` and
      ``lo[T] <= size <= hi[T]``: the mover arrived here, and it is person-sized;
    * carry: ``kept << carry_shift >= size`` and ``gone <= carry_gone`` (with ``carry_frac = f >
      0`` instead ``gone << f <= size``) and ``size <= hi[T]``:
      mostly inside last frame's mask (a person who stopped moving stays found) but not
      background the person has just uncovered (that appears by getting farther).

    * tall (``tall`` not empty): once last frame's mask has a pixel (someone is found), a seed
      with no pixel in that mask (``kept = 0``) must also have a pixel at least ``tall_mm``
      above the floor: ``tall`` holds each row's stimulus range of such pixels
      (``golden.floor.tall_rows``, from the camera mounting like ``floor``; empty: off). A
      moved chair or box, a rolling ball or a robot vacuum is not that tall; a person who is
      already found (falling, lying down) is not asked, nor anyone while nobody is found.

    ``lo``/``hi`` are ``min_area_cm2``/``max_area_cm2`` (0: off) as pixel counts per firing
    time, ``golden.select.area_bounds`` (``fxfy``: the focal lengths' product, pixels^2).
    Segments are numbered in raster order of their first pixel; past ``max_segments - 1`` of
    them a frame has ``overflow`` set and the rest are never the person (reported as segment
    ``no_segment``). The default 992 (= 1024 - 32) leaves room in a 10-bit code for the 33
    firing times of the pixels without a number (``code_bits``): the hardware's per-pixel
    cells are then 18 bits, two block RAMs a bank instead of three (no frame of the paper
    preset's training split has more than 831 segments).
    """

    q: int = 4
    qbits: int = 9
    thr: int = 24
    flat: int = 24
    flat_prev: bool = True
    invalid_far: bool = True
    min_overlap: int = 1
    seed_net: bool = True
    carry: bool = True
    carry_shift: int = 1
    carry_gone: int = 4
    carry_frac: int = 6
    min_area_cm2: int = 300
    max_area_cm2: int = 12000
    fxfy: int = 50860
    cbits: int = 8
    max_segments: int = 992
    floor: tuple = ()
    rule: str = "pixel"
    ref_every: int = 6
    tall_mm: int = 1000
    tall: tuple = ()

    _BOOLS = ("flat_prev", "invalid_far", "seed_net", "carry")

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name in self._BOOLS:
                if not isinstance(v, bool):
                    raise TypeError(f"DetectParams.{f.name} must be a bool, not {v!r}")
            elif f.name == "rule":
                if v not in ("pixel", "paper"):
                    raise ValueError(f"DetectParams.rule must be 'pixel' or 'paper', not {v!r}")
            elif f.name == "floor":
                if not isinstance(v, tuple) or not all(
                        isinstance(x, int) and not isinstance(x, bool) and 0 <= x <= 0xFFFF
                        for x in v):
                    raise TypeError("DetectParams.floor must be a tuple of ints in 0..65535 "
                                    "(one depth threshold per row), or ()")
            elif f.name == "tall":
                if not isinstance(v, tuple) or not all(
                        isinstance(r, tuple) and len(r) == 2 and all(
                            isinstance(x, int) and not isinstance(x, bool) and 0 <= x <= 255
                            for x in r) for r in v):
                    raise TypeError("DetectParams.tall must be a tuple of (lo, hi) pairs of ints "
                                    "in 0..255 (one stimulus range per row), or ()")
            elif not isinstance(v, int) or isinstance(v, bool):
                raise TypeError(f"DetectParams.{f.name} must be an int, not {v!r}")
        if not 0 <= self.q <= 15:
            raise ValueError(f"q must be in 0..15, not {self.q}")
        if not 2 <= self.qbits <= 16:
            raise ValueError(f"qbits must be in 2..16, not {self.qbits}")
        if not 0 <= self.thr < self.qmax:
            raise ValueError(f"thr must be in 0..{self.qmax - 1}, not {self.thr}")
        if not 0 <= self.flat < self.qmax:
            raise ValueError(f"flat must be in 0..{self.qmax - 1}, not {self.flat}")
        if not 1 <= self.cbits <= 16:
            raise ValueError(f"cbits must be in 1..16, not {self.cbits}")
        if not 1 <= self.min_overlap <= self.cmax:
            raise ValueError(f"min_overlap must be in 1..{self.cmax}, not {self.min_overlap}")
        if not 0 <= self.carry_gone <= self.cmax:
            raise ValueError(f"carry_gone must be in 0..{self.cmax}, not {self.carry_gone}")
        if not 0 <= self.carry_frac <= 12:
            raise ValueError(f"carry_frac must be in 0..12, not {self.carry_frac}")
        if not 0 <= self.carry_shift <= 8:
            raise ValueError(f"carry_shift must be in 0..8, not {self.carry_shift}")
        for name in ("min_area_cm2", "max_area_cm2"):
            if not 0 <= getattr(self, name) < 1 << 20:
                raise ValueError(f"{name} must be in 0..{(1 << 20) - 1}")
        if not 1 <= self.ref_every <= 255:
            raise ValueError(f"ref_every must be in 1..255, not {self.ref_every}")
        if not 0 <= self.tall_mm < 10000:
            raise ValueError(f"tall_mm must be in 0..9999 (0: off), not {self.tall_mm}")
        if self.fxfy < 1:
            raise ValueError(f"fxfy must be >= 1, not {self.fxfy}")
        if not 16 <= self.max_segments <= 4096:
            raise ValueError(f"max_segments must be in 16..4096, not {self.max_segments}")

    @property
    def qmax(self):
        return (1 << self.qbits) - 1

    @property
    def cmax(self):
        """Saturation value of the hit and gone counters."""
        return (1 << self.cbits) - 1

    @property
    def id_bits(self):
        return (self.max_segments - 1).bit_length()

    def code_bits(self, never):
        """Bits of the selection hardware's per-pixel code: segment numbers ``0 ..
        max_segments - 2``, then ``max_segments - 1 + T`` for a pixel without a number (firing
        time ``T``, ``never`` if it did not fire), so the firing time need not be stored per
        pixel. 10 bits for the default 992 segments and 32 ramp steps."""
        return (self.max_segments - 1 + never).bit_length()

    def replace(self, **kw):
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        unknown = set(kw) - set(d)
        if unknown:
            raise TypeError(f"unknown DetectParams field(s): {', '.join(sorted(unknown))}")
        d.update(kw)
        if isinstance(d["floor"], list):
            d["floor"] = tuple(int(x) for x in d["floor"])
        if isinstance(d["tall"], list):
            d["tall"] = tuple(tuple(int(x) for x in r) for r in d["tall"])
        return DetectParams(**d)

    def to_dict(self):
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d["floor"] = list(self.floor)
        d["tall"] = [list(r) for r in self.tall]
        return d


DETECT_DEFAULT = DetectParams()
