"""Icarus Verilog as a host backend: the same call and results as ``hw.vsim.VerilatorSim``, with a
generated Verilog testbench that streams a whole clip from a file (seeded input gaps and output
stalls, xorshift32) and writes every output beat to files. Slower than Verilator; for small
checks and a second opinion on the same Verilog."""

import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from golden.params import DEFAULT, DETECT_DEFAULT, PcnnParams

from .layouts import depth_in_layout
from .toolchain import (
    BUILD,
    ToolError,
    build_lock,
    config_hash,
    design_sources,
    for_icarus,
    have_icarus,
    run_tool,
)
from .vsim import pack, timeout_cycles, unpack, words_of

__all__ = ["IcarusSim"]

_TESTBENCH = """`timescale 1ns/1ps
module tb;
  reg clk = 0, rst = 1;
  reg i_valid = 0;
  reg [{iw}-1:0] i_payload = 0;
  wire i_ready, o_valid, s_valid;
  reg o_ready = 0, s_ready = 0;
  wire [{ow}-1:0] o_payload;
  wire [{sw}-1:0] s_payload;
  {top} dut(.clk(clk), .rst(rst),
    .i__valid(i_valid), .i__ready(i_ready), .i__payload(i_payload),
    .o__valid(o_valid), .o__ready(o_ready), .o__payload(o_payload),
    .summary__valid(s_valid), .summary__ready(s_ready), .summary__payload(s_payload));

  reg [8*1024-1:0] in_path, out_path, sum_path, vcd_path;
  integer fin, fout, fsum, r, frames, got, max_cycles, cycle, gap, ostall, sstall, seed;
  reg [31:0] rng_i, rng_o, rng_s;
  reg [{iw}-1:0] beat;
  reg taken = 0, eof = 0;

  function [31:0] xs(input [31:0] x);
    reg [31:0] y;
    begin y = x ^ (x << 13); y = y ^ (y >> 17); xs = y ^ (y << 5); end
  endfunction

  task finish;
    begin
      $fclose(fout); $fclose(fsum);
      $display("CYCLES %0d FRAMES %0d", cycle, got);
      $finish;
    end
  endtask

  always #5 clk = ~clk;

  initial begin
    if (!$value$plusargs("in=%s", in_path) || !$value$plusargs("out=%s", out_path) ||
        !$value$plusargs("sum=%s", sum_path) || !$value$plusargs("frames=%d", frames)) begin
      $display("usage: +in= +out= +sum= +frames= [+gap= +ostall= +sstall= +seed= +maxc=]");
      $finish;
    end
    if (!$value$plusargs("gap=%d", gap)) gap = 0;
    if (!$value$plusargs("ostall=%d", ostall)) ostall = 0;
    if (!$value$plusargs("sstall=%d", sstall)) sstall = 0;
    if (!$value$plusargs("seed=%d", seed)) seed = 0;
    if (!$value$plusargs("maxc=%d", max_cycles)) max_cycles = 2000000000;
    if ($value$plusargs("vcd=%s", vcd_path)) begin
      $dumpfile(vcd_path);
      $dumpvars(0, tb);
    end
    rng_i = 32'h9E3779B9 ^ (seed * 3 + 1);
    rng_o = 32'h7F4A7C15 ^ (seed * 3 + 2);
    rng_s = 32'h2545F491 ^ (seed * 3 + 3);
    fin = $fopen(in_path, "r");
    fout = $fopen(out_path, "w");
    fsum = $fopen(sum_path, "w");
    got = 0;
    cycle = 0;
    repeat (2) @(posedge clk);
    #1 rst = 0;
  end

  // Inputs change on the falling edge, transfers are seen on the rising one.
  always @(negedge clk) if (!rst) begin
    if (taken) begin i_valid = 0; taken = 0; end
    if (!i_valid && !eof) begin
      rng_i = xs(rng_i);
      if (rng_i[15:0] >= gap) begin
        r = $fscanf(fin, "%h\\n", beat);
        if (r == 1) begin i_payload = beat; i_valid = 1; end else eof = 1;
      end
    end
    rng_o = xs(rng_o); o_ready = rng_o[15:0] >= ostall;
    rng_s = xs(rng_s); s_ready = rng_s[15:0] >= sstall;
  end

  always @(posedge clk) if (!rst) begin
    cycle = cycle + 1;
    if (i_valid && i_ready) taken = 1;
    if (o_valid && o_ready) $fwrite(fout, "%h\\n", o_payload);
    if (s_valid && s_ready) begin
      $fwrite(fsum, "%h\\n", s_payload);
      got = got + 1;
      if (got == frames) finish;
    end
    if (cycle >= max_cycles) finish;
  end
endmodule
"""


