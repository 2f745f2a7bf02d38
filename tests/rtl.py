"""The ``rtl_*`` side of the ``ref_*`` / ``rtl_*`` pairs: the hardware in Amaranth's simulator,
frames in, NumPy out (through the same backend and result splitting as ``pcnnpose sim``)."""

from sim.host import beats_of, split_results
from sim.pysim import AmaranthSim

__all__ = ["beats_of", "rtl_pcnn_stream", "rtl_pcnn"]


def rtl_pcnn_stream(params, depth, first, last, n_frames, **stalls):
    """Stream beats into the PCNN engine; returns one dict per frame (``t``, ``seg`` and the
    summary fields). ``stalls``: ``in_gap``, ``out_stall``, ``sum_stall`` (probabilities per
    cycle) and ``seed``."""
    out, sums, _ = AmaranthSim("pcnn", params).run(depth, first, last, n_frames, **stalls)
    return split_results(out, sums, params)


def rtl_pcnn(params, frames, **stalls):
    return rtl_pcnn_stream(params, *beats_of(frames), len(frames), **stalls)
