# Every target is a thin wrapper over the `tempens` console script.
# Locations and choices are variables, e.g.
#   make shards AV2_ROOT=/data/av2/motion-forecasting
#   make train-agg VARIANT=40_70 AGG=cross_attn BASE_CKPT=/path/QCNet_AV2.ckpt

PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
TEMPENS := $(BIN)/tempens
STAMP := $(VENV)/.installed

# One data root: every default path below derives from it, as the commands' own defaults do
# (exported as TEMPENS_DATA, which `tempens --data` also sets).
DATA ?= data
export TEMPENS_DATA := $(DATA)
AV2_ROOT ?= $(DATA)/av2-synth
SHARDS ?= $(DATA)/shards
CACHE ?= $(DATA)/cache
CKPTS ?= $(DATA)/checkpoints
REPORTS ?= reports
BENCH ?= $(DATA)/bench
SEED ?= 2024
VARIANT ?= 50_60
CONFIG ?= small
AGG ?= add
AGGS ?= add mean cross_attn
BASE_CKPT ?= $(CKPTS)/base-$(VARIANT)-$(CONFIG)-s2023/base.ckpt
# The share of train carved into `select`, the split checkpoints are chosen on, so that no
# default chooses an epoch on the val it reports (0 carves none: train-agg then warns).
SELECT_FRACTION ?= 0.1
# Extra options per stage (the demo sizes its run with these).
SYNTH_ARGS ?=
TRAIN_BASE_ARGS ?=
CACHE_ARGS ?=
TRAIN_AGG_ARGS ?=

.PHONY: setup test lint synth synth-report shards train-base cache-queries train-agg \
	train-aggs eval-val submit demo bench bench-shards bench-model bench-cache bench-agg bench-soak \
	bench-online bench-bases replay gpu-check clean

setup: $(STAMP)

# Rebuilt only when pyproject.toml changes, so a second `make setup` does nothing.
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[dev]'
	touch $(STAMP)

# The GPU path in one command (about 6 minutes on one GPU); GPU_CHECK_ARGS="--device cpu
# --tiny" runs it here.
GPU_CHECK_ARGS ?=
gpu-check: $(STAMP)
	$(TEMPENS) gpu-check --out $(BENCH)/gpu-check.json $(GPU_CHECK_ARGS)

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/pytest -q

lint: $(STAMP)
	$(BIN)/ruff check .

synth: $(STAMP)
	$(TEMPENS) synth --out $(AV2_ROOT) --seed $(SEED) $(SYNTH_ARGS)

synth-report: $(STAMP)
	$(TEMPENS) synth-report --root $(AV2_ROOT)

shards: $(STAMP)
	$(TEMPENS) shards --root $(AV2_ROOT) --out $(SHARDS) --select-fraction $(SELECT_FRACTION)

# The small recipe's budget assumes two CPU processes (Lightning DDP over gloo); on GPUs:
#   make train-base CONFIG=full BASE_DEVICES="--accelerator gpu --devices 8"
BASE_DEVICES ?= --accelerator cpu --devices 2
train-base: $(STAMP)
	$(TEMPENS) train-base --variant $(VARIANT) --config $(CONFIG) --shards $(SHARDS) \
		--out $(dir $(BASE_CKPT)) $(BASE_DEVICES) $(TRAIN_BASE_ARGS)

# train, the `select` split when the shards have one (train-agg then chooses its epoch on
# it), and val.
cache-queries: $(STAMP)
	for split in train select val; do \
		if [ $$split = select ] && [ ! -f $(SHARDS)/select/manifest.json ]; then continue; fi; \
		$(TEMPENS) cache-queries --variant $(VARIANT) --split $$split --base-ckpt $(BASE_CKPT) \
			--shards $(SHARDS) --out $(CACHE) $(CACHE_ARGS) || exit 1; done

train-agg: $(STAMP)
	$(TEMPENS) train-agg --variant $(VARIANT) --agg $(AGG) --cache $(CACHE) \
		--base-ckpt $(BASE_CKPT) --out $(CKPTS)/agg-$(VARIANT)-$(AGG) $(TRAIN_AGG_ARGS)

train-aggs: $(STAMP)
	for agg in $(AGGS); do $(MAKE) --no-print-directory train-agg AGG=$$agg || exit 1; done

eval-val: $(STAMP)
	$(TEMPENS) eval-val --variant $(VARIANT) --cache $(CACHE) --base-ckpt $(BASE_CKPT) \
		--shards $(SHARDS) --agg-ckpts $(foreach a,$(AGGS),$(CKPTS)/agg-$(VARIANT)-$(a)/agg.ckpt) \
		--av2-root $(AV2_ROOT) --out $(REPORTS)

