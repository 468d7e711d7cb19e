"""The default world stays what v1, v2 and v3 were measured on, value for value."""

from __future__ import annotations

import hashlib

import numpy as np

from pipeline.synth.scenario import generate

#: (seed, split, index) of the scenarios fingerprinted: two worlds' seeds, every split.
SAMPLED = [(2024, "train", 0), (2024, "val", 3), (2024, "test", 1), (6113, "train", 7),
           (6113, "val", 2240), (7, "val", 11)]
#: sha256 of their tables' values and map text, taken before the generator had parameters.
FINGERPRINT = "ce1445d13cd4b404fc101fc1591e15dcb0eefa66da5e5259f4495db6faa368d0"


def scenario_digest(seed: int, split: str, index: int, world=None) -> str:
    """sha256 of one scenario's column values (not the Parquet bytes, which name the
    pyarrow version) and its map JSON."""
    scenario = generate(seed, split, index) if world is None else generate(
        seed, split, index, world)
    digest = hashlib.sha256()
    for name in scenario.table.column_names:
        values = scenario.table.column(name).to_numpy(zero_copy_only=False)
        digest.update(name.encode())
        digest.update(values.astype(str).tobytes() if values.dtype == object
                      else np.ascontiguousarray(values).tobytes())
    digest.update(scenario.map_json.encode())
    return digest.hexdigest()


def world_fingerprint(world=None) -> str:
    return hashlib.sha256("".join(scenario_digest(*key, world=world) for key in SAMPLED)
                          .encode()).hexdigest()


def test_the_default_world_is_unchanged():
    assert world_fingerprint() == FINGERPRINT
