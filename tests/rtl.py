"""The ``rtl_*`` side of the ``ref_*`` / ``rtl_*`` pairs: the hardware in Amaranth's simulator,
frames in, NumPy out (through the same backend and result splitting as ``pcnnpose sim``)."""

import hw.pcnn
from sim.host import beats_of, split_results
from sim.pysim import AmaranthSim

__all__ = ["beats_of", "rtl_pcnn_stream", "rtl_pcnn", "store_collisions"]


def rtl_pcnn_stream(params, depth, first, last, n_frames, **stalls):
    """Stream beats into the PCNN engine; returns one dict per frame (``t``, ``seg`` and the
    summary fields). ``stalls``: ``in_gap``, ``out_stall``, ``sum_stall`` (probabilities per
    cycle) and ``seed``."""
    out, sums, _ = AmaranthSim("pcnn", params).run(depth, first, last, n_frames, **stalls)
    return split_results(out, sums, params)


def rtl_pcnn(params, frames, **stalls):
    return rtl_pcnn_stream(params, *beats_of(frames), len(frames), **stalls)


def store_collisions(monkeypatch, poison=False):
    """Count, per ``hw.pcnn.BankedStore`` elaborated from now on, the cycles in which a read is
    issued at the address whose write lands then (``w_en`` the cycle before at that address),
    and per ``hw.pcnn.unchecked_memory`` the cycles in which a read is issued at the address
    written then: returns ``(watch, counts)``. Pass ``watch`` to ``AmaranthSim.run``;
    ``counts`` maps each store (and each memory's name) to ``[collisions, cycles]``.
    ``poison``: the stores built with ``rw_check=False``, and the unchecked memories, return
    such a read's word inverted (``hw.pcnn.POISON_COLLISIONS``)."""
    stores = []
    memories = []
    orig = hw.pcnn.BankedStore.elaborate

    def elaborate(self, platform):
        m = orig(self, platform)
        stores.append(self)
        return m

    monkeypatch.setattr(hw.pcnn.BankedStore, "elaborate", elaborate)
    monkeypatch.setattr(hw.pcnn, "POISON_COLLISIONS", poison)
    monkeypatch.setattr(hw.pcnn, "UNCHECKED_MEMORIES", memories)
    counts = {}

    def watch(dut):
        mine = list(stores)
        mems = list(memories)
        stores.clear()
        memories.clear()

        async def bench(ctx):
            sigs = [v for s in mine for v in (s.en, s.r_addr, s._wa, s._we)]
            sigs += [v for _, rd, wr in mems for v in (rd.en, rd.addr, wr.en, wr.addr)]
            for s in mine:
                counts[s] = [0, 0]
            for name, _, _ in mems:
                counts[name] = [0, 0]
            async for _, _, *v in ctx.tick().sample(*sigs):
                for k, s in enumerate(mine):
                    en, ra, wa, we = v[4 * k:4 * k + 4]
                    counts[s][1] += 1
                    counts[s][0] += bool(en & 1 and we and ra == wa)
                for k, (name, _, _) in enumerate(mems, start=len(mine)):
                    ren, ra, wen, wa = v[4 * k:4 * k + 4]
                    counts[name][1] += 1
                    counts[name][0] += bool(ren and wen and ra == wa)
        return bench
    return watch, counts