# The test-split submission needs the 40_70 variant (the only one within steps 0-49).
SUBMIT_BASE ?= $(CKPTS)/base-40_70-$(CONFIG)-s2023/base.ckpt
submit: $(STAMP)
	$(TEMPENS) cache-queries --variant 40_70 --split test --base-ckpt $(SUBMIT_BASE) \
		--shards $(SHARDS) --out $(CACHE) $(CACHE_ARGS)
	$(TEMPENS) submit --cache $(CACHE) --shards $(SHARDS) --base-ckpt $(SUBMIT_BASE) \
		--agg-ckpt $(CKPTS)/agg-40_70-$(AGG)/agg.ckpt --out $(REPORTS)/submission-40_70.parquet

# The first run (README): protocol v2's shipped 50_60 base, its sha256 checked, on the demo's
# own world (seed 2024, which that base never saw; 1200 train scenarios of which 15% carved
# into `select`, 600 val): caches of every scored agent of train and `select`, `add` and its
# latest-only control trained and chosen on `select`, val scored once -> reports/demo/
# (50_60-val.md and the summary README.md). About 25 minutes on 2 cores from a fresh clone,
# `make setup` included; a second run only rebuilds the report. `make demo-from-scratch` trains the demo's
# own base with v2's recipe instead; `make demo-check` runs the demo into a scratch folder and
# compares every row with the committed report (tolerances: pipeline/repro/compare.py).
DEMO_WORK ?= $(DATA)/demo
DEMO_REPORTS ?= $(REPORTS)/demo
DEMO_CHECK ?= $(DATA)/demo-check
.PHONY: demo-from-scratch demo-check
demo: $(STAMP)
	$(TEMPENS) repro --profile demo --work $(DEMO_WORK) --out $(DEMO_REPORTS)

demo-from-scratch: $(STAMP)
	$(TEMPENS) repro --profile demo --retrain-base --work $(DATA)/demo-from-scratch \
		--out $(REPORTS)/demo-from-scratch

demo-check: $(STAMP)
	rm -rf $(DEMO_CHECK)
	$(TEMPENS) repro --profile demo --work $(DEMO_CHECK)/work --out $(DEMO_CHECK)/reports
	$(TEMPENS) compare-reports --committed $(DEMO_REPORTS) --fresh $(DEMO_CHECK)/reports

# Model and dual ensembling (the paper's Table VII). BASE_CKPT is the primary (its scene
# encoding and decoder weights serve the learned ensemble rows); ENSEMBLE_SEEDS train more
# bases with the same TRAIN_BASE_ARGS, each cached under its own root in ENSEMBLE_CACHE with
# the same CACHE_ARGS (so their samples align), as Dask tasks.
ENSEMBLE_SEEDS ?= 2024 2025
ENSEMBLE_CACHE ?= $(CACHE)/ens
ENSEMBLE_AGG ?= add
ENSEMBLE_CKPTS = $(foreach s,$(ENSEMBLE_SEEDS),$(CKPTS)/base-$(VARIANT)-$(CONFIG)-s$(s)/base.ckpt)
ENSEMBLE_OPTS = --ensemble-base-ckpts $(ENSEMBLE_CKPTS) --ensemble-cache $(ENSEMBLE_CACHE)
.PHONY: train-bases cache-ensemble train-agg-ensemble eval-ensemble demo-ensemble

train-bases: $(STAMP)
	$(TEMPENS) train-bases --seeds $(ENSEMBLE_SEEDS) --out-root $(CKPTS) -- \
		--variant $(VARIANT) --config $(CONFIG) --shards $(SHARDS) $(TRAIN_BASE_ARGS)

cache-ensemble: $(STAMP)
	$(TEMPENS) cache-ensemble --base-ckpts $(ENSEMBLE_CKPTS) --out $(ENSEMBLE_CACHE) \
		--splits train val -- --variant $(VARIANT) --shards $(SHARDS) $(CACHE_ARGS)

train-agg-ensemble: $(STAMP)
	for input in model dual; do $(TEMPENS) train-agg --variant $(VARIANT) \
		--agg $(ENSEMBLE_AGG) --input $$input --cache $(CACHE) --base-ckpt $(BASE_CKPT) \
		$(ENSEMBLE_OPTS) --out $(CKPTS)/agg-$(VARIANT)-$$input-$(ENSEMBLE_AGG) \
		$(TRAIN_AGG_ARGS) || exit 1; done

eval-ensemble: $(STAMP)
	$(TEMPENS) eval-val --variant $(VARIANT) --cache $(CACHE) --base-ckpt $(BASE_CKPT) \
		--shards $(SHARDS) $(ENSEMBLE_OPTS) --agg-ckpts \
		$(foreach a,$(AGGS),$(CKPTS)/agg-$(VARIANT)-$(a)/agg.ckpt) \
		$(foreach i,model dual,$(CKPTS)/agg-$(VARIANT)-$(i)-$(ENSEMBLE_AGG)/agg.ckpt) \
		--av2-root $(AV2_ROOT) --out $(ENSEMBLE_REPORTS) --name $(VARIANT)-val-ensemble

