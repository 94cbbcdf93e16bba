"""The microbenchmarks' one stopwatch (`app.core.timing`): calls, warm-up, medians."""

import itertools

import pytest

from app.core import timing


def test_time_calls_counts_warmup_keeps_the_last_result_and_takes_medians(monkeypatch):
    calls = []
    walls = iter([0.0, 1.0, 10.0, 13.0, 20.0, 22.0])  # three calls of 1, 3 and 2 s
    cpus = iter([0.0, 0.5, 5.0, 5.5, 9.0, 9.25])  # 0.5, 0.5 and 0.25 s of CPU
    monkeypatch.setattr(timing.time, "perf_counter", lambda: next(walls))
    monkeypatch.setattr(timing.time, "process_time", lambda: next(cpus))
    t = timing.time_calls(lambda: calls.append(len(calls)) or len(calls), 3, warmup=True)
    assert len(calls) == 4 and t.out == 4  # one untimed warm-up call, then three timed
    assert (t.wall_s, t.cpu_s) == (2.0, 0.5)


def test_median_time_and_paired_times(monkeypatch):
    clock = itertools.count()
    monkeypatch.setattr(timing.time, "perf_counter", lambda: float(next(clock)))
    monkeypatch.setattr(timing.time, "process_time", lambda: 0.0)
    n = []
    assert timing.median_time(lambda: n.append(1), 5) == 1.0 and len(n) == 5
    ta, tb, ratio = timing.paired_median_times(lambda: n.append(2), lambda: n.append(3), 4)
    assert (ta, tb, ratio) == (1.0, 1.0, 1.0) and n[5:7] == [2, 3] and len(n) == 5 + 2 + 8


@pytest.mark.parametrize("module", ["app.bench.features", "app.bench.hypotheses", "app.bench.scoring",
                                    "app.viewers.timing"])
def test_the_benchmarks_have_no_stopwatch_of_their_own(module):
    import importlib
    import inspect

    src = inspect.getsource(importlib.import_module(module))
    assert "def _median" not in src and "process_time" not in src
