"""Where a training chooses its epoch when not told: ``select`` if there is one."""

from __future__ import annotations

from pipeline.train.module import choose_select_split


def test_select_is_the_default_when_it_exists():
    assert choose_select_split(None, True, "train-base") == ("select", None)


def test_without_select_val_is_chosen_with_a_one_line_warning():
    split, warning = choose_select_split(None, False, "train-agg")
    assert split == "val" and "\n" not in warning
    assert warning.startswith("tempens train-agg: warning: no 'select' split")


def test_an_explicit_split_is_kept():
    assert choose_select_split("val", True, "train-base") == ("val", None)
    assert choose_select_split("other", False, "train-base") == ("other", None)