# Its own small chain (data/demo-ensemble/): a world of the demo's seed, a short `small` base
# (model 1) and its caches and decoders, 2 more bases, their caches, 2 decoders ->
# reports/50_60-val-ensemble.md. One intra-op thread per process: torch's default of one per
# core oversubscribes a 2-core machine as soon as anything else runs.
ENSEMBLE_REPORTS ?= $(REPORTS)
ENSEMBLE_DEMO := AV2_ROOT=$(DATA)/demo-ensemble/av2-synth SHARDS=$(DATA)/demo-ensemble/shards \
	CACHE=$(DATA)/demo-ensemble/cache CKPTS=$(DATA)/demo-ensemble/checkpoints \
	SYNTH_ARGS="--train 1000 --val 300 --test 100" \
	TRAIN_BASE_ARGS="--max-val-windows 200" \
	CACHE_ARGS="--limit 100 --scenarios-per-part 50"
demo-ensemble: $(STAMP)
	OMP_NUM_THREADS=1 $(MAKE) --no-print-directory synth shards train-base cache-queries \
		train-aggs train-bases cache-ensemble train-agg-ensemble eval-ensemble $(ENSEMBLE_DEMO)

# The paper's Table VIII on a synthetic Argoverse 1 world of its own seed (docs/av1.md): an
# mmTransformer base chosen on `select` (carved from train), its caches, TempEns `add` and
# its latest-only control, each chosen on `select`, then reports/av1-val.md scored on val.
# Each stage skips work already done, so a second run only writes the report again.
AV1_DEMO ?= $(DATA)/demo-av1
AV1_SEED ?= 7101
AV1_WORLD_ARGS ?= --train 600 --val 300 --test 0
AV1_BASE_ARGS ?= --epochs 6 --max-train-windows 1200 --batch-size 8
AV1_ENV := OMP_NUM_THREADS=1
AV1_CKPT := $(AV1_DEMO)/checkpoints/base-mmtrans/base.ckpt
AV1_SHARED := --variant av1_20_30 --base-ckpt $(AV1_CKPT) --cache $(AV1_DEMO)/cache
.PHONY: demo-av1
demo-av1: $(STAMP)
	$(AV1_ENV) $(TEMPENS) synth --format av1 --out $(AV1_DEMO)/av1-synth --seed $(AV1_SEED) \
		$(AV1_WORLD_ARGS)
	$(AV1_ENV) $(TEMPENS) shards --format av1 --root $(AV1_DEMO)/av1-synth \
		--out $(AV1_DEMO)/shards --select-fraction 0.2
	$(AV1_ENV) $(TEMPENS) train-base --base mmtrans --variant av1_20_30 \
		--shards $(AV1_DEMO)/shards --out $(dir $(AV1_CKPT)) --select-split select \
		--accelerator cpu --devices 2 $(AV1_BASE_ARGS)
	for split in train select val; do $(AV1_ENV) $(TEMPENS) cache-queries --variant av1_20_30 \
		--split $$split --base-ckpt $(AV1_CKPT) --shards $(AV1_DEMO)/shards \
		--out $(AV1_DEMO)/cache || exit 1; done
	$(AV1_ENV) $(TEMPENS) train-agg $(AV1_SHARED) --agg add --select-split select \
		--out $(AV1_DEMO)/checkpoints/agg-add
	$(AV1_ENV) $(TEMPENS) train-agg $(AV1_SHARED) --agg add --input latest \
		--select-split select --out $(AV1_DEMO)/checkpoints/agg-latest-add
	$(AV1_ENV) $(TEMPENS) eval-val --variant av1_20_30 --split val --base-ckpt $(AV1_CKPT) \
		--cache $(AV1_DEMO)/cache --shards $(AV1_DEMO)/shards \
		--agg-ckpts $(AV1_DEMO)/checkpoints/agg-add/agg.ckpt \
		$(AV1_DEMO)/checkpoints/agg-latest-add/agg.ckpt \
		--av2-root $(AV1_DEMO)/av1-synth --name av1-val --out $(REPORTS)

