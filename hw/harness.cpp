// Verilator harness: streams a whole clip through a top with one input stream `i` and two
// output streams `o` (per pixel) and `summary` (per frame), with seeded input gaps and output
// stalls, and writes everything the outputs carried. One process call per clip, so Python never
// touches a clock cycle.
//
//   harness IN OUT SUM --frames N [--in-gap P] [--out-stall P] [--sum-stall P] [--seed S]
//           [--max-cycles C] [--trace FST --trace-from CYCLE --trace-to CYCLE]
//           [--trace-frame K --first-bit B] [--reset-at BEAT,BEAT,...] [--idle-stop C]
//
// --trace-frame K dumps from the cycle frame K's first beat (bit B of the input word set) is
// taken until frame K's summary is out. --reset-at asserts the reset for 2 cycles before the
// input beat of each index is offered (the counts of results out before each reset are in the
// JSON, "resets"). --idle-stop C ends the run once every beat is in and no output moved for C
// cycles (a soak run with resets does not know how many frames will come out).
//
// IN: little-endian uint32 payload words, one per beat. OUT: uint64 payload per result beat.
// SUM: SUM_WORDS uint32 words per summary. Prints one line of JSON with the cycle counts.
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <memory>
#include <string>
#include <vector>

#include <sys/resource.h>

#include "Vtop.h"
#include "verilated.h"

// The model is hw/vsim.py's input shell (module pcnnpose_sim): the top behind one register on
// each input, so the inputs of a cycle are set one rising edge ahead (see the main loop).
#define I_VALID in_valid
#define I_READY in_ready
#define I_PAYLOAD in_payload
#define O_VALID out_valid
#define O_READY out_ready
#define O_PAYLOAD out_payload
#define SUMMARY_VALID sum_valid
#define SUMMARY_READY sum_ready
#define SUMMARY_PAYLOAD sum_payload
#if VM_TRACE_FST
#include "verilated_fst_c.h"
using Tracer = VerilatedFstC;
#elif VM_TRACE_VCD
#include "verilated_vcd_c.h"
using Tracer = VerilatedVcdC;
#endif
#define TRACING (VM_TRACE_FST || VM_TRACE_VCD)

namespace {

// xorshift64*: a fixed, seeded pattern independent of the C++ library.
struct Rng {
    uint64_t s;
    explicit Rng(uint64_t seed) : s(seed * 0x9E3779B97F4A7C15ull + 0x2545F4914F6CDD1Dull) {
        if (s == 0) s = 1;
    }
    double next() {
        s ^= s >> 12; s ^= s << 25; s ^= s >> 27;
        return (double)((s * 0x2545F4914F6CDD1Dull) >> 11) / 9007199254740992.0;
    }
};

template <typename T> void get_words(const T& v, uint32_t* out, int n) {
    uint64_t x = (uint64_t)v;
    for (int k = 0; k < n; k++) out[k] = k < 2 ? (uint32_t)(x >> (32 * k)) : 0;
}
template <std::size_t N> void get_words(const VlWide<N>& v, uint32_t* out, int n) {
    for (int k = 0; k < n; k++) out[k] = k < (int)N ? v[k] : 0;
}
template <typename T> uint64_t as_u64(const T& v) { return (uint64_t)v; }
template <std::size_t N> uint64_t as_u64(const VlWide<N>& v) {
    return (uint64_t)v[0] | ((uint64_t)v[1] << 32);
}

[[noreturn]] void die(const std::string& msg) {
    std::fprintf(stderr, "harness: %s\n", msg.c_str());
    std::exit(2);
}

}  // namespace

