"""Random access to shards: scenarios, and windows (scenario, variant, frame) cut from them."""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa
import torch.utils.data

from pipeline.config import Variant
from pipeline.shards.codec import decode_map, decode_scene
from pipeline.shards.layout import SCHEMA_VERSION
from pipeline.shards.scenario import ScenarioRecord
from pipeline.shards.windows import cut_window


class ShardFormatError(ValueError):
    """A shard folder that is missing, incomplete or written by another schema version."""


def load_manifest(split_dir: Path) -> dict:
    path = split_dir / "manifest.json"
    try:
        manifest = json.loads(path.read_text())
    except FileNotFoundError:
        raise ShardFormatError(f"{path}: no shard manifest (run `tempens shards` first)") from None
    except ValueError as err:
        raise ShardFormatError(f"{path}: unreadable manifest ({err})") from None
    if manifest.get("schema_version") != SCHEMA_VERSION:
        raise ShardFormatError(f"{path}: schema version {manifest.get('schema_version')}, "
                               f"this code reads {SCHEMA_VERSION}; rebuild the shards")
    return manifest


class ShardStore:
    """The scenarios of one split, in manifest order (shard by shard, row by row).

    Shard files are memory-mapped on first use in each process, so a store can be handed to
    DataLoader workers before they fork. The last decoded scenario and map are kept: windows
    come scenario by scenario, and scenarios sharing a map are neighbours in a shard.
    """

    def __init__(self, root: Path | str, split: str):
        self.split_dir = Path(root) / split
        self.split = split
        self.manifest = load_manifest(self.split_dir)
        self.fingerprint: str = self.manifest["fingerprint"]
        self._rows: list[tuple[int, int]] = [
            (s, r) for s, shard in enumerate(self.manifest["shards"])
            for r in range(len(shard["scenarios"]))]
        self._first: list[int] = np.cumsum(
            [0] + [len(s["scenarios"]) for s in self.manifest["shards"]]).tolist()
        self.scenario_ids: list[str] = [
            sid for shard in self.manifest["shards"] for sid in shard["scenarios"]]
        self._tables: dict[int, pa.Table] = {}
        self._pid = os.getpid()
        self._last: tuple[int, ScenarioRecord] | None = None
        self._last_map: tuple[tuple[int, int], dict[str, np.ndarray]] | None = None

    def __len__(self) -> int:
        return len(self._rows)

    def _table(self, shard: int) -> pa.Table:
        if self._pid != os.getpid():  # forked: mappings and cache belong to the parent
            self._tables, self._last, self._last_map = {}, None, None
            self._pid = os.getpid()
        if shard not in self._tables:
            path = self.split_dir / self.manifest["shards"][shard]["file"]
            self._tables[shard] = pa.ipc.open_file(pa.memory_map(str(path))).read_all()
        return self._tables[shard]

    def record(self, index: int) -> ScenarioRecord:
        """Decode scenario ``index`` (its map arrays may be shared with other scenarios')."""
        if self._last is not None and self._last[0] == index and self._pid == os.getpid():
            return self._last[1]
        shard, row = self._rows[index]
        table = self._table(shard)
        key = (shard, table.column("map_row")[row].as_py())
        if self._last_map is None or self._last_map[0] != key:
            self._last_map = (key, decode_map(table.column("map")[key[1]].as_buffer()))
        record = ScenarioRecord(**decode_scene(table.column("record")[row].as_buffer()),
                                **self._last_map[1])
        self._last = (index, record)
        return record

    def windows(self, variant: Variant, frames: Sequence[int] | None = None
                ) -> list[tuple[int, int]]:
        """(scenario index, current step) of every window of ``variant``.

        ``frames`` restricts the current steps (default: the variant's M frames); scenarios the
        manifest excluded for this variant (e.g. focal track unobserved at a frame) are absent.
        """
        steps = variant.frame_steps if frames is None else tuple(frames)
        out = []
        for s, shard in enumerate(self.manifest["shards"]):
            if variant.name not in shard["windows"]:
                raise ShardFormatError(f"{self.split_dir}: split {self.split!r} has no "
                                       f"{variant.name} windows")
            out.extend((self._first[s] + row, c) for row in shard["windows"][variant.name]
                       for c in steps)
        return out


class WindowDataset(torch.utils.data.Dataset):
    """One model input per window, as ``pipeline.shards.windows.cut_window`` returns it."""

    def __init__(self, root: Path | str, split: str, variant: Variant,
                 frames: Sequence[int] | None = None):
        self.store = ShardStore(root, split)
        self.variant = variant
        self.index = self.store.windows(variant, frames)

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        scenario, current_step = self.index[i]
        scene = cut_window(self.store.record(scenario), self.variant.num_historical_steps,
                           self.variant.num_future_steps, current_step)
        scene["scenario_id"] = np.array(self.store.scenario_ids[scenario])
        scene["current_step"] = np.array(current_step)
        return scene
