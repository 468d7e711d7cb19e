"""``tempens base-outputs``: the base's tensors for any AV2 folder, in the parity layout.

Writes ``DIR/<scenario_id>.npz`` with the keys of ``../shared/qcnet-parity/expected_*.npz``,
for the standard window (current step 49, the reference's 50/60 configuration), so that the
model can be compared with the reference on scenarios no test here has seen.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from model.errors import InputError
from model.qcnet.batch import collate
from model.qcnet.checkpoint import load_base
from model.qcnet.config import QCNetConfig
from model.variant import BENCHMARK_OBSERVED, V50_60
from pipeline.errors import ScenarioError
from pipeline.options import data_path
from pipeline.shards.layout import list_scenarios
from pipeline.shards.scenario import load_scenario
from pipeline.shards.windows import cut_window

OUTPUT_KEYS = ("x_a", "x_pl", "mode_queries", "loc_propose", "scale_propose", "loc_refine",
               "scale_refine", "pi")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--ckpt", type=Path, required=True, help="base checkpoint (50/60)")
    parser.add_argument("--root", type=Path, default=data_path("av2-synth"))
    parser.add_argument("--split", default="val")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--limit", type=int, default=None, help="first N scenarios only")


@torch.inference_mode()
def base_outputs(model: torch.nn.Module, scenario_dir: Path) -> dict[str, np.ndarray]:
    """The parity tensors of one scenario at the standard window."""
    scene = cut_window(load_scenario(scenario_dir), V50_60.num_historical_steps,
                       V50_60.num_future_steps, BENCHMARK_OBSERVED - 1)
    out = model(collate([scene]))
    arrays = {k: out[k].numpy() for k in OUTPUT_KEYS}
    return {"agent_id": scene["agent__id"], "agent_category": scene["agent__category"], **arrays}


def run(args: argparse.Namespace) -> int:
    expected = QCNetConfig.for_variant(V50_60, size="full")
    model = load_base(args.ckpt, expected=None).eval()
    if model.config.num_historical_steps != expected.num_historical_steps:
        raise InputError(f"{args.ckpt}: base-outputs needs a 50/60 checkpoint, got "
                         f"{model.config.num_historical_steps} historical steps")
    args.out.mkdir(parents=True, exist_ok=True)
    dirs = list_scenarios(args.root / args.split)[:args.limit]
    failed = 0
    for scenario_dir in tqdm(dirs, desc="base-outputs", unit="scenario"):
        try:
            arrays = base_outputs(model, scenario_dir)
        except ScenarioError as err:
            print(f"  skipped {err}")
            failed += 1
            continue
        tmp = args.out / f".{scenario_dir.name}.tmp.npz"
        np.savez(tmp, **arrays)
        tmp.replace(args.out / f"{scenario_dir.name}.npz")
    print(f"base-outputs: {len(dirs) - failed} scenarios written, {failed} skipped -> {args.out}")
    return 0
