"""Writing scenarios in AV2's on-disk layout, atomically, and the Dask batch task.

``<root>/<split>/<scenario_id>/scenario_<id>.parquet`` and ``log_map_archive_<id>.json``, and
in a world of non-default parameters ``behaviour_<id>.json``: each tracked agent's intent
events (``pipeline.synth.traffic.intent_events``), which the files alone cannot show.
Each scenario is written into a hidden temporary folder and renamed into place, so an
interrupted run never leaves a half-written scenario, and a rerun skips finished ones.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import pyarrow.parquet as pq

from pipeline.synth.params import DEFAULT_WORLD, WorldParams
from pipeline.synth.scenario import Scenario, generate, scenario_id


def scenario_files(root: Path, split: str, sid: str) -> tuple[Path, Path]:
    """Paths of the scenario parquet and map JSON of ``sid``."""
    folder = root / split / sid
    return folder / f"scenario_{sid}.parquet", folder / f"log_map_archive_{sid}.json"


def write_scenario(root: Path, split: str, scenario: Scenario) -> None:
    """Write ``scenario`` under ``root/split`` through a temporary folder and a rename."""
    sid = scenario.scenario_id
    tmp = root / split / f".tmp-{sid}"
    if tmp.exists():  # left over from an interrupted run
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    # Fixed writer options (and no timestamps anywhere) keep the files byte-identical.
    pq.write_table(scenario.table, tmp / f"scenario_{sid}.parquet", compression="snappy",
                   version="2.6", data_page_version="1.0")
    (tmp / f"log_map_archive_{sid}.json").write_text(scenario.map_json)
    if scenario.behaviour is not None:  # beside AV2's two files; AV2 readers ignore it
        (tmp / f"behaviour_{sid}.json").write_text(
            json.dumps(scenario.behaviour, sort_keys=True))
    final = root / split / sid
    if final.exists():  # incomplete: someone removed one of its files
        shutil.rmtree(final)
    os.replace(tmp, final)


@dataclass
class BatchResult:
    """What one batch did: scenarios written and skipped (already complete)."""

    split: str
    written: int
    skipped: int


def run_batch(root: str, seed: int, split: str, start: int, stop: int,
              world: WorldParams = DEFAULT_WORLD) -> BatchResult:
    """Generate and write scenarios ``start .. stop-1`` of ``split`` (a Dask task)."""
    base = Path(root)
    written = skipped = 0
    for index in range(start, stop):
        sid = scenario_id(seed, split, index)
        if all(p.exists() for p in scenario_files(base, split, sid)):
            skipped += 1
            continue
        write_scenario(base, split, generate(seed, split, index, world))
        written += 1
    return BatchResult(split, written, skipped)
