"""The study's sizes and recipes, one frozen profile per machine (``docs/repro.md``)."""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

from pipeline.synth.params import AV2_LIKE, DEFAULT_WORLD, WorldParams

#: Committed artefacts (shipped bases) are named relative to the repository's root.
REPO_ROOT = Path(__file__).resolve().parents[2]


@dataclass(frozen=True)
class ShippedBase:
    """A committed base: a folder with its ``base.ckpt`` and the training run's
    ``metrics.json`` (recipe and per-epoch curve), and the sha256 the protocol names."""

    folder: str  # relative to the repository root
    sha256: str

    @property
    def path(self) -> Path:
        return REPO_ROOT / self.folder / "base.ckpt"


@dataclass(frozen=True)
class VariantRun:
    """One variant's part of the study: its base, caches and decoders."""

    variant: str
    base_epochs: int
    base_windows: int | None  # train windows per epoch (None: all)
    train_cache_limit: int | None  # first N train scenarios cached (None: all)
    aggs: tuple[str, ...]
    label: str = ""  # e.g. "smaller run" when it is sized below the protocol's main run
    # The control decoder: this aggregation's recipe fed only the latest frame (--input
    # latest), which separates the frames' contribution from the decoder's extra training.
    control_agg: str | None = "add"
    # cross_attn is trained once per init (train-agg --agg-init): "zero" was the protocol's
    # first run, "standard" its amendment's fix (docs/repro.md).
    cross_attn_inits: tuple[str, ...] = ("standard",)
    # The base the study starts from; None trains one (so does `repro --retrain-base`).
    shipped: ShippedBase | None = None
    # A committed Lightning last.ckpt (relative to the repository root) that the base's
    # training continues from when its run folder has none: a base that takes longer than
    # one sitting is trained across machines from what is committed.
    resume_from: str | None = None
    # The base's schedule as it was trained, when in phases: each length continues from
    # the last state of the one before with the warmup-cosine lengthened (v2's 50_60: 24,
    # then 32). Empty: one schedule of base_epochs. The seed table repeats it.
    base_schedule: tuple[int, ...] = ()

    # More seeds of the base recipe (`repro --seeds`), for Stage 1's seed rule together with
    # the profile's base_seed.
    seed_table: tuple[int, ...] = ()
    # The seed table's runs draw each epoch's randomness from (seed, epoch) (train-base
    # --epoch-seeds), so that where a sitting ended does not change them.
    seed_table_epoch_seeds: bool = False

    @property
    def schedule(self) -> tuple[int, ...]:
        return self.base_schedule or (self.base_epochs,)


@dataclass(frozen=True)
class Profile:
    name: str
    train: int  # train scenarios generated, before the select split is carved out
    val: int
    select_fraction: float
    runs: tuple[VariantRun, ...]
    world_seed: int = 2024
    format: str = "av2"  # the world's file format: av2, or av1 (synth and shards --format)
    # The world's behaviour, tracker and density (synth --world): a non-default one records
    # its agents' intent, and eval-study splits its endpoints by it.
    world: WorldParams = DEFAULT_WORLD
    base_kind: str = "qcnet"  # train-base --base
    base_seed: int = 2023
    agg_seed: int = 2023
    agg_epochs: int = 8
    base_config: str = "small"
    base_batch_size: int = 4
    accelerator: str = "cpu"  # Lightning's, for the base and the decoders
    base_devices: int = 2  # the base trains on this many processes; each decoder on one
    # The base recipe's options beyond the `small` defaults (None: the default's).
    base_train_agents: str | None = None
    base_warmup: float | None = None
    base_clip: float | None = None
    base_open_shards: int | None = None
    cache_device: str = "cpu"
    # The selection split's cached targets (cache-queries --agents; None: its default, the
    # focal agent). The decoders choose their epochs on select's focal agents unless the arms
    # (study v3) train them with --select-agents cached, every agent the cache holds.
    select_agents: str | None = None
    n_resamples: int = 2000
    protocol: str = "docs/repro.md"  # the protocol the profile carries out
    # Also cache val one frame back and measure each row's consistency between t-1 and t.
    consistency: bool = False
    # Score single_frame and the latest-only control on the selection split before val:
    # protocol v2's check that the base is in the paper's regime (the control gains < 5%).
    decisive_check: bool = False
    # learned_add minus the latest-only control is a co-primary endpoint (v2's (b)), not an
    # exploratory contrast.
    co_primary_control: bool = False
    # The study's generated summary, beside the eval reports (v2 keeps a written README).
    summary: str = "README.md"
    title: str = "Reproduction study"  # the summary's heading
    study: str | None = None  # eval-study's name for it (None: v3's, or AV1 on AV1)
    # Study v3's arms (pipeline.repro.arms): the injection points, each trained with every
    # seed of agg_seeds beside its latest-only control, with this aggregation; then the
    # frame-dropout arm on the one chosen on select. Empty: the decoders of each run's aggs.
    arms: tuple[str, ...] = ()
    # What an arm varies: "inject" (v3: injection points, each with its own controls, all of
    # arm_agg) or "agg" (study AV1: aggregations, all sharing the arm_agg controls).
    arm_axis: str = "inject"
    agg_seeds: tuple[int, ...] = ()
    arm_agg: str = "add"
    frame_dropout: float = 0.0
    study_frames: tuple[int, ...] = (1, 2, 5, 10)  # frames-at-inference curve (eval-study)
    # The scored split's cached targets (None: cache-queries' default, the focal agent).
    val_agents: str | None = None
    # The pilot rule (study AV1): val must hold the sequences that select's (b) of the first
    # arm says a 1% MDE needs, with a 15% margin, before val is touched.
    pilot_rule: bool = False
    # After eval-study on val, eval-val of the first seed's decoders: v2's rows and mechanism
    # figures (the oracle, the per-frame table; consistency when val is cached lagged too).
    mechanism_rows: bool = False

    @property
    def world_folder(self) -> str:
        return f"{self.format}-synth"


