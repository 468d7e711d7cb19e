"""The training curves of a study and v2's plateau rule (``pipeline.repro.curves``)."""

from __future__ import annotations

import json

from pipeline.repro.curves import logged_curve, plateau_epoch, write_curves


def test_the_plateau_is_two_successive_epochs_under_2_percent():
    assert plateau_epoch([3.0, 2.0, 1.99, 1.98, 1.0]) == 3
    assert plateau_epoch([3.0, 2.0, 1.0, 0.5]) is None
    # A worse epoch improves by less than 2% too.
    assert plateau_epoch([2.0, 2.5, 2.6, 1.0]) == 2
    assert plateau_epoch([2.0, 1.0]) is None


def write_log(folder, version, rows):
    log = folder / "logs" / f"version_{version}" / "metrics.csv"
    log.parent.mkdir(parents=True)
    log.write_text("epoch,step,train_total,val_minFDE\n" + "".join(
        f"{e},{10 * e},0.5,\n{e},{10 * e + 9},,{v}\n" for e, v in rows))


def test_a_resumed_sitting_overrides_the_epochs_it_ran_again(tmp_path):
    write_log(tmp_path, 0, [(0, 3.0), (1, 2.0), (2, 1.9)])
    write_log(tmp_path, 2, [(2, 1.8), (3, 1.7)])
    assert logged_curve(tmp_path) == [3.0, 2.0, 1.8, 1.7]
    write_log(tmp_path, 10, [(3, 1.6)])  # after version_2, though before it by name
    assert logged_curve(tmp_path) == [3.0, 2.0, 1.8, 1.6]
    assert logged_curve(tmp_path / "nothing") is None


def test_curves_are_written_and_kept_where_the_logs_are_gone(tmp_path):
    base = tmp_path / "base" / "metrics.json"
    base.parent.mkdir()
    base.write_text(json.dumps({"per_epoch": [{"val_minFDE": v} for v in (3.0, 2.0, 1.99,
                                                                          1.98)]}))
    decoder = tmp_path / "agg-a"
    write_log(decoder, 0, [(0, 1.2), (1, 1.1), (2, 1.15)])
    (decoder / "metrics.json").write_text(json.dumps({"val_minFDE_start": 1.3}))
    out = tmp_path / "out"
    md = write_curves(out, "v", base, {"agg-a": decoder})
    figures = json.loads((out / "v-curves.json").read_text())
    assert figures["base"]["chosen_epoch"] == 3 and figures["base"]["plateau_epoch"] == 3
    assert figures["decoders"]["agg-a"]["chosen_epoch"] == 1
    assert not figures["decoders"]["agg-a"]["plateaued_before_chosen"]
    row = "| `agg-a` | 3 | 1.300 | 1.200 | 1 | 1.100 | 1.150 | not reached | no |"
    assert row in md.read_text()
    # On a bare machine the kept decoders have no logs: the curves written stay.
    before = md.read_text()
    assert write_curves(out, "v", base, {"agg-a": tmp_path / "gone"}) == md
    assert md.read_text() == before
