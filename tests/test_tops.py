"""Every top-level design elaborates and converts to Verilog (as Amaranth's example tests do).
The full-size PCNN engine is converted by the co-simulation tests."""

import pytest

from golden.params import DEFAULT
from hw.tops import TOPS, make_top, verilog_of


@pytest.mark.parametrize("name", list(TOPS))
def test_top_converts(name):
    v = verilog_of(name, DEFAULT.replace(width=20, height=9))
    assert f"module {name}(" in v


def test_unknown_top():
    with pytest.raises(ValueError, match="unknown top"):
        make_top("nope")


# --- block-RAM inventory (pcnnpose synth --inventory) ------------------------------------

def test_dp16kd_estimate_per_memory():
    from hw.synth import _dp16kd
    assert _dp16kd(23, 2048, 4) == 3 * 2        # 2048 x 9 mode, three wide; two copies
    assert _dp16kd(23, 2048, 1) == 3
    assert _dp16kd(1, 25344, 1) == 2             # 16384 x 1, twice
    assert _dp16kd(120, 2048, 1) == 14           # 2048 x 9: 14 side by side
    assert _dp16kd(12, 256, 1) == 1 and _dp16kd(6, 256, 1) == 0   # 3072 vs 1536 bits
    assert _dp16kd(120, 40, 1) == 0              # a line buffer: LUT RAM, as Yosys maps it


def test_inventory_lists_the_frame_store_and_sums_in_the_cli(tmp_path, capsys):
    import dataclasses
    import json

    from golden.params import DEFAULT
    from hw.synth import memory_inventory
    from hw.tops import make_top
    from sim.cli import main
    p = dataclasses.replace(DEFAULT, width=32, height=24, lanes=2)
    rows = memory_inventory(make_top("detect", p))
    paths = [r["path"] for r in rows]
    assert any(".pcnn." in q for q in paths) and any(".select." in q for q in paths)
    assert all(r["width"] > 0 and r["depth"] > 0 and r["read_ports"] >= 1 for r in rows)
    assert [r["dp16kd"] for r in rows] == sorted((r["dp16kd"] for r in rows), reverse=True)
    out = tmp_path / "inv.json"
    assert main(["synth", "--top", "top", "--inventory", "--width", "32", "--height", "24",
                 "--json", str(out)]) == 0
    j = json.loads(out.read_text())
    assert j["dp16kd"] == sum(r["dp16kd"] for r in j["memories"]) > 0
    assert "DP16KD of the LFE5U-85F's 208" in capsys.readouterr().out


def test_selection_cells_take_two_block_rams_a_bank_at_full_size():
    """The selection's per-pixel cells hold the 10-bit code and the stimulus, no firing time:
    18 bits, two block RAMs per 2048-pixel bank (docs/chip.md 6). A cell that carried the
    firing time again would be 24 bits, three a bank."""
    from golden.params import DEFAULT
    from hw.synth import memory_inventory
    from hw.tops import make_top
    rows = memory_inventory(make_top("detect", DEFAULT))
    cells = [r for r in rows if ".select.cells." in r["path"]]
    assert len(cells) == 13 and all(r["width"] == 18 for r in cells)
    assert sum(r["dp16kd"] for r in cells) == 12 * 2 + 1
