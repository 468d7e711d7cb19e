"""``bench-worlds``: the base's training step on two worlds, side by side."""

from __future__ import annotations

import json

import pytest

from model.errors import InputError
from pipeline.cli import main


@pytest.fixture(scope="module")
def two_worlds(tmp_path_factory):
    root = tmp_path_factory.mktemp("worlds")
    for world in ("default", "av2-like"):
        assert main(["synth", "--world", world, "--out", str(root / world), "--train", "3",
                     "--val", "0", "--test", "0", "--seed", "5", "--workers", "1"]) == 0
        assert main(["shards", "--root", str(root / world), "--out", str(root / f"{world}-s"),
                     "--splits", "train", "--workers", "1"]) == 0
    return root


def test_it_times_each_world_and_its_ratio_to_the_first(two_worlds, tmp_path, tempens):
    out = tmp_path / "worlds.json"
    done = tempens("bench-worlds", "--shards", two_worlds / "default-s",
                   two_worlds / "av2-like-s", "--names", "default", "av2-like",
                   "--repeats", "2", "--warmup", "0", "--batch-size", "2", "--out", out)
    worlds = json.loads(out.read_text())["worlds"]
    assert [w["name"] for w in worlds] == ["default", "av2-like"]
    assert worlds[0]["ratio_to_first"] == 1.0 and len(worlds[1]["seconds"]) == 2
    assert worlds[1]["ratio_to_first"] == pytest.approx(
        worlds[1]["median_s"] / worlds[0]["median_s"])
    # The av2-like world's scenes hold more agents: what makes its steps dearer.
    assert worlds[1]["agents_per_batch"] > 1.5 * worlds[0]["agents_per_batch"]
    assert done.stdout.strip().splitlines()[-1].startswith("bench-worlds: av2-like x")


def test_bad_input_is_refused(two_worlds, tmp_path):
    with pytest.raises(InputError, match="no train/manifest.json"):
        main(["bench-worlds", "--shards", str(tmp_path), "--out", str(tmp_path / "x.json")])
    with pytest.raises(InputError, match="1 names for 2 shard roots"):
        main(["bench-worlds", "--shards", str(two_worlds / "default-s"),
              str(two_worlds / "av2-like-s"), "--names", "one", "--out",
              str(tmp_path / "x.json")])
    assert not (tmp_path / "x.json").exists()