int main(int argc, char** argv) {
    if (argc < 4) die("usage: harness IN OUT SUM --frames N [options]");
    const char* in_path = argv[1];
    const char* out_path = argv[2];
    const char* sum_path = argv[3];
    long frames = -1;
    double in_gap = 0, out_stall = 0, sum_stall = 0;
    uint64_t seed = 0;
    uint64_t max_cycles = 1ull << 40;
    const char* trace = nullptr;
    uint64_t trace_from = 0, trace_to = ~0ull;
    long trace_frame = -1;
    int first_bit = -1;
    std::vector<uint64_t> reset_at;
    uint64_t idle_stop = 0;
    for (int k = 4; k < argc; k++) {
        std::string a = argv[k];
        auto val = [&]() -> const char* {
            if (k + 1 >= argc) die("missing value for " + a);
            return argv[++k];
        };
        if (a == "--frames") frames = std::atol(val());
        else if (a == "--in-gap") in_gap = std::atof(val());
        else if (a == "--out-stall") out_stall = std::atof(val());
        else if (a == "--sum-stall") sum_stall = std::atof(val());
        else if (a == "--seed") seed = std::strtoull(val(), nullptr, 10);
        else if (a == "--max-cycles") max_cycles = std::strtoull(val(), nullptr, 10);
        else if (a == "--trace") trace = val();
        else if (a == "--trace-from") trace_from = std::strtoull(val(), nullptr, 10);
        else if (a == "--trace-to") trace_to = std::strtoull(val(), nullptr, 10);
        else if (a == "--trace-frame") trace_frame = std::atol(val());
        else if (a == "--first-bit") first_bit = std::atoi(val());
        else if (a == "--idle-stop") idle_stop = std::strtoull(val(), nullptr, 10);
        else if (a == "--reset-at") {
            std::string list = val();
            size_t at = 0;
            while (at < list.size()) {
                size_t comma = list.find(',', at);
                if (comma == std::string::npos) comma = list.size();
                reset_at.push_back(std::strtoull(list.substr(at, comma - at).c_str(), nullptr, 10));
                at = comma + 1;
            }
        }
        else die("unknown option " + a);
    }
    if (frames < 0) die("--frames is required");
    if (trace_frame >= 0) {
        if (first_bit < 0) die("--trace-frame needs --first-bit");
        trace_from = ~0ull;
    }
    for (size_t k = 1; k < reset_at.size(); k++)
        if (reset_at[k] < reset_at[k - 1]) die("--reset-at must be sorted");

    std::vector<uint32_t> beats;
    {
        FILE* f = std::fopen(in_path, "rb");
        if (!f) die(std::string("cannot read ") + in_path);
        uint32_t w;
        while (std::fread(&w, 4, 1, f) == 1) beats.push_back(w);
        std::fclose(f);
    }

    auto ctx = std::make_unique<VerilatedContext>();
    ctx->commandArgs(1, argv);
    auto top = std::make_unique<Vtop>(ctx.get());
#if TRACING
    std::unique_ptr<Tracer> tfp;
    if (trace) {
        ctx->traceEverOn(true);
        tfp = std::make_unique<Tracer>();
        top->trace(tfp.get(), 99);
        tfp->open(trace);
    }
#else
    if (trace) die("this build has no tracing; rebuild with tracing enabled");
#endif

    Rng r_in(seed * 3 + 1), r_out(seed * 3 + 2), r_sum(seed * 3 + 3);
    std::vector<uint64_t> outs;
    outs.reserve(beats.size() + 1024);
    std::vector<uint32_t> sums;
    std::vector<uint64_t> sum_at;   // the cycle of each summary's handshake
    const int SW = SUM_WORDS;
    uint32_t sw[SUM_WORDS > 0 ? SUM_WORDS : 1];

    // A cycle's inputs go into the shell's registers on the rising edge before it, so they are
    // decided one cycle ahead: plan() says what the top sees in cycle `cycle`, from the state
    // after the previous cycle's handshakes. The order of decisions and random draws is that of
    // a loop driving the ports directly: end of run, reset, idle stop, input gap, output stalls.
    size_t pos = 0;
    long got = 0;
    uint64_t cycle = 0;
    bool present = false;   // an input beat is being offered
    long firsts = 0;        // beats with `first` taken
    size_t next_reset = 0;
    uint64_t quiet = 0;     // cycles since an output moved
    std::string resets;
    int reset_left = 0;     // reset cycles still to come after the planned one
    uint32_t payload = 0;   // held while no beat is offered
    struct Plan { bool end, rst, valid, oready, sready; };
    auto plan = [&]() -> Plan {
        if (reset_left > 0) {
            reset_left--;
            return {false, true, false, false, false};
        }
        if (!(got < frames && cycle < max_cycles)) return {true, false, false, false, false};
        if (!present && next_reset < reset_at.size() && pos == reset_at[next_reset]) {
            // a reset in the middle of the stream (2 cycles): what is in flight is lost
            char buf[64];
            std::snprintf(buf, sizeof buf, "%s[%zu, %ld]", resets.empty() ? "" : ", ",
                          outs.size(), got);
            resets += buf;
            next_reset++;
            reset_left = 1;
            return {false, true, false, false, false};
        }
        if (idle_stop && pos == beats.size() && quiet >= idle_stop)
            return {true, false, false, false, false};
        if (!present && pos < beats.size() && !(in_gap > 0 && r_in.next() < in_gap)) {
            present = true;
            payload = beats[pos];
        }
        bool oready = !(out_stall > 0 && r_out.next() < out_stall);
        bool sready = !(sum_stall > 0 && r_sum.next() < sum_stall);
        return {false, false, present, oready, sready};
    };
    auto apply = [&](const Plan& q) {
        top->rst_in = q.rst;
        top->I_VALID = q.valid;
        top->I_PAYLOAD = payload;
        top->O_READY = q.oready;
        top->SUMMARY_READY = q.sready;
    };
    auto edge = [&](uint64_t c) {   // the rising edge that ends cycle c (c = ~0: before cycle 0)
        top->clk = 0;
        top->eval();
#if TRACING
        if (tfp && c + 1 != 0 && c >= trace_from && c <= trace_to) tfp->dump(2 * c);
#endif
        top->clk = 1;
        top->eval();
#if TRACING
        if (tfp && c + 1 != 0 && c >= trace_from && c <= trace_to) tfp->dump(2 * c + 1);
#endif
        (void)c;
    };

    // The reset at the start: two rising edges with the reset on (the shell's reset register
    // starts at 1), the second of them loading cycle 0's inputs.
    top->clk = 0;
    top->rst_in = 1;
    top->I_VALID = 0;
    top->O_READY = 0;
    top->SUMMARY_READY = 0;
    edge(~0ull);
    Plan q = plan();
    apply(q);
    edge(~0ull);
    while (!q.end) {
        // cycle `cycle`: the top's outputs have settled on this cycle's inputs
        bool in_fire = false;
        if (!q.rst) {
            in_fire = present && top->I_READY;
            bool o_fire = q.oready && top->O_VALID;
            bool s_fire = q.sready && top->SUMMARY_VALID;
            if (o_fire) outs.push_back(as_u64(top->O_PAYLOAD));
            if (s_fire) {
                get_words(top->SUMMARY_PAYLOAD, sw, SW);
                sums.insert(sums.end(), sw, sw + SW);
                sum_at.push_back(cycle);
                got++;
                if (trace_frame >= 0 && got == trace_frame + 1) trace_to = cycle;
            }
            quiet = (o_fire || s_fire || in_fire) ? 0 : quiet + 1;
            if (in_fire && trace_frame >= 0 && ((beats[pos] >> first_bit) & 1)) {
                if (firsts++ == trace_frame) trace_from = cycle;
            }
            if (in_fire) {
                pos++;
                present = false;
            }
        }
        uint64_t ending = cycle++;
        q = plan();
        if (q.end) break;
        apply(q);
        edge(ending);
    }
#if TRACING
    if (tfp) tfp->close();
#endif
    top->final();

    FILE* fo = std::fopen(out_path, "wb");
    if (!fo) die(std::string("cannot write ") + out_path);
    std::fwrite(outs.data(), 8, outs.size(), fo);
    std::fclose(fo);
    FILE* fs = std::fopen(sum_path, "wb");
    if (!fs) die(std::string("cannot write ") + sum_path);
    std::fwrite(sums.data(), 4, sums.size(), fs);
    std::fclose(fs);
    bool timeout = got < frames && !(idle_stop && pos == beats.size() && quiet >= idle_stop);
    // peak memory of this process: VmHWM (ru_maxrss would carry the parent's peak across
    // fork and exec on Linux)
    long peak_kb = -1;
    if (FILE* st = std::fopen("/proc/self/status", "r")) {
        char line[256];
        while (std::fgets(line, sizeof line, st))
            if (std::strncmp(line, "VmHWM:", 6) == 0) peak_kb = std::atol(line + 6);
        std::fclose(st);
    }
    if (peak_kb < 0) {
        struct rusage ru;
        getrusage(RUSAGE_SELF, &ru);
        peak_kb = ru.ru_maxrss;
    }
    std::string at;
    for (size_t k = 0; k < sum_at.size(); k++) {
        at += k ? ", " : "";
        at += std::to_string(sum_at[k]);
    }
    std::printf("{\"cycles\": %llu, \"frames\": %ld, \"beats_in\": %zu, \"beats_out\": %zu, "
                "\"resets\": [%s], \"summary_at\": [%s], \"max_rss_kb\": %ld, "
                "\"timeout\": %s}\n",
                (unsigned long long)cycle, got, pos, outs.size(), resets.c_str(), at.c_str(),
                peak_kb, timeout ? "true" : "false");
    return timeout ? 3 : 0;
}
