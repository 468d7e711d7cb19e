"""Write the mmTransformer parity fixture from the public model code (decisionforce/mmTransformer).

The public code never enters this repository: point ``--reference`` at an export of it (a
scratch folder, e.g. ``git --git-dir=<mirror> archive HEAD | tar -x -C /tmp/mmtrans-ref``).
The script

1. reads the released Argoverse 1 config (``config/demo.py``, K = 6) and builds the public
   ``mmTrans`` with its ``STF`` stacked transformer;
2. seeds torch, keeps the public initialisation, perturbs every LayerNorm (so that a swapped
   norm shows) and rounds every weight to a 4-bit power-of-two grid (exact in float32; it only
   lets the checkpoint compress well);
3. writes three hand-made AV1-like scenarios as raw sequence tables (the AV1 CSV columns) and
   a hand-made lane map, and runs them through the public preprocessing unchanged
   (``ArgoverseConvertor.process_case``, ``save_map``, ``STFDataset``, ``collate_single_cpu``)
   with the hand-made map standing in for the Argoverse map API;
4. runs the public forward in eval mode on the batch of the three and on each alone,
   recording the inputs of the public prediction head (the proposal features) and of its
   softmax (the confidence logits) with forward pre-hooks;
5. writes the checkpoint, inputs, outputs, key list and a README with provenance.

The public preprocessing imports the Argoverse API at module level; the script writes
import-only stand-ins for it into ``<reference>/_tempens_shims``, and under pandas >= 3 gives
that preprocessing writable ``DataFrame.values`` (``writable_frame_values``). Nothing of the
forward pass is shimmed.

    .venv/bin/python tools/mmtrans_parity.py --reference /tmp/mmtrans-ref \\
        --git-dir /work/.mirror/decisionforce+mmTransformer/repo \\
        --out tests/fixtures/mmtrans-parity
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import io
import lzma
import pickle
import runpy
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from provenance import git_head  # tools/, beside this script

from model.checkpoint import sha256_file

SEED = 20261212
#: The public model's positional-encoding table (5000 x 128, a deterministic function of its
#: shape): left out of the fixture checkpoint to keep it small.
PE_KEY = "stacked_transformer.hist_tf.src_embed.1.pe"
CHECKPOINT = "mmtrans_av1_random.pt.xz"
INPUTS = "inputs.pt"
OUTPUTS = "outputs.pt"
KEYS = "state_dict_keys.tsv"
#: The public files the fixture depends on (their sha256 goes into the README).
PUBLIC_FILES = (
    "config/demo.py",
    "lib/models/mmTransformer.py",
    "lib/models/TF_version/stacked_transformer.py",
    "lib/models/TF_utils.py",
    "lib/dataset/argoverse_convertor.py",
    "lib/dataset/vectorization.py",
    "lib/dataset/utils.py",
    "lib/dataset/dataset_for_argoverse.py",
    "lib/dataset/collate.py",
    "lib/dataset/preprocess_utils/feature_utils.py",
    "lib/dataset/preprocess_utils/agent_utils.py",
    "lib/dataset/preprocess_utils/object_utils.py",
    "lib/dataset/preprocess_utils/lane_utils.py",
    "lib/dataset/preprocess_utils/map_utils_vec.py",
)
SHIMS = {
    "argoverse/__init__.py": "",
    "argoverse/data_loading/__init__.py": "",
    "argoverse/map_representation/__init__.py": "",
    "argoverse/data_loading/argoverse_forecasting_loader.py": (
        "class ArgoverseForecastingLoader:\n"
        "    def __init__(self, *args, **kwargs):\n"
        "        raise NotImplementedError('tempens shim: the AV1 loader is not used')\n"
    ),
    "argoverse/map_representation/map_api.py": (
        "class ArgoverseMap:\n"
        "    def __init__(self, *args, **kwargs):\n"
        "        raise NotImplementedError('tempens shim: a hand-made map is injected')\n"
    ),
}


# ---------------------------------------------------------------------------------------
# Hand-made map and scenarios
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Lane:
    """One AV1 lane segment: centerline [N, 2] (N <= 10) and its three attributes."""

    centerline: np.ndarray
    intersection: bool = False
    turn: str = "NONE"
    traffic_control: bool = False


class HandMadeMap:
    """The part of ``argoverse.map_representation.map_api.ArgoverseMap`` the public
    preprocessing calls, over hand-made lanes."""

    def __init__(self, lanes: dict[str, dict[int, Lane]]) -> None:
        self.lanes = lanes

    def build_centerline_index(self) -> dict[str, dict[int, Lane]]:
        return self.lanes

    def get_lane_segment_centerline(self, lane_id: int, city_name: str) -> np.ndarray:
        # The AV1 API returns 3-D points (the ground height appended).
        line = self.lanes[city_name][lane_id].centerline
        return np.concatenate([line, np.zeros((len(line), 1))], axis=1)

    def lane_is_in_intersection(self, lane_id: int, city_name: str) -> bool:
        return self.lanes[city_name][lane_id].intersection

    def get_lane_turn_direction(self, lane_id: int, city_name: str) -> str:
        return self.lanes[city_name][lane_id].turn

    def lane_has_traffic_control_measure(self, lane_id: int, city_name: str) -> bool:
        return self.lanes[city_name][lane_id].traffic_control

    def get_lane_ids_in_xy_bbox(self, query_x: float, query_y: float, city_name: str,
                                query_search_range_manhattan: float = 5.0) -> list[int]:
        """Lanes whose centerline box overlaps the query square (as the API's lane boxes)."""
        r = query_search_range_manhattan
        out = []
        for lane_id, lane in self.lanes[city_name].items():
            lo, hi = lane.centerline.min(0), lane.centerline.max(0)
            if (lo[0] <= query_x + r and hi[0] >= query_x - r
                    and lo[1] <= query_y + r and hi[1] >= query_y - r):
                out.append(lane_id)
        return out


@dataclass
class Scenario:
    name: str
    city: str
    lanes: dict[int, Lane]
    tracks: list[tuple[str, str, np.ndarray, np.ndarray]] = field(default_factory=list)
    """(track id, object type, steps [n] in 0..49, positions [n, 2])."""


def _line(start, heading_deg: float, length: float, points: int = 10) -> np.ndarray:
    u = np.array([np.cos(np.radians(heading_deg)), np.sin(np.radians(heading_deg))])
    return np.asarray(start, float) + np.linspace(0.0, length, points)[:, None] * u


def _arc(center, radius: float, start_deg: float, end_deg: float, points: int = 10):
    a = np.radians(np.linspace(start_deg, end_deg, points))
    return np.asarray(center, float) + radius * np.stack([np.cos(a), np.sin(a)], -1)


def _drive(start, heading_deg: float, speed: float, steps: np.ndarray, turn_rate: float = 0.0,
           rng: np.random.Generator | None = None, noise: float = 0.02) -> np.ndarray:
    """Positions at ``steps`` (10 Hz) of a vehicle with constant speed and turn rate (deg/s)."""
    t = np.arange(50) * 0.1
    heading = np.radians(heading_deg + turn_rate * t)
    vel = speed * np.stack([np.cos(heading), np.sin(heading)], -1)
    xy = np.asarray(start, float) + np.concatenate([[[0.0, 0.0]], np.cumsum(vel[:-1] * 0.1, 0)])
    if rng is not None:
        xy = xy + rng.normal(0.0, noise, xy.shape)
    return xy[steps]


def scenarios() -> list[Scenario]:
    """Three small AV1-like scenes; each exercises different branches of the preprocessing."""
    rng = np.random.default_rng(SEED)
    every = np.arange(50)
    out = []

    # 1: straight multi-lane road in Miami, agent at 10 m/s; a neighbour that appears late
    # (front padding), one that leaves early (future padding), one too far away and one
    # seen only in the future (both dropped), one lane outside the 65 m search square.
    o = np.array([1812.4, 422.7])
    h = 17.0
    lanes = {
        9604001: Lane(_line(o + [-40.0, -12.0], h, 90.0)),
        9604002: Lane(_line(o + [-38.9, -15.6], h, 90.0)),
        9604003: Lane(_line(o + [-41.1, -8.4], h, 90.0)),
        9604004: Lane(_line(o + [30.0, -40.0], h + 90.0, 80.0), intersection=True,
                      traffic_control=True),
        9604005: Lane(_line(o + [52.0, 11.0], h, 40.0, points=6)),
        9604006: Lane(_line(o + [300.0, 300.0], h, 60.0)),
    }
    s = Scenario("10001", "MIA", lanes)
    s.tracks = [
        ("00000000-0000-0000-0000-000000000000", "AV", every,
         _drive(o + [-26.0, -11.6], h, 9.0, every, rng=rng)),
        ("1d6f-agent", "AGENT", every, _drive(o + [-20.0, -9.3], h + 1.0, 10.0, every,
                                               turn_rate=0.8, rng=rng)),
        ("2a10-late", "OTHERS", every[6:], _drive(o + [-10.0, -11.0], h, 11.0, every[6:],
                                                  rng=rng)),
        ("2b20-leaves", "OTHERS", every[:38], _drive(o + [5.0, -6.0], h, 7.5, every[:38],
                                                     rng=rng)),
        ("2c30-far", "OTHERS", every, _drive(o + [80.0, 40.0], h, 5.0, every, rng=rng)),
        ("2d40-future", "OTHERS", every[25:], _drive(o + [0.0, -3.0], h, 8.0, every[25:],
                                                     rng=rng)),
    ]
    out.append(s)

    # 2: left turn through an intersection in Pittsburgh at 6 m/s; an oncoming car, a slow
    # pedestrian that vanishes at step 35, a car seen for only 3 history steps (dropped).
    o = np.array([2573.9, 1241.2])
    lanes = {
        9613001: Lane(_line(o + [0.0, -60.0], 90.0, 55.0)),
        9613002: Lane(_arc(o + [-12.0, -5.0], 12.0, 0.0, 90.0), intersection=True,
                      turn="LEFT", traffic_control=True),
        9613003: Lane(_line(o + [-12.0, 7.0], 180.0, 50.0)),
        9613004: Lane(_line(o + [-4.0, 40.0], -90.0, 40.0)),
        9613005: Lane(_arc(o + [4.0, -5.0], 8.0, 180.0, 90.0, points=7), intersection=True,
                      turn="RIGHT"),
        9613006: Lane(_line(o + [-4.0, -2.0], -90.0, 50.0)),
    }
    s = Scenario("10002", "PIT", lanes)
    # 0.65 m a step: 20 steps up to the junction, then along the turn lane's arc.
    approach = o + np.stack([np.zeros(20), -5.0 - 0.65 * np.arange(20, 0, -1)], -1)
    bend = 0.65 / 12.0 * np.arange(30)
    turn = np.concatenate([approach, o + [-12.0, -5.0]
                           + 12.0 * np.stack([np.cos(bend), np.sin(bend)], -1)])
    turn = turn + rng.normal(0.0, 0.02, turn.shape)
    s.tracks = [
        ("00000000-0000-0000-0000-000000000000", "AV", every,
         _drive(o + [0.5, -55.0], 90.0, 5.0, every, rng=rng)),
        ("3e11-agent", "AGENT", every, turn),
        ("4a21-oncoming", "OTHERS", every, _drive(o + [-4.0, 35.0], -90.0, 7.0, every, rng=rng)),
        ("4b31-pedestrian", "OTHERS", every[:35], _drive(o + [8.0, -10.0], 100.0, 1.3,
                                                         every[:35], rng=rng, noise=0.05)),
        ("4c41-glimpse", "OTHERS", every[17:30], _drive(o + [-20.0, 5.0], 0.0, 6.0, every[17:30],
                                                        rng=rng)),
    ]
    out.append(s)

    # 3: an agent creeping at ~1.2 m/s in Miami (the heading fit walks back over the history).
    o = np.array([-552.1, 1987.5])
    h = -128.0
    lanes = {
        9605001: Lane(_line(o + [25.0, 32.0], h, 70.0)),
        9605002: Lane(_line(o + [21.9, 34.4], h, 70.0)),
        9605003: Lane(_line(o + [-18.0, -25.0], h - 40.0, 30.0, points=8)),
    }
    s = Scenario("10003", "MIA", lanes)
    s.tracks = [
        ("00000000-0000-0000-0000-000000000000", "AV", every,
         _drive(o + [8.0, 10.0], h, 2.0, every, rng=rng)),
        ("5f12-agent", "AGENT", every, _drive(o, h + 2.0, 1.2, every, turn_rate=-1.5, rng=rng,
                                              noise=0.01)),
        ("6a22-neighbour", "OTHERS", every, _drive(o + [-3.0, 3.0], h, 1.5, every, rng=rng)),
    ]
    out.append(s)
    return out


def sequence_table(scene: Scenario, base_time: float):
    """The AV1 CSV table of a scene: rows by timestamp, columns in the config's order."""
    import pandas as pd

    times = base_time + 0.1 * np.arange(50)
    rows = []
    for step in range(50):
        for track_id, kind, steps, xy in scene.tracks:
            hit = np.nonzero(steps == step)[0]
            if len(hit):
                x, y = xy[hit[0]]
                rows.append((times[step], track_id, kind, float(x), float(y), scene.city))
    return pd.DataFrame(rows, columns=["TIMESTAMP", "TRACK_ID", "OBJECT_TYPE", "X", "Y",
                                       "CITY_NAME"])


# ---------------------------------------------------------------------------------------
# Public code
# ---------------------------------------------------------------------------------------


def install_shims(reference: Path) -> Path:
    root = reference / "_tempens_shims"
    for rel, text in SHIMS.items():
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return root


@contextlib.contextmanager
def writable_frame_values():
    """Fresh, writable ``DataFrame.values`` while the public preprocessing runs.

    The public code (pandas 1 era) edits ``df[["X", "Y"]].values`` in place; pandas >= 3
    (copy-on-write) hands out read-only views. Under pandas 1 a column selection was already
    a copy, so a copy here is what that code saw.
    """
    import pandas as pd

    if int(pd.__version__.split(".")[0]) < 3:
        yield
        return
    original = pd.DataFrame.values
    pd.DataFrame.values = property(lambda self: self.to_numpy(copy=True))
    try:
        yield
    finally:
        pd.DataFrame.values = original


def randomise(model: torch.nn.Module, seed: int) -> None:
    """Perturb LayerNorms, then round every floating tensor to a 4-bit power-of-two grid.

    The public initialisation (xavier, orthogonal queries, default biases) is kept as the
    starting point; LayerNorms start at exactly 1 and 0, which would hide a swapped norm.
    """
    gen = torch.Generator().manual_seed(seed + 1)
    with torch.no_grad():
        for module in model.modules():
            if isinstance(module, torch.nn.LayerNorm):
                module.weight.add_(torch.rand(module.weight.shape, generator=gen) * 0.6 - 0.3)
                module.bias.add_(torch.rand(module.bias.shape, generator=gen) * 0.4 - 0.2)
        for param in model.parameters():
            step = 2.0 ** (torch.floor(torch.log2(param.abs().max())).item() - 3)
            param.copy_(torch.round(param / step).clamp(-15, 15) * step)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reference", type=Path, required=True,
                        help="export of decisionforce/mmTransformer (scratch, outside the repo)")
    parser.add_argument("--git-dir", type=Path, default=None,
                        help="the fetched bare git dir, for the commit")
    parser.add_argument("--out", type=Path, default=Path("tests/fixtures/mmtrans-parity"))
    parser.add_argument("--seed", type=int, default=SEED)
    args = parser.parse_args()
    reference = args.reference.resolve()
    torch.set_num_threads(1)

    sys.path[:0] = [str(reference), str(install_shims(reference))]
    from lib.dataset import argoverse_convertor, dataset_for_argoverse
    from lib.dataset.collate import collate_single_cpu
    from lib.dataset.preprocess_utils import map_utils_vec
    from lib.models.mmTransformer import mmTrans
    from lib.models.TF_version.stacked_transformer import STF

    # The released config, read as the plain Python file it is (its Config class only adds
    # attribute access and needs addict/yapf, which this venv lacks).
    cfg = runpy.run_path(str(reference / "config" / "demo.py"))
    model_cfg = dict(cfg["model"])

    # (a, b) the public model, seeded; public init, then the fixture's perturbation.
    torch.manual_seed(args.seed)
    model = mmTrans(STF, model_cfg)
    randomise(model, args.seed)
    model.eval()

    # (c) scenarios through the public preprocessing, with the hand-made map.
    scenes = scenarios()
    lanes: dict[str, dict[int, Lane]] = {"PIT": {}, "MIA": {}}
    for scene in scenes:
        lanes[scene.city].update(scene.lanes)
    hand_map = HandMadeMap(lanes)
    argoverse_convertor.ArgoverseMap = lambda: hand_map
    map_utils_vec.ArgoverseMap = lambda: hand_map
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        map_utils_vec.save_map(str(work))
        convertor = argoverse_convertor.ArgoverseConvertor(cfg["preprocess_dataset"])
        info = {}
        for n, scene in enumerate(scenes):
            table = sequence_table(scene, base_time=315969904.4 + 1000.0 * n)
            with writable_frame_values():
                info[scene.name] = convertor.process_case(table)
        with open(work / "argoverse_info_val.pkl", "wb") as f:
            pickle.dump(info, f, pickle.HIGHEST_PROTOCOL)
        val_cfg = dict(cfg["val_dataset"])
        val_cfg.update(processed_data_path=str(work / "argoverse_info_val.pkl"),
                       processed_maps_path=str(work / "map.pkl"))
        dataset = dataset_for_argoverse.STFDataset(val_cfg)
        items = [dataset[i] for i in range(len(dataset))]

    # (d) the public forward, on the three batched and on each alone.
    captured: dict[str, torch.Tensor] = {}
    head = model.stacked_transformer.prediction_header
    head.register_forward_pre_hook(
        lambda module, inputs: captured.update(proposal_features=inputs[0].detach().clone()))
    head.cls_opt.register_forward_pre_hook(
        lambda module, inputs: captured.update(confidence_logits=inputs[0].detach().clone()))
    input_keys = ("HISTORY", "POS", "LANE", "VALID_LEN")

    def run(batch: dict) -> dict[str, torch.Tensor]:
        captured.clear()
        with torch.no_grad():
            coord, conf = model(batch)
        return {"trajectories": coord, "confidences": conf, **captured}

    def model_inputs(batch: dict) -> dict[str, torch.Tensor]:
        return {k: batch[k] for k in input_keys}

    batch = collate_single_cpu(items)
    outputs = {"batch": run(batch), "scenes": []}
    inputs = {
        "batch": model_inputs(batch),
        "scenes": [],
        "names": [item["NAME"] for item in items],
        "city": [item["CITY_NAME"] for item in items],
        "theta": [float(item["THETA"]) for item in items],
        "norm_center": [item["NORM_CENTER"] for item in items],
        "future": [item["FUTURE"] for item in items],
        "lane_id": [item["LANE_ID"] for item in items],
    }
    for item in items:
        single = collate_single_cpu([item])
        inputs["scenes"].append(model_inputs(single))
        outputs["scenes"].append(run(single))

    # The public model's own batching consistency (valid agents only).
    worst = 0.0
    for b, (single, item) in enumerate(zip(outputs["scenes"], items, strict=True)):
        a = int(item["VALID_LEN"][0])
        for key, value in single.items():
            worst = max(worst, (outputs["batch"][key][b, :a] - value[0, :a]).abs().max().item())

    # (e) the fixture.
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    state = {k: v for k, v in model.state_dict().items() if k != PE_KEY}
    buffer = io.BytesIO()
    torch.save({"state_dict": state}, buffer)
    (out / CHECKPOINT).write_bytes(lzma.compress(buffer.getvalue(), preset=9))
    torch.save(inputs, out / INPUTS)
    torch.save(outputs, out / OUTPUTS)
    full = model.state_dict()
    (out / KEYS).write_text("key\tshape\n" + "".join(
        f"{k}\t{list(v.shape)}\n" for k, v in full.items()))

    commit = git_head(args.git_dir) if args.git_dir else "unknown (no --git-dir)"
    num_params = sum(p.numel() for p in model.parameters())
    write_readme(out, commit=commit, model_cfg=model_cfg, seed=args.seed, items=items,
                 num_params=num_params, num_tensors=len(full), batch_worst=worst,
                 public_hashes={f: sha256_file(reference / f) for f in PUBLIC_FILES})
    print(f"wrote {out}: commit {commit}, {num_params} parameters, "
          f"batched-vs-single (public) {worst:.2e}")


