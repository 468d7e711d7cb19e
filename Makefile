# Every target is a thin wrapper over the `tempens` console script.
# Locations are variables: `make shards AV2_ROOT=/data/av2/motion-forecasting`.

PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
TEMPENS := $(BIN)/tempens
STAMP := $(VENV)/.installed

AV2_ROOT ?= data/av2-synth
SHARDS ?= data/shards
BENCH ?= data/bench
SEED ?= 2024

.PHONY: setup test lint synth synth-report shards bench bench-shards bench-model demo clean

setup: $(STAMP)

# Rebuilt only when pyproject.toml changes, so a second `make setup` does nothing.
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[dev]'
	touch $(STAMP)

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/pytest -q

lint: $(STAMP)
	$(BIN)/ruff check .

synth: $(STAMP)
	$(TEMPENS) synth --out $(AV2_ROOT) --seed $(SEED)

synth-report: $(STAMP)
	$(TEMPENS) synth-report --root $(AV2_ROOT)

shards: $(STAMP)
	$(TEMPENS) shards --root $(AV2_ROOT) --out $(SHARDS)

bench: bench-shards bench-model

bench-shards: $(STAMP)
	$(TEMPENS) bench-shards --out $(BENCH)/shards.json

bench-model: $(STAMP)
	$(TEMPENS) bench-model --out $(BENCH)/model.json

# The main job on the embedded default; each stage skips work that is already done.
demo: synth synth-report shards

clean:
	rm -rf data/av2-synth data/shards data/bench
