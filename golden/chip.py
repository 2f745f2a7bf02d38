"""The whole chip as the golden model sees it: one configuration object for every stage, the
per-frame error flags, and the reference output of the full pipeline for a stream of beats.

The chip (``hw/top.py``) is the body-part pipeline (floor gate, temporal difference, PCNN,
selection, summed-area table, feature bins, leaf ROM, key-point sums) plus a frame counter and
an error-flag byte in its per-frame summary. This module is what it must equal.
"""

from dataclasses import dataclass, field

import numpy as np

from .params import DEFAULT, DETECT_DEFAULT, DetectParams, PcnnParams

__all__ = ["ChipConfig", "FLAGS", "FLAG_BITS", "frame_flags", "ChipFrame", "run_chip",
           "FRAME_BITS"]

#: The error flags of the chip's summary, bit 0 first. ``short``: the frame ended early (a
#: ``last`` too soon or a new ``first``), the rest is invalid pixels; ``long``: the final pixel
#: had no ``last`` (the beats after it are dropped); ``dropped``: beats without ``first`` were
#: dropped before this frame; ``unconverged``: the PCNN ran out of sweeps (its outputs are the
#: state reached); ``overflow``: more segments than the selection's table holds (the rest are
#: not the person).
FLAGS = ("short", "long", "dropped", "unconverged", "overflow")
FLAG_BITS = 8

#: Width of the summary's frame counter (frames since reset, wrapping).
FRAME_BITS = 16


@dataclass(frozen=True)
class ChipConfig:
    """Everything a chip is built from: frame geometry and PCNN constants, the detection
    constants (with the floor table of the camera mounting), and the body-part tree's tables
    (``golden.tree.Tables``, already scaled for the camera's focal lengths). ``tables=None``
    means the shipped model at the SR4000's nominal focal lengths."""

    params: PcnnParams = DEFAULT
    dp: DetectParams = DETECT_DEFAULT
    tables: object = field(default=None, compare=False)

    def resolved(self):
        """This configuration with ``tables`` filled in."""
        if self.tables is not None:
            return self
        from .features import nominal_focal
        from .tree import Model
        return ChipConfig(self.params, self.dp,
                          Model.load().tables(*nominal_focal(self.params), self.params))


def frame_flags(frame, ref, sel, params: PcnnParams = DEFAULT):
    """The flag byte of one frame: ``frame`` as ``golden.pcnn.split_stream`` cut it, ``ref`` its
    PCNN result, ``sel`` its selection."""
    on = (frame.short, frame.long, frame.dropped > 0, not ref.converged, sel.overflow)
    return sum(1 << k for k, v in enumerate(on) if v)


@dataclass
class ChipFrame:
    """The reference output of one frame."""

    frame: object       # golden.pcnn.StreamFrame
    pcnn: object        # golden.pcnn.PcnnResult
    sel: object         # golden.select.Selection
    parts: object       # golden.tree.PartsResult
    sums: object        # golden.keypoints.KeySums
    flags: int
    index: int          # frames since reset, modulo 2**FRAME_BITS


def run_chip(depth, first, last, config: ChipConfig = None):
    """What the chip outputs for a stream of beats after a reset: a :class:`ChipFrame` per frame
    (a frame still open when the beats end is not returned)."""
    from .keypoints import part_sums
    from .select import detect_stream, gate
    from .tree import classify
    cfg = (config or ChipConfig()).resolved()
    p = cfg.params
    cut, refs, sels = detect_stream(np.asarray(depth), np.asarray(first), np.asarray(last), p,
                                    cfg.dp)
    out = []
    for k, (f, r, s) in enumerate(zip(cut, refs, sels)):
        prt = classify(gate(f.depth, cfg.dp), s.mask, cfg.tables, p)
        out.append(ChipFrame(f, r, s, prt, part_sums(prt.part, prt.weight, r.s),
                             frame_flags(f, r, s, p), k % (1 << FRAME_BITS)))
    return out
