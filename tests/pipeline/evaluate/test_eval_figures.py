import numpy as np
import pytest
from matplotlib.figure import Figure

from pipeline.evaluate.errors import EvaluationError
from pipeline.evaluate.figures import COLOURS, plot_case, plot_metric_bars, select_cases

PNG = b"\x89PNG\r\n\x1a\n"


def case(rng):
    h = 20
    t = np.linspace(0, 1, h)[:, None]
    lanes = [np.stack([np.linspace(-20, 40, 30), np.full(30, y)], axis=1) for y in (-2, 2)]
    history = np.stack([np.linspace(-20, 0, 15), np.zeros(15)], axis=1)
    gt = t * [30.0, 5.0]
    single = t[None] * rng.normal([30, 0], 3, size=(6, 1, 2))
    learned = t[None] * rng.normal([30, 5], 2, size=(6, 1, 2))
    candidates = t[None] * rng.normal([30, 2], 4, size=(60, 1, 2))
    return lanes, history, gt, single, learned, candidates


def test_plot_case_writes_a_png(tmp_path):
    path = plot_case(tmp_path / "figures" / "case.png", *case(np.random.default_rng(0)),
                     title="scenario x")
    data = path.read_bytes()
    assert data.startswith(PNG) and len(data) > 5000


def test_plot_case_on_given_axes_uses_the_papers_colours():
    fig = Figure()
    ax = fig.add_subplot()
    assert plot_case(ax, *case(np.random.default_rng(1))) is None
    colours = [line.get_color() for line in ax.lines]
    assert colours.count(COLOURS["candidate"]) == 60
    assert colours.count(COLOURS["single_frame"]) == 6 and colours.count(COLOURS["learned"]) == 6
    assert colours.count(COLOURS["gt"]) == 1 and colours.count(COLOURS["lane"]) == 2


def test_plot_case_rejects_bad_shapes(tmp_path):
    lanes, history, gt, single, learned, candidates = case(np.random.default_rng(2))
    with pytest.raises(EvaluationError, match="learned"):
        plot_case(tmp_path / "x.png", lanes, history, gt, single, learned[0], candidates)


def test_select_cases_picks_baseline_misses_the_method_hits():
    base = np.array([3.0, 5.0, 1.0, 2.5, 9.0, 2.1])
    method = np.array([1.0, 1.5, 0.5, 2.4, 3.0, 2.0])
    # Misses turned into hits: 0 (gain 2.0), 1 (3.5), 5 (0.1); 3 and 4 still miss.
    np.testing.assert_array_equal(select_cases(base, method, 5), [1, 0, 5])
    np.testing.assert_array_equal(select_cases(base, method, 2), [1, 0])
    with pytest.raises(EvaluationError):
        select_cases(base, method[:3], 2)


def test_metric_bars_write_a_png(tmp_path):
    means = {"single_frame": {"minADE6": 0.5, "minFDE6": 1.0, "MR6": 0.1},
             "learned_add": {"minADE6": 0.48, "minFDE6": 0.94, "MR6": 0.09}}
    path = plot_metric_bars(means, tmp_path / "bars.png", metrics=("minADE6", "minFDE6", "MR6"))
    assert path.read_bytes().startswith(PNG) and path.stat().st_size > 5000
    with pytest.raises(EvaluationError):
        plot_metric_bars({}, tmp_path / "none.png")
