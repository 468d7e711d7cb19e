"""The benches' shared harness: clocks and repeat loops, memory, fresh processes, host facts
and the JSON written under ``<data>/bench/``."""

from __future__ import annotations

import argparse
import json
import mmap
import os
import platform
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch

from model.errors import InputError
from pipeline.bench import harness
from pipeline.options import DATA_ENV


def fake_clock(*ticks: float) -> Callable[[], float]:
    """A clock that reads ``ticks`` in turn (and fails if read once too often)."""
    return iter(ticks).__next__


def test_timed_returns_the_result_and_the_clock_difference():
    assert harness.timed(lambda: "out", fake_clock(10.0, 12.5)) == ("out", 2.5)
    out, seconds = harness.timed(lambda: sum(range(1000)), harness.THREAD_CPU, device="cpu")
    assert out == 499500 and seconds >= 0


def test_time_calls_warms_up_untimed_then_times_each_repeat():
    calls = []
    # Reads of the clock: start and end of each timed call only, not of the warm-up ones.
    timings = harness.time_calls(lambda: calls.append(1), repeats=3, warmup=2,
                                 clock=fake_clock(0.0, 1.0, 1.0, 4.0, 4.0, 6.0))
    assert len(calls) == 5
    assert timings.seconds == (1.0, 3.0, 2.0)
    assert (timings.median, timings.min) == (2.0, 1.0)
    assert timings.percentile(90) == pytest.approx(np.percentile([1.0, 3.0, 2.0], 90))
    assert timings.percentile(0) == 1.0 and timings.percentile(100) == 3.0


def test_bad_repeat_loops_are_refused():
    never = fake_clock()  # reading it raises StopIteration: nothing may run
    with pytest.raises(InputError, match="--repeats must be >= 1, got 0"):
        harness.time_calls(lambda: 1 / 0, repeats=0, clock=never)
    with pytest.raises(InputError, match="--warmup must be >= 0, got -1"):
        harness.time_calls(lambda: 1 / 0, repeats=1, warmup=-1, clock=never)
    with pytest.raises(InputError, match="--frames must be >= 1"):
        harness.check_counts(0, names=("--frames", "--warmup"))
    with pytest.raises(ValueError, match="at least one time"):
        harness.Timings(())
    with pytest.raises(ValueError, match="not in"):
        harness.Timings((1.0,)).percentile(101)


def test_memory_readings():
    current = harness.rss_mib()
    assert 0 < current <= harness.peak_rss_mib() + 1  # ru_maxrss lags by at most a page
    # 64 MiB of fresh pages from the kernel, touched: heap memory freed earlier in a long
    # test process may be reused without the resident set growing.
    block = mmap.mmap(-1, 64 * harness.MIB)
    block.write(b"\1" * (64 * harness.MIB))
    assert harness.peak_rss_mib() >= current + 60
    peak = harness.high_water_mib(os.getpid())
    if peak is not None:  # Linux
        assert peak >= harness.rss_mib() - 1 >= current + 60 - 1
    block.close()
    assert harness.cuda_peak_mib("cpu") is None and harness.cuda_peak_mib(None) is None


def test_measure_times_the_block_and_has_no_device_peak_on_the_cpu():
    with harness.measure(torch.device("cpu")) as m:
        assert m.seconds == 0.0  # filled in when the block ends
        sum(range(10_000))
    assert m.seconds > 0 and m.peak_gpu_mib is None


def test_in_fresh_process_runs_in_another_interpreter_and_raises_its_errors():
    assert harness.in_fresh_process(os.getpid) != os.getpid()
    with pytest.raises(ValueError, match="invalid literal"):
        harness.in_fresh_process(int, "not a number")
    with pytest.raises(TypeError, match="module-level function"):
        harness.in_fresh_process(lambda: 1)


def test_host_facts():
    host = harness.Host.capture()
    assert host.python == platform.python_version() and host.torch == torch.__version__
    assert host.cpu_count == os.cpu_count() and host.machine == platform.machine()
    assert host.cpu == (platform.processor() or platform.machine()) != ""
    average = harness.load_average()
    assert average is None or (len(average) == 3 and min(average) >= 0)


def test_out_defaults_under_the_data_root(tmp_path, monkeypatch):
    monkeypatch.setenv(DATA_ENV, str(tmp_path))
    parser = argparse.ArgumentParser()
    harness.add_out(parser, "model")
    assert parser.parse_args([]).out == tmp_path / "bench" / "model.json"
    assert parser.parse_args(["--out", "x.json"]).out == Path("x.json")


def test_write_result_is_atomic_and_keeps_the_previous_result_on_failure(tmp_path):
    out = tmp_path / "deep" / "er" / "r.json"
    text = harness.write_result(out, {"a": 1, "b": [1.5, None]})
    assert out.read_text() == text and json.loads(text) == {"a": 1, "b": [1.5, None]}
    with pytest.raises(TypeError, match="not JSON serializable"):
        harness.write_result(out, {"a": object()})
    with pytest.raises(TypeError, match="a bench result is a mapping"):
        harness.write_result(out, [1, 2])  # type: ignore[arg-type]
    assert json.loads(out.read_text()) == {"a": 1, "b": [1.5, None]}
    assert sorted(p.name for p in out.parent.iterdir()) == ["r.json"]  # no temporary left


def test_print_summary(capsys, tmp_path):
    harness.print_summary("bench-x", tmp_path / "x.json", "1.5 ms")
    harness.print_summary("bench-x", tmp_path / "x.json")
    assert capsys.readouterr().out.splitlines() == [f"bench-x: 1.5 ms -> {tmp_path}/x.json",
                                                    f"bench-x -> {tmp_path}/x.json"]


def test_fixture_paths():
    assert harness.AV2_VAL == harness.SHARED / "av2-fixtures" / "val"
    assert harness.PARITY_CKPT.parent == harness.PARITY
    assert (harness.REPO / "pipeline" / "bench" / "harness.py").is_file()