CPU = Profile(
    name="cpu", train=2240, val=1000, select_fraction=0.1,
    runs=(VariantRun("50_60", base_epochs=3, base_windows=3000, train_cache_limit=None,
                     aggs=("add", "mean", "cross_attn"), cross_attn_inits=("zero", "standard")),
          VariantRun("40_70", base_epochs=3, base_windows=3000, train_cache_limit=1000,
                     aggs=("add",), label="smaller run")))

GPU = Profile(
    name="gpu", train=22400, val=10000, select_fraction=0.1,
    runs=(VariantRun("50_60", base_epochs=30, base_windows=None, train_cache_limit=None,
                     aggs=("add", "mean", "cross_attn")),
          VariantRun("40_70", base_epochs=30, base_windows=None, train_cache_limit=None,
                     aggs=("add", "cross_attn"))),
    base_batch_size=32, accelerator="gpu", base_devices=1, cache_device="cuda")

#: Protocol v2 (docs/repro-v2.md): a world no other part of the repository uses, the
#: R1/R2 base recipe (all agents, warmup, clipping, 8 open shards) at Stage 2's budget.
V2 = Profile(
    name="v2", train=2240, val=1000, select_fraction=0.1, world_seed=6113,
    # 50_60: 24 epochs, then lengthened to 32 from the epoch-23 state (Amendment 3).
    runs=(VariantRun("50_60", base_epochs=32, base_windows=2600, train_cache_limit=None,
                     aggs=("add", "mean", "cross_attn"),
                     # Stage 2's base: epoch 31 of the lengthened run (Amendment 3,
                     # reports/repro-v2/README.md).
                     shipped=ShippedBase("data/weights/v2-base-50_60-s2023", "799944f47f6777"
                                         "cef419dd5fc7fcd3cd27c154c2e5bb85e79ff1a868692f2f0a"),
                     base_schedule=(24, 32), seed_table=(2024, 2025),
                     seed_table_epoch_seeds=True),  # Amendment 5
          # 40_70: one warmup-cosine over 32 epochs from scratch (Amendment 4). Its base is
          # epoch 28's. Both runs' resume states left the tree when they shipped (issue 40;
          # data/weights/README.md), so a retrain starts from scratch.
          VariantRun("40_70", base_epochs=32, base_windows=2600, train_cache_limit=None,
                     aggs=("add", "mean", "cross_attn"),
                     shipped=ShippedBase("data/weights/v2-base-40_70-s2023", "dc98e68207a5a8"
                                         "a61b10cae479bea5e15c51f59cbb26208cd2e730cbae78f8a6"))),
    base_train_agents="all", base_warmup=0.05, base_clip=5.0, base_open_shards=8,
    protocol="docs/repro-v2.md", consistency=True, decisive_check=True,
    co_primary_control=True, summary="study.md")

#: ``make demo``: v2's shipped 50_60 base, checked by its sha256, on the demo's own world
#: (seed 2024, which v2's base never saw), ``select`` carved from train, every scored agent
#: of train and ``select`` cached (the decoders still choose their epochs on select's 180
#: focal agents: train-agg's default ``--select-agents focal``), ``add``
#: and its latest-only control chosen on ``select``, val's focal agents scored once.
#: Sized to 30 minutes on 2 cores from a fresh clone. ``--retrain-base`` (``make
#: demo-from-scratch``) trains its own base with v2's recipe for ``base_epochs`` instead.
DEMO = replace(
    V2, name="demo", train=1200, val=600, select_fraction=0.15, world_seed=2024,
    select_agents="scored",
    runs=(VariantRun("50_60", base_epochs=8, base_windows=2600, train_cache_limit=None,
                     aggs=("add",), shipped=V2.runs[0].shipped),),
    consistency=False, decisive_check=False, summary="README.md", title="Demo")

#: Protocol v3 (docs/repro-v3.md): v2's world with val grown to 9000 scenarios (v2's 1000
#: and 8000 new indices), v2's shipped bases, every scored agent of select and val, the
#: refine and propose arms with 3 decoder seeds each beside their latest-only controls, and
#: frame dropout on the injection point chosen on select.
V3 = replace(
    V2, name="v3", val=9000,
    runs=tuple(replace(r, aggs=()) for r in V2.runs),
    select_agents="scored", val_agents="scored", consistency=False, decisive_check=False,
    co_primary_control=False, protocol="docs/repro-v3.md", summary="study.md",
    title="Study v3", arms=("refine", "propose"), agg_seeds=(2023, 2024, 2025),
    frame_dropout=0.5)