def _threshold(prob):
    return int(round(min(max(prob, 0.0), 1.0) * 65536))


class IcarusSim:
    """A built Icarus model of ``top`` for ``params``; ``run`` as ``VerilatorSim.run``."""

    def __init__(self, top="pcnn", params: PcnnParams = DEFAULT, *, dp=DETECT_DEFAULT, log=print,
                 tables=None, **_):
        if not have_icarus():
            raise ToolError("Icarus Verilog is not installed (Debian: apt-get install iverilog)")
        from .tops import top_layouts
        self.top = top
        self.params = params
        self.dp = dp
        self.out_layout, self.sum_layout = top_layouts(top, params, dp)
        from .tops import tables_key
        key = config_hash(top, repr(sorted(params.to_dict().items())), tables_key(tables),
                          repr(sorted(dp.to_dict().items())), _TESTBENCH,
                          shutil.which("iverilog"), *design_sources())
        self.dir = BUILD / "icarus" / f"{top}-{key}"
        self.vvp = self.dir / "sim.vvp"
        self.build_seconds = 0.0
        with build_lock(self.dir):
            if not self.vvp.exists():
                from .tops import verilog_of
                t = time.time()
                if log:
                    log(f"building Icarus model of '{top}' in {self.dir} (once per "
                        "configuration)")
                v = for_icarus(verilog_of(top, params, dp, tables))
                (self.dir / f"{top}.v").write_text(v)
                (self.dir / "tb.v").write_text(_TESTBENCH.format(
                    top=top, iw=depth_in_layout.size, ow=self.out_layout.size,
                    sw=self.sum_layout.size))
                # compiled under another name, renamed when done (a stopped build leaves no
                # model)
                partial = self.dir / "sim.vvp.partial"
                run_tool(["iverilog", "-g2012", "-o", str(partial), "tb.v", f"{top}.v"],
                         cwd=self.dir, log=self.dir / "build.log", what="iverilog")
                os.replace(partial, self.vvp)
                self.build_seconds = time.time() - t

    def run(self, depth, first, last, frames, *, in_gap=0.0, out_stall=0.0, sum_stall=0.0,
            seed=0, max_cycles=None, vcd_file=None, **_):
        p = self.params
        if max_cycles is None:
            max_cycles = timeout_cycles(p, frames)
        words = pack(depth_in_layout, depth=depth, first=first, last=last)
        with tempfile.TemporaryDirectory(prefix="pcnnpose-") as tmp:
            tmp = Path(tmp)
            (tmp / "in.hex").write_text("".join(f"{int(w):x}\n" for w in words))
            cmd = ["vvp", "-n", str(self.vvp), f"+in={tmp / 'in.hex'}",
                   f"+out={tmp / 'out.hex'}", f"+sum={tmp / 'sum.hex'}", f"+frames={frames}",
                   f"+gap={_threshold(in_gap)}", f"+ostall={_threshold(out_stall)}",
                   f"+sstall={_threshold(sum_stall)}", f"+seed={seed}",
                   f"+maxc={max_cycles}"]
            if vcd_file is not None:
                cmd.append(f"+vcd={vcd_file}")
            t = time.time()
            proc = subprocess.run(cmd, capture_output=True, text=True)
            wall = time.time() - t
            line = [x for x in proc.stdout.splitlines() if x.startswith("CYCLES")]
            if proc.returncode != 0 or not line:
                raise ToolError(f"vvp failed ({proc.returncode}): "
                                f"{(proc.stderr or proc.stdout).strip()[-500:]}")
            _, cycles, _, got = line[-1].split()
            if int(got) < frames:
                raise TimeoutError(f"only {got} of {frames} frames came out in {cycles} cycles")
            outs = [int(x, 16) for x in (tmp / "out.hex").read_text().split()]
            sums = [int(x, 16) for x in (tmp / "sum.hex").read_text().split()]
        out = unpack(self.out_layout, np.array(outs, dtype=np.uint64))
        info = {"cycles": int(cycles), "frames": int(got), "beats_out": len(outs),
                "seconds": wall}
        return out, unpack(self.sum_layout, words_of(self.sum_layout, sums)), info