# The reproduction study, protocol v2 (docs/repro-v2.md): its own world, a base chosen on a
# split carved from train, caches of every scenario, the decoders, and reports/repro-v2/.
# Resumable: a second run only rebuilds the report. REPRO_PROFILE=cpu is version 1
# (docs/repro.md, reports/repro/), REPRO_PROFILE=gpu its larger study for a GPU,
# REPRO_PROFILE=v3 study v3 (docs/repro-v3.md: the refine, propose and frame-dropout arms on
# v2's bases; its trained decoders are kept in data/weights/v3-agg-*). A profile with a
# shipped base starts from it after checking its sha256; `make repro-base` retrains that base
# with the profile's recipe (the variant's train-base stage only; its run folder is
# resumable). `make
# repro-seeds` trains the base recipe's further seeds and applies the seed rule (v2's R2).
# `make repro-save-state` copies base trainings' last states to data/weights, for
# the end of a sitting (REPRO_ARGS=--seeds for the seed table's).
REPRO_PROFILE ?= v2
REPRO_ARGS ?=
.PHONY: repro repro-base repro-seeds repro-save-state
repro: $(STAMP)
	$(TEMPENS) repro --profile $(REPRO_PROFILE) $(REPRO_ARGS)

repro-base: $(STAMP)
	$(TEMPENS) repro --profile $(REPRO_PROFILE) --retrain-base --variants $(VARIANT) \
		--until train-base-$(VARIANT) $(REPRO_ARGS)

repro-seeds: $(STAMP)
	$(TEMPENS) repro --profile $(REPRO_PROFILE) --seeds --variants $(VARIANT) $(REPRO_ARGS)

repro-save-state: $(STAMP)
	$(TEMPENS) repro --profile $(REPRO_PROFILE) --save-state $(REPRO_ARGS)

# Study AV1 (docs/repro-av1.md): Table VIII's setting, mmTrans on a synthetic AV1 world of its
# own seed, the base under v2's rules, add and mean beside their control, 3 seeds each;
# reports/repro-av1/. From the shipped base about 1 hour on 2 cores (2 with --retrain-base);
# REPRO_ARGS=--seeds trains the seed table's two bases (about 2 hours; `make repro-save-state
# REPRO_PROFILE=av1 REPRO_ARGS=--seeds` keeps their state at the end of a sitting).
.PHONY: repro-av1
repro-av1: $(STAMP)
	$(AV1_ENV) $(TEMPENS) repro --profile av1 $(REPRO_ARGS)

# Study v4 (docs/repro-v4.md): v3's question on the av2-like world of its own seed, a 50_60
# base under v2's rules (about 10 hours here, across sittings: `make repro-save-state
# REPRO_PROFILE=v4` at the end of each), refine beside its control, 3 seeds; reports/repro-v4/.
.PHONY: repro-v4
repro-v4: $(STAMP)
	$(TEMPENS) repro --profile v4 $(REPRO_ARGS)

# Online replay of one scenario folder as a GIF (single-frame and aggregated predictions).
SCENARIO ?=
replay: $(STAMP)
	test -n "$(SCENARIO)" || { echo "make replay SCENARIO=path/to/scenario_folder"; exit 2; }
	$(TEMPENS) replay --scenario $(SCENARIO) --base-ckpt $(BASE_CKPT) \
		--agg-ckpt $(CKPTS)/agg-$(VARIANT)-$(AGG)/agg.ckpt \
		--out $(REPORTS)/replay-$(notdir $(SCENARIO)).gif

bench: bench-shards bench-model bench-bases bench-cache bench-agg bench-online

bench-shards: $(STAMP)
	$(TEMPENS) bench-shards --out $(BENCH)/shards.json

bench-model: $(STAMP)
	$(TEMPENS) bench-model --out $(BENCH)/model.json

bench-bases: $(STAMP)
	$(TEMPENS) bench-bases --av1-shards $(AV1_DEMO)/shards --out $(BENCH)/bases.json

bench-cache: $(STAMP)
	$(TEMPENS) bench-cache --out $(BENCH)/cache.json

bench-agg: $(STAMP)
	$(TEMPENS) bench-agg --out $(BENCH)/agg.json

bench-online: $(STAMP)
	$(TEMPENS) bench-online --out $(BENCH)/online.json

# Not in `make bench`: about 3 hours here (its world 26 min). 20,000 scenarios through shards
# and cache-queries on `dask scheduler` and 2 `dask worker` processes, SIGKILLed halfway and
# run again, then the parts in flight at the kill and a sample from each side built again
# uninterrupted to compare (every part with SOAK_ARGS=--reference full; docs/running.md,
# "A soak at scale").
SOAK_ARGS ?=
bench-soak: $(STAMP)
	$(TEMPENS) bench-soak --work $(DATA)/soak --base-ckpt $(BASE_CKPT) --out $(BENCH)/soak.json \
		--svg $(BENCH)/soak.svg $(SOAK_ARGS)

clean:
	rm -rf $(addprefix $(DATA)/,av2-synth av2-synth-report shards cache checkpoints bench demo \
		demo-from-scratch demo-check demo-ensemble demo-av1)
