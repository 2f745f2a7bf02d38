"""Stream payloads and memory words, defined once and shared by the hardware, the host and tests.

Pack and unpack with the layouts (``layout.const({...}).as_value().value`` / :func:`unpack`);
never with hand-written bit offsets.
"""

from amaranth.lib import data

from golden.params import PcnnParams

__all__ = ["depth_in_layout", "pcnn_word_layout", "pcnn_out_layout", "pcnn_summary_layout",
           "ramp_layout", "field_offsets", "detect_out_layout", "diff_count_layout",
           "detect_summary_layout", "parts_out_layout", "part_label_layout",
           "parts_summary_layout", "parts_top_summary_layout", "keypoint_summary_layout",
           "chip_summary_layout"]


#: One depth pixel of the input stream, raster order; ``first`` on pixel 0, ``last`` on the final.
depth_in_layout = data.StructLayout({
    "depth": 16,
    "first": 1,
    "last": 1,
})


def pcnn_word_layout(params: PcnnParams):
    """A pixel of the PCNN frame store: stimulus, firing time and segment label."""
    return data.StructLayout({
        "s": 8,
        "t": params.t_bits,
        "lab": params.seg_bits,
    })


def pcnn_out_layout(params: PcnnParams):
    """One pixel of the PCNN result stream: firing time, canonical segment id and the pixel's
    stimulus (its depth as nearness, ``golden.pcnn.stimulus``) for the stages after it."""
    return data.StructLayout({
        "t": params.t_bits,
        "seg": params.seg_bits,
        "s": 8,
        "first": 1,
        "last": 1,
    })


def ramp_layout(params: PcnnParams):
    """An entry of the threshold-ramp table: first spontaneous and first linking iteration."""
    return data.StructLayout({"t0": params.t_bits, "t1": params.t_bits})


#: Per-frame summary of the PCNN stage.
pcnn_summary_layout = data.StructLayout({
    "sweeps": 8,        # relaxation sweeps used, the first (ingest) sweep included
    "converged": 1,     # 0: max_sweeps ran out; the outputs are the state reached
    "short": 1,         # the frame ended early (`last` too soon or a new `first`)
    "long": 1,          # the final pixel had no `last`
    "dropped": 16,      # beats dropped while waiting for this frame's `first` (saturating)
    "cycles": 32,       # clock cycles from the first pixel accepted to the last pixel sent
    "stalls": 32,       # of those, cycles lost to input gaps and output backpressure
})


def field_offsets(layout):
    """``{name: (offset, width)}`` of a flat StructLayout, for host-side numpy (un)packing."""
    return {name: (f.offset, f.width) for name, f in layout}


def detect_out_layout(params: PcnnParams):
    """One pixel of the detection stage's result stream: firing time, segment id, person bit
    and stimulus."""
    return data.StructLayout({
        "t": params.t_bits,
        "seg": params.seg_bits,
        "person": 1,
        "s": 8,
        "first": 1,
        "last": 1,
    })


#: The temporal difference's per-frame counts, handed to the selection stage.
diff_count_layout = data.StructLayout({"near": 16, "far": 16})


def detect_summary_layout(dp):
    """Per-frame summary of the detection top: the PCNN summary, then the detection fields."""
    fields = {name: f.shape for name, f in pcnn_summary_layout}
    fields.update({
        "fg_current": 1,    # the paper's foreground decision: D(t) nearer on most of E
        "n_near": 16,       # E pixels where frame t is nearer
        "n_far": 16,        # E pixels where frame t-1 is nearer
        "person_pixels": 16,  # person pixels
        "segments": dp.id_bits + 1,  # segments in the frame, counted up to max_segments
        "overflow": 1,      # more than max_segments - 1 segments (the rest are not the person)
        "d_cycles": 32,     # selection stage: cycles from its first input pixel to its last output
        "d_stalls": 32,     # of those, cycles without input (collect) or with output held (emit)
    })
    return data.StructLayout(fields)


def parts_out_layout(params: PcnnParams):
    """One pixel of the body-part top's result stream: the detection fields and the pixel's
    body part (0 off the person) and weight (0 off the person)."""
    return data.StructLayout({
        "t": params.t_bits,
        "seg": params.seg_bits,
        "person": 1,
        "s": 8,
        "part": 4,
        "weight": 8,
        "first": 1,
        "last": 1,
    })


#: One classified ROI pixel, from the part stage to the merge (raster order of the ROI).
part_label_layout = data.StructLayout({"part": 4, "weight": 8})


#: Per-frame summary of the body-part stage.
parts_summary_layout = data.StructLayout({
    "bucket": 6,        # scale bucket: (nearness sum // ROI pixels) >> 2; 0 when the ROI is empty
    "roi_pixels": 16,   # pixels classified (person and a valid depth)
    "near_sum": 24,     # their nearness sum
    "p_cycles": 32,     # cycles from the first table-building pixel to the summary
    "p_stalls": 32,     # of those, cycles without input (building) or output room (classifying)
})


def parts_top_summary_layout(dp, params: PcnnParams | None = None):
    """Per-frame summary of the body-part top: the detection summary, the part stage's, then
    the key-point sums."""
    fields = {name: f.shape for name, f in detect_summary_layout(dp)}
    fields.update({name: f.shape for name, f in parts_summary_layout})
    if params is not None:
        fields.update({name: f.shape for name, f in keypoint_summary_layout(params)})
    return data.StructLayout(fields)


def keypoint_summary_layout(params: PcnnParams):
    """Per-frame key-point sums (``golden.keypoints``), per part in DESIGN.md 2 order: ``kw_*``
    sum of weights, ``ku_*`` / ``kv_*`` weighted column / row sums, ``ks_*`` weighted
    stimulus sum."""
    from golden.keypoints import sum_bits
    from golden.tree import PART_NAMES
    wb, mb = sum_bits(params)
    fields = {}
    for prefix, bits in (("kw", wb), ("ku", mb), ("kv", mb), ("ks", mb)):
        fields.update({f"{prefix}_{name}": bits for name in PART_NAMES})
    return data.StructLayout(fields)


def chip_summary_layout(dp, params: PcnnParams):
    """Per-frame summary of the whole chip (``hw/top.py``): the body-part top's summary, the
    frame counter (frames since reset, wrapping) and the error flags (``golden.chip.FLAGS``,
    bit 0 first)."""
    from golden.chip import FLAG_BITS, FRAME_BITS
    fields = {name: f.shape for name, f in parts_top_summary_layout(dp, params)}
    fields.update({"frame": FRAME_BITS, "flags": FLAG_BITS})
    return data.StructLayout(fields)
