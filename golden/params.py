"""The one parameter object shared by the golden model, the hardware and the host.

Nothing here imports Amaranth: the hardware reads these numbers, never the other way round.
"""

from dataclasses import asdict, dataclass, fields

__all__ = ["PcnnParams", "DEFAULT"]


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
