import pytest

from model.variant import TOTAL_STEPS, V40_70, V50_60, get_variant


def test_v50_60_frames_and_horizon():
    assert V50_60.frame_steps == tuple(range(50, 60))
    assert V50_60.eval_start == 60 and V50_60.eval_steps == 50
    assert V50_60.eval_interval == (10, 60)
    assert V50_60.window(50) == (1, 111)
    # The oldest frame predicts 51..110: steps 60..109 are its indices 9..58.
    assert V50_60.horizon_slice(50) == slice(9, 59)
    assert V50_60.horizon_slice(59) == slice(0, 50)


def test_v40_70_frames_and_horizon():
    assert V40_70.frame_steps == tuple(range(40, 50))
    assert V40_70.eval_interval == (0, 60)
    assert V40_70.horizon_slice(49) == slice(0, 60)
    assert V40_70.horizon_slice(40) == slice(9, 69)
    assert not V40_70.needs_future and V50_60.needs_future


@pytest.mark.parametrize("variant", [V50_60, V40_70])
def test_horizon_fits_every_frame(variant):
    for c in variant.frame_steps:
        s = variant.horizon_slice(c)
        assert 0 <= s.start and s.stop <= variant.num_future_steps
        assert c + 1 + s.start == variant.eval_start and c + s.stop == TOTAL_STEPS - 1
    assert variant.num_future_steps % variant.num_recurrent_steps == 0


def test_get_variant():
    assert get_variant("V50_60") is V50_60 and get_variant("40_70") is V40_70
    with pytest.raises(ValueError, match="unknown variant"):
        get_variant("30_80")


def test_a_lagged_variant_is_its_family_one_step_back():
    lagged = get_variant("50_60-lag1")
    assert lagged == V50_60.lagged(1) and lagged.family == "50_60" and lagged.lag == 1
    assert lagged.frame_steps == tuple(range(49, 59)) and lagged.eval_start == 59
    assert lagged.window(49) == (0, 110)  # the oldest frame still fits the scenario
    assert lagged.lagged(0) is V50_60 and V40_70.lagged(1).frame_steps[0] == 39
    # Where the latest frame's rows sit in the lagged frame's F steps: one step later.
    assert V50_60.horizon_slice(lagged.latest_step) == slice(1, 51)
    with pytest.raises(ValueError, match="a lag must be in 0..49"):
        V50_60.lagged(50)
    with pytest.raises(ValueError, match="unknown variant"):
        get_variant("30_80-lag1")
