// A behavioural model of the Lattice ECP5 DP16KD block RAM, only as far as hw.parts.dp16kd_bank
// uses it, for checking that wiring in simulation (tests/test_parts_hw.py): both ports in the
// same x9 (2048 words, address AD13..AD3) or x18 (1024 words, address AD13..AD4, ADA1/ADA0
// the byte-write enables) configuration, WRITEMODE NORMAL (a port that writes does not read),
// REGMODE NOREG or OUTREG (one more register on the data out), CE/OCE, chip selects 0.
// The vendor's own simulation library is not used: Yosys ships DP16KD as a black box.
module DP16KD(
  input DIA17, DIA16, DIA15, DIA14, DIA13, DIA12, DIA11, DIA10, DIA9, DIA8, DIA7, DIA6, DIA5,
        DIA4, DIA3, DIA2, DIA1, DIA0,
  input ADA13, ADA12, ADA11, ADA10, ADA9, ADA8, ADA7, ADA6, ADA5, ADA4, ADA3, ADA2, ADA1, ADA0,
  input CEA, OCEA, CLKA, WEA, RSTA, CSA2, CSA1, CSA0,
  output DOA17, DOA16, DOA15, DOA14, DOA13, DOA12, DOA11, DOA10, DOA9, DOA8, DOA7, DOA6, DOA5,
         DOA4, DOA3, DOA2, DOA1, DOA0,
  input DIB17, DIB16, DIB15, DIB14, DIB13, DIB12, DIB11, DIB10, DIB9, DIB8, DIB7, DIB6, DIB5,
        DIB4, DIB3, DIB2, DIB1, DIB0,
  input ADB13, ADB12, ADB11, ADB10, ADB9, ADB8, ADB7, ADB6, ADB5, ADB4, ADB3, ADB2, ADB1, ADB0,
  input CEB, OCEB, CLKB, WEB, RSTB, CSB2, CSB1, CSB0,
  output DOB17, DOB16, DOB15, DOB14, DOB13, DOB12, DOB11, DOB10, DOB9, DOB8, DOB7, DOB6, DOB5,
         DOB4, DOB3, DOB2, DOB1, DOB0
);
  parameter DATA_WIDTH_A = 18;
  parameter DATA_WIDTH_B = 18;
  parameter REGMODE_A = "NOREG";
  parameter REGMODE_B = "NOREG";
  parameter RESETMODE = "SYNC";
  parameter ASYNC_RESET_RELEASE = "SYNC";
  parameter CSDECODE_A = "0b000";
  parameter CSDECODE_B = "0b000";
  parameter WRITEMODE_A = "NORMAL";
  parameter WRITEMODE_B = "NORMAL";
  parameter GSR = "DISABLED";

  wire [17:0] dia = {DIA17, DIA16, DIA15, DIA14, DIA13, DIA12, DIA11, DIA10, DIA9, DIA8, DIA7,
                     DIA6, DIA5, DIA4, DIA3, DIA2, DIA1, DIA0};
  wire [17:0] dib = {DIB17, DIB16, DIB15, DIB14, DIB13, DIB12, DIB11, DIB10, DIB9, DIB8, DIB7,
                     DIB6, DIB5, DIB4, DIB3, DIB2, DIB1, DIB0};
  wire [13:0] ada = {ADA13, ADA12, ADA11, ADA10, ADA9, ADA8, ADA7, ADA6, ADA5, ADA4, ADA3, ADA2,
                     ADA1, ADA0};
  wire [13:0] adb = {ADB13, ADB12, ADB11, ADB10, ADB9, ADB8, ADB7, ADB6, ADB5, ADB4, ADB3, ADB2,
                     ADB1, ADB0};
  // the array as 18-bit rows of 1024; an x9 word is half a row (address bit 3 picks the half)
  reg [17:0] mem [0:1023];
  reg [17:0] qa, qb, ra, rb;
  integer i;
  initial begin
    for (i = 0; i < 1024; i = i + 1) mem[i] = 18'h0;
    qa = 0; qb = 0; ra = 0; rb = 0;
    if (DATA_WIDTH_A != DATA_WIDTH_B || (DATA_WIDTH_A != 9 && DATA_WIDTH_A != 18)) begin
      $display("DP16KD model: only equal x9 or x18 ports"); $finish;
    end
    if (WRITEMODE_A != "NORMAL" || WRITEMODE_B != "NORMAL") begin
      $display("DP16KD model: only WRITEMODE NORMAL"); $finish;
    end
  end
  function [17:0] rd(input [13:0] ad);
    if (DATA_WIDTH_A == 18) rd = mem[ad[13:4]];
    else rd = ad[3] ? {9'b0, mem[ad[13:4]][17:9]} : {9'b0, mem[ad[13:4]][8:0]};
  endfunction
  task wr(input [13:0] ad, input [17:0] d, input [1:0] be);
    if (DATA_WIDTH_A == 18) begin
      if (be[0]) mem[ad[13:4]][8:0] = d[8:0];
      if (be[1]) mem[ad[13:4]][17:9] = d[17:9];
    end else if (ad[3]) mem[ad[13:4]][17:9] = d[8:0];
    else mem[ad[13:4]][8:0] = d[8:0];
  endtask
  always @(posedge CLKA) if (CEA && {CSA2, CSA1, CSA0} == 3'b000) begin
    if (WEA) wr(ada, dia, DATA_WIDTH_A == 18 ? ada[1:0] : 2'b11);
    else qa <= rd(ada);
  end
  always @(posedge CLKB) if (CEB && {CSB2, CSB1, CSB0} == 3'b000) begin
    if (WEB) wr(adb, dib, DATA_WIDTH_B == 18 ? adb[1:0] : 2'b11);
    else qb <= rd(adb);
  end
  always @(posedge CLKA) if (OCEA) ra <= qa;
  always @(posedge CLKB) if (OCEB) rb <= qb;
  wire [17:0] doa = REGMODE_A == "OUTREG" ? ra : qa;
  wire [17:0] dob = REGMODE_B == "OUTREG" ? rb : qb;
  assign {DOA17, DOA16, DOA15, DOA14, DOA13, DOA12, DOA11, DOA10, DOA9, DOA8, DOA7, DOA6, DOA5,
          DOA4, DOA3, DOA2, DOA1, DOA0} = doa;
  assign {DOB17, DOB16, DOB15, DOB14, DOB13, DOB12, DOB11, DOB10, DOB9, DOB8, DOB7, DOB6, DOB5,
          DOB4, DOB3, DOB2, DOB1, DOB0} = dob;
endmodule
