# Every target bootstraps .venv on first use, so on a fresh machine `make sim` and `make test`
# are the only commands a user types.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
# Forwarded to `pcnnpose sim`, e.g. make sim ARGS="--frames 8 --images out/img"
ARGS   ?=
# Test workers (pytest-xdist): one per core by default; JOBS=0 runs the tests in one process
JOBS   ?= auto

.PHONY: all sim test test-fast verilog synth bitstream soak bench lint venv clean

all: test

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip 2>/dev/null || true
	$(BIN)/python -m pip install -q -e '.[dev]'
	@touch $@

venv: $(STAMP)

sim: $(STAMP)
	$(BIN)/pcnnpose sim $(ARGS)

test: $(STAMP)
	PYTHONWARNINGS=error $(BIN)/python -m pytest -q -n $(JOBS) --dist worksteal $(ARGS)

# The quick loop: everything but the full-size co-simulations.
test-fast: $(STAMP)
	PYTHONWARNINGS=error $(BIN)/python -m pytest -q -n $(JOBS) --dist worksteal -m 'not slow' $(ARGS)

verilog: $(STAMP)
	$(BIN)/pcnnpose verilog --out build/verilog $(ARGS)

synth: $(STAMP)
	$(BIN)/pcnnpose synth --top pcnn --json build/synth-pcnn.json $(ARGS)

# The whole chip behind the FTDI serial port of a ULX3S-85F (docs/chip.md): build/bitstream/pcnnpose.bit
bitstream: $(STAMP)
	$(BIN)/pcnnpose bitstream --out build/bitstream --json build/bitstream.json $(ARGS)

soak: $(STAMP)
	$(BIN)/pcnnpose soak --json build/soak.json $(ARGS)

bench: $(STAMP)
	$(BIN)/pcnnpose bench --json build/bench.json --markdown build/bench.md $(ARGS)

lint: $(STAMP)
	$(BIN)/ruff check hw golden sim tests

clean:
	rm -rf build .pytest_cache