def write_readme(out: Path, *, commit: str, model_cfg: dict, seed: int, items: list,
                 num_params: int, num_tensors: int, batch_worst: float,
                 public_hashes: dict[str, str]) -> None:
    files = [CHECKPOINT, INPUTS, OUTPUTS, KEYS]
    scenes = "\n".join(
        f"  - `{item['NAME']}` ({item['CITY_NAME']}): {int(item['VALID_LEN'][0])} agents, "
        f"{int(item['VALID_LEN'][1])} lanes, theta {float(item['THETA']):.4f} rad"
        for item in items)
    cfg_text = "\n".join(f"      {k} = {v!r}" for k, v in model_cfg.items())
    import pandas
    import sklearn
    date = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    text = f"""# mmTransformer parity fixture

What the public mmTransformer model code (decisionforce/mmTransformer, Apache-2.0, the model
of Liu et al., CVPR 2021) computes on three small hand-made AV1-like scenarios with one fixed
set of random weights. `tests/model/mmtrans/test_parity.py` loads the same weights into
`model.mmtrans.MMTransformer` and asserts the same numbers (atol 1e-4).

## Provenance

- Public code: `github:decisionforce/mmTransformer` at commit `{commit}`, exported to a
  scratch folder outside this repository and run from there with this repo's venv
  (Python {sys.version.split()[0]}, torch {torch.__version__} on CPU in float32 with one
  thread, numpy {np.__version__}, pandas {pandas.__version__}, scikit-learn
  {sklearn.__version__}); never installed or copied here.
- Made by `tools/mmtrans_parity.py` on {date}:

      .venv/bin/python tools/mmtrans_parity.py --reference /tmp/mmtrans-ref \\
          --git-dir /work/.mirror/decisionforce+mmTransformer/repo \\
          --out tests/fixtures/mmtrans-parity

- Config: the released one, `config/demo.py` (Argoverse 1, 20 observed + 30 future frames at
  10 Hz, K = 6), read with `runpy` (its `Config` class needs addict/yapf; it only wraps the
  same dicts). Its `model` dict:

{cfg_text}

  The stacked transformer fixes the rest in code (`STF.__init__`): d_model 128, d_ff 256,
  2 heads, 2 layers in each of the trajectory encoder/decoder, lane encoder/decoder and
  social encoder, position embedding 64, proposal summary 128, dropout 0.
  `queries_dim`, `K`, `num_guesses`, `increasetime`, `aux_task` are not read by the forward.
- Weights: `torch.manual_seed({seed})`, then the public initialisation (`mmTrans(STF, cfg)`:
  xavier-uniform on every matrix, orthogonal query embedding, PyTorch's default biases);
  then every LayerNorm weight += U(-0.3, 0.3) and bias += U(-0.2, 0.2) (generator seed
  {seed + 1}); then every tensor is rounded to a grid of 2^(floor(log2 max|w|) - 3), at most
  15 steps from zero. The rounded values are exact in float32 and are what the public
  model ran with; the rounding only lets the checkpoint compress ({num_params:,} parameters).
- Shims: the public preprocessing imports the Argoverse API (`argoverse.data_loading...`,
  `argoverse.map_representation.map_api`) at module level; the script writes import-only
  stand-ins into `<reference>/_tempens_shims` and injects `HandMadeMap` (in the script) for
  `ArgoverseMap`, implementing the five calls the preprocessing makes (lane ids in a
  Manhattan box, by centerline bounding box; centerline; intersection; turn; traffic
  control). pandas >= 3 hands out read-only `DataFrame.values` (copy-on-write) and the
  public preprocessing edits them in place (`xys -= norm_center`), so while it runs the
  script makes `DataFrame.values` return a fresh copy, which is what a column selection
  gave under the pandas 1 it was written for. Nothing of the model or its forward is
  shimmed; the model runs as published.
- Public files used (sha256):

{chr(10).join(f"  - `{f}` `{h}`" for f, h in public_hashes.items())}

## Scenarios

Raw AV1 sequence tables (TIMESTAMP, TRACK_ID, OBJECT_TYPE, X, Y, CITY_NAME; 50 rows per fully
observed track at 10 Hz) and a hand-made lane map, built in the script from straight lines,
arcs and a little seeded noise, then taken through the public preprocessing unchanged:
`ArgoverseConvertor.process_case` (nearby objects within 56 m, lanes within 65 m, edge
padding, heading fit and rotation), `save_map` (centerlines edge-padded to 10 points + 3
attributes), `STFDataset.__getitem__` (lanes centred and rotated) and `collate_single_cpu`
(zero padding). Kept after the preprocessing's filters:

{scenes}

## Files

- `{CHECKPOINT}`: `torch.load(io.BytesIO(lzma.decompress(data)))` gives `{{"state_dict":
  ...}}`, the layout of the public `save_checkpoint`/`load_checkpoint`, with the public key
  names ({num_tensors - 1} of the {num_tensors} entries: the buffer `{PE_KEY}`, the
  sinusoidal table [5000, 128], is left out; a public model loads it with `strict=False`).
  Includes the public modules the forward never calls (`stacked_transformer.social_dec.*`,
  `stacked_transformer.prediction_header.dis_emb.*`).
- `{KEYS}`: every key of the public `state_dict()` with its shape.
- `{INPUTS}` (`torch.load`): `batch` and `scenes` (a list, one B = 1 batch per scenario) of
  the public forward's inputs: `HISTORY` [B, A, 19, 4] (per step between two observed frames:
  dx, dy, mean timestamp in s, both-observed mask), `POS` [B, A, 2] (last observed position),
  `LANE` [B, L, 10, 5] (centerline x, y; intersection 1/2, turn none/left/right 1/2/3,
  traffic control 1/2), `VALID_LEN` [B, 2] (agents, lanes; int64). Coordinates are centred on
  the focal agent (row 0) at its last observed frame and rotated by `theta` (its heading to
  +y). Also `names`, `city`, `theta`, `norm_center`, `future` [A, 30, 3], `lane_id`.
- `{OUTPUTS}` (`torch.load`): `batch` and `scenes`, each with `trajectories`
  [B, A, 6, 30, 2] (cumulated displacements, same frame), `confidences` [B, A, 6]
  (softmax over the 6), and two tensors recorded with forward pre-hooks:
  `proposal_features` [B, A, 6, 256] (the input of the public `prediction_header`) and
  `confidence_logits` [B, A, 6] (the input of its `cls_opt` softmax). Every agent row,
  padded ones included.

Public model, batched against alone, over valid agents: max abs difference {batch_worst:.1e}.

## sha256

{chr(10).join(f"- `{f}` `{sha256_file(out / f)}`" for f in files)}
"""
    (out / "README.md").write_text(text)


if __name__ == "__main__":
    main()
