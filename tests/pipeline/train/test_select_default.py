"""Where a training chooses its epoch when not told: ``select`` if there is one."""

from __future__ import annotations

from pipeline.train.module import choose_select_split


def test_select_is_the_default_when_it_exists(capsys):
    assert choose_select_split(None, True, "train-base") == "select"
    assert capsys.readouterr().err == ""


def test_without_select_val_is_chosen_with_a_one_line_warning(capsys):
    assert choose_select_split(None, False, "train-agg") == "val"
    [line] = capsys.readouterr().err.splitlines()
    assert line.startswith("tempens train-agg: warning: no 'select' split")


def test_an_explicit_split_is_kept(capsys):
    assert choose_select_split("val", True, "train-base") == "val"
    assert choose_select_split("other", False, "train-base") == "other"
    assert capsys.readouterr().err == ""
