"""``tempens bench-bases``: the two bases side by side, parameters and eval forward time.

QCNet (full size) runs on the parity fixtures' AV2 scenes, one scene per forward;
mmTransformer (the public size) on AV1 shard windows (the standard window, step 19), one
target scene per forward, its scene building timed apart. Both use random weights (the
time does not depend on them), one intra-op thread count, each base in a fresh process.
The datasets differ, so the figures sit beside each other rather than compare like for
like; the scene sizes are recorded with them.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import torch

from pipeline.bench.harness import (
    PARITY,
    Host,
    add_out,
    check_counts,
    in_fresh_process,
    load_average,
    print_summary,
    time_calls,
    write_result,
)
from pipeline.options import data_path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--fixtures", type=Path, default=PARITY,
                        help="QCNet's scenes: folder of features_<id>.npz")
    parser.add_argument("--av1-shards", type=Path, default=data_path("demo-av1", "shards"),
                        help="mmTrans's scenes: AV1 shards (default those of make demo-av1)")
    parser.add_argument("--split", default="val", help="split of --av1-shards")
    parser.add_argument("--scenes", type=int, default=8, help="AV1 scenes to time")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--warmup", type=int, default=1)
    add_out(parser, "bases")


def qcnet_forward(setting: dict[str, Any]) -> dict[str, Any]:
    """QCNet's eval forward per parity scene (median over repeats), in this process."""
    from model.qcnet.batch import collate
    from pipeline.bench.model import _build_model, _scene

    torch.set_num_threads(setting["threads"])
    fixtures = Path(setting["fixtures"])
    model = _build_model(fixtures, "full").eval()
    scenes = []
    for path in sorted(fixtures.glob("features_*.npz")):
        batch = collate([_scene(fixtures, path.stem.removeprefix("features_"))])
        with torch.inference_mode():
            times = time_calls(lambda b=batch: model(b), setting["repeats"], setting["warmup"])
        scenes.append({"agents": int(batch["agent__position"].shape[0]),
                       "polygons": int(batch["map_polygon__position"].shape[0]),
                       "forward_s": times.median})
    return {"base": "qcnet", "parameters": sum(p.numel() for p in model.parameters()),
            "scenes": scenes}


def mmtrans_forward(setting: dict[str, Any]) -> dict[str, Any]:
    """mmTransformer's scene building and eval forward per AV1 window, in this process."""
    from model.mmtrans.config import MMTransConfig
    from model.mmtrans.mmtransformer import MMTransformer
    from model.mmtrans.scene import build_scenes
    from model.qcnet.batch import collate
    from model.variant import VAV1
    from pipeline.shards.reader import ShardStore
    from pipeline.shards.windows import cut_window

    torch.set_num_threads(setting["threads"])
    torch.manual_seed(0)
    model = MMTransformer(MMTransConfig()).eval()
    store = ShardStore(setting["shards"], setting["split"])
    t, f = VAV1.num_historical_steps, VAV1.num_future_steps
    scenes = []
    for index in range(min(setting["scenes"], len(store))):
        batch = collate([cut_window(store.record(index), t, f, t - 1)])
        target = torch.nonzero(batch["agent__category"] == 3).flatten()[:1]
        build = time_calls(lambda b=batch, g=target: build_scenes(b, model.config, g),
                           setting["repeats"], setting["warmup"])
        scene = build_scenes(batch, model.config, target)
        with torch.inference_mode():
            times = time_calls(lambda s=scene: model(*s[:5]), setting["repeats"],
                               setting["warmup"])
        scenes.append({"agents": int(scene.agent_mask.sum()),
                       "lanes": int(scene.lane_mask.sum()), "scene_s": build.median,
                       "forward_s": times.median})
    return {"base": "mmtrans", "parameters": sum(p.numel() for p in model.parameters()),
            "scenes": scenes}


def _median(values: list[float]) -> float:
    return float(torch.tensor(values).median())


def run(args: argparse.Namespace) -> int:
    check_counts(args.repeats, args.warmup)
    common = {"threads": args.threads, "repeats": args.repeats, "warmup": args.warmup}
    load_before = load_average()
    results = [in_fresh_process(qcnet_forward, {**common, "fixtures": str(args.fixtures)}),
               in_fresh_process(mmtrans_forward, {**common, "shards": str(args.av1_shards),
                                                  "split": args.split,
                                                  "scenes": args.scenes})]
    summary = {r["base"]: {"parameters": r["parameters"], "scenes": len(r["scenes"]),
                           "median_forward_s": _median([s["forward_s"] for s in r["scenes"]])}
               for r in results}
    summary["mmtrans"]["median_scene_s"] = _median([s["scene_s"] for s in results[1]["scenes"]])
    host = Host.capture()
    write_result(args.out, {"machine": {"platform": host.platform, "cpu": host.cpu,
                                        "torch": host.torch, "threads": args.threads,
                                        "load_average_before": load_before,
                                        "load_average_after": load_average()},
                            "summary": summary, "results": results})
    q, m = summary["qcnet"], summary["mmtrans"]
    print_summary("bench-bases", args.out,
                  f"QCNet {q['parameters']:,} parameters, {q['median_forward_s']:.3f} s per "
                  f"AV2 scene; mmTrans {m['parameters']:,}, {m['median_forward_s']:.3f} s "
                  f"per AV1 target (+{m['median_scene_s']:.3f} s building it)")
    return 0
