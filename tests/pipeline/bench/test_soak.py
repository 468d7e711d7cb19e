"""``tempens bench-soak`` (``pipeline.bench.soak``): the kill-and-rerun at a small size, on a
real ``dask scheduler`` and two ``dask worker`` processes; and its pieces."""

from __future__ import annotations

import json

import numpy as np
import pytest
import zarr

from model.errors import InputError
from pipeline.bench import soak
from pipeline.bench.timeline import read_timeline
from pipeline.cache.writer import PartTask


def test_a_soak_killed_halfway_finishes_as_an_uninterrupted_run(tmp_path, base_ckpt, tempens):
    out = tmp_path / "soak.json"
    spec = soak.SoakSpec(tmp_path / "work", base_ckpt, scenarios=24, scenarios_per_part=2,
                         kill_at=0.25, reference="full", out=out, svg=tmp_path / "soak.svg")
    done = tempens("bench-soak", "--work", spec.work, "--base-ckpt", base_ckpt, "--scenarios",
                   "24", "--scenarios-per-part", "2", "--kill-at", "0.25", "--reference",
                   "full", "--out", out, "--svg", spec.svg, timeout=600)
    assert done.stdout.strip().splitlines()[-1].startswith("bench-soak: 12 parts, killed at")
    result = json.loads(out.read_text())
    kill = result["kill"]
    assert result["cache_interrupted"]["killed"]
    assert 3 <= kill["complete_at_kill"] < kill["parts"] == 12
    # No part that was complete at the kill was computed again; the rerun built the rest.
    assert kill["complete_parts_built_again"] == []
    assert kill["parts_built_by_rerun"] == kill["parts"] - kill["complete_at_kill"]
    assert result["parts_differing_from_reference"] == []
    assert result["digest"] == result["reference_digest"]
    built = sorted(r["part"] for r in result["parts"])
    assert built == list(range(12))  # each part once in the timeline: reused ones left out
    assert all(r["seconds"] > 0 and r["peak_rss_mib"] for r in result["parts"])
    assert len(result["worker_peak_rss_mib"]) >= 2
    assert (tmp_path / "soak.svg").read_text().startswith("<svg")
    # The sample reference (the default at scale) builds its parts in this process, the same.
    store = tmp_path / "work" / "cache" / "50_60" / "val.zarr"
    parts = sorted(soak.complete_parts(store))
    sample = soak.sample_reference(spec, tmp_path / "work" / "shards", parts[:3], parts[3:],
                                   kill["in_flight_at_kill"])
    assert set(kill["in_flight_at_kill"]) <= set(sample) and len(sample) >= 2 * soak.SAMPLE
    assert all(digest == soak.part_digest(store / "parts" / name)
               for name, digest in sample.items())


def test_a_soak_needs_a_kill_point_inside_the_run(tmp_path, base_ckpt):
    with pytest.raises(InputError, match="--kill-at"):
        soak.run_soak(soak.SoakSpec(tmp_path, base_ckpt, kill_at=1.0))
    with pytest.raises(InputError, match="no base checkpoint"):
        soak.run_soak(soak.SoakSpec(tmp_path, tmp_path / "missing.ckpt"))


def test_a_world_stopped_halfway_is_finished_not_taken_as_whole(tmp_path, base_ckpt):
    spec = soak.SoakSpec(tmp_path / "work", base_ckpt, scenarios=3)
    spec.work.mkdir()
    root = spec.work / "world"
    soak.make_world(spec, root)
    files = sorted(p for p in root.rglob("*") if p.is_file())
    assert (root / "synth.json") in files and len(files) > 3
    lost = next(p for p in files if p.suffix == ".parquet")
    lost.unlink()  # as if killed while writing that scenario
    soak.make_world(spec, root)
    assert sorted(p for p in root.rglob("*") if p.is_file()) == files


def row(start, seconds, rss):
    return {"start_s": start, "s_per_scenario": seconds, "peak_rss_mib": rss}


def test_flatness_compares_the_last_tenth_with_the_first():
    steady = [row(i, 1.0 + 0.01 * (i % 3), 500.0) for i in range(40)]
    assert soak.flatness(steady)["flat"]
    growing = [row(i, 1.0, 500.0 + 10 * i) for i in range(40)]
    report = soak.flatness(growing)
    assert not report["flat"] and report["peak_rss_mib"]["ratio"] > 1.1
    slowing = [row(i, 1.0 + (0.5 if i >= 36 else 0.0), 500.0) for i in range(40)]
    assert not soak.flatness(slowing)["flat"]


def test_a_part_digest_sees_one_changed_value(tmp_path):
    group = zarr.open_group(str(tmp_path / "part"), mode="w")
    group.attrs["planned"] = [0, 1]
    group.create_array("x", data=np.arange(6, dtype=np.float32))
    before = soak.part_digest(tmp_path / "part")
    group["x"][2] = 7.0
    assert soak.part_digest(tmp_path / "part") != before


def test_a_line_cut_by_a_kill_is_left_out(tmp_path):
    path = tmp_path / "timeline.jsonl"
    path.write_text(json.dumps({"key": "a", "state": "memory"}) + '\n{"key": "b", "sta')
    assert [line["key"] for line in read_timeline(path)] == ["a"]
    assert read_timeline(tmp_path / "none.jsonl") == []


def test_in_flight_parts_were_assigned_and_never_finished():
    key = "cache-50_60-val-part-{:05d}-0a1b2c3d".format
    timeline = [{"key": key(1), "state": "processing"}, {"key": key(1), "state": "memory"},
                {"key": key(2), "state": "processing"},
                {"key": "shard-val-x", "state": "processing"}]
    assert soak.assigned_unfinished(timeline) == ["00002"]


def test_part_keys_name_the_part_and_differ_per_store():
    def task(store):
        return PartTask(7, (0,), "shards", "val", "50_60", store, "b.ckpt", "0" * 64, "focal",
                        "float16", "cpu", None, 1)

    a, b = task("/x/cache/50_60/val.zarr").key, task("/y/cache/50_60/val.zarr").key
    assert soak._PART.search(a).group(1) == "00007" and a != b