#: For the test suite only: every stage on a handful of scenarios; its numbers mean nothing.
TINY = Profile(
    name="tiny", train=10, val=4, select_fraction=0.2,
    runs=(VariantRun("50_60", base_epochs=1, base_windows=8, train_cache_limit=None,
                     aggs=("add", "cross_attn"), cross_attn_inits=("zero", "standard")),),
    agg_epochs=1, base_devices=1, n_resamples=50)

#: The test suite's v3: every stage of the arms on a handful of scenarios.
TINY_ARMS = replace(TINY, name="tiny-arms", runs=(replace(TINY.runs[0], aggs=()),),
                    select_agents="scored", val_agents="scored", arms=("refine", "propose"),
                    agg_seeds=(1, 2), frame_dropout=0.5, study_frames=(1, 5))

#: Study AV1 (docs/repro-av1.md): Table VIII's setting at v2's rigour. A synthetic AV1 world
#: of its own seed, the mmTrans base trained under v2's rules (R1's recipe, 32 epochs, the
#: plateau and the decisive check), add and mean beside the add control, 3 seeds each, up to
#: 40 epochs each, chosen on select; val sized by the pilot rule.
AV1 = Profile(
    # val: the pilot rule's 13,484 (Amendment 1; the protocol's first guess was 5,000).
    name="av1", train=2240, val=13484, select_fraction=0.1, world_seed=8209, format="av1",
    base_kind="mmtrans",
    # The base: epoch 30 of the 32, trained over two sittings from its run folder (no resume
    # state was committed); `repro --retrain-base` trains it again from scratch.
    runs=(VariantRun("av1_20_30", base_epochs=32, base_windows=2600, train_cache_limit=None,
                     aggs=(), shipped=ShippedBase("data/weights/av1-base-s2023", "e35d89456f1eb5"
                                                  "f38708bfaf31b7ee94e1ca559b0b9721261efffc5df4102880"),
                     # The protocol's seed rule, run after the endpoints (`repro --seeds`),
                     # each epoch's randomness drawn from (seed, epoch) as v2's seed table.
                     seed_table=(2024, 2025), seed_table_epoch_seeds=True),),
    base_batch_size=8, base_warmup=0.05, base_clip=5.0, base_open_shards=8,
    decisive_check=True, protocol="docs/repro-av1.md", summary="study.md", title="Study AV1",
    arms=("add", "mean"), arm_axis="agg", agg_seeds=(2023, 2024, 2025), agg_epochs=40,
    study_frames=(1, 2), pilot_rule=True, mechanism_rows=True)

#: The test suite's study AV1: every stage on a handful of sequences.
TINY_AV1 = replace(AV1, name="tiny-av1", train=10, val=4, select_fraction=0.2,
                   runs=(replace(AV1.runs[0], base_epochs=1, base_windows=8,
                                 shipped=None),),
                   base_devices=1, agg_seeds=(1, 2), agg_epochs=1, n_resamples=50,
                   pilot_rule=False)

#: Study v4 (docs/repro-v4.md): v3's question on the av2-like world of its own seed. A 50_60
#: base under v2's recipe and rules, trained across sittings from a committed last state;
#: v3's chosen arm (refine) beside its latest-only control, 3 seeds; train's cache capped at
#: 450 scenarios (about v3's 9,600 samples); val cached lagged too, for v2's mechanism rows;
#: val sized by the pilot rule on select, its (b) split by the agents' intent changes.
V4 = replace(
    V2, name="v4", train=2240, val=3000, world_seed=3517, world=AV2_LIKE,
    runs=(VariantRun("50_60", base_epochs=32, base_windows=2600, train_cache_limit=450,
                     aggs=(), resume_from="data/weights/v4-base-50_60-s2023/checkpoints/"
                                          "last.ckpt"),),
    select_agents="scored", val_agents="scored", consistency=True, decisive_check=True,
    co_primary_control=False, protocol="docs/repro-v4.md", summary="study.md",
    title="Study v4", study="v4", arms=("refine",), agg_seeds=(2023, 2024, 2025),
    study_frames=(10,), pilot_rule=True, mechanism_rows=True)

#: The test suite's study v4: every stage on a handful of av2-like scenarios.
TINY_V4 = replace(V4, name="tiny-v4", train=10, val=4, select_fraction=0.2,
                  runs=(replace(V4.runs[0], base_epochs=1, base_windows=8,
                                train_cache_limit=None, resume_from=None),),
                  base_devices=1, agg_seeds=(1, 2), agg_epochs=1, n_resamples=50,
                  pilot_rule=False)

PROFILES = {p.name: p for p in (CPU, GPU, V2, V3, DEMO, TINY, TINY_ARMS, AV1, TINY_AV1, V4,
                                TINY_V4)}
