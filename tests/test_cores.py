"""Cores as tokens (`app.core.cores`): results in the items' order whatever order they ran in,
errors raised in the caller, and every token given back."""

import threading
import time

import pytest

from app.core import cores


def _all_tokens_back():
    got = cores.take_spare(cores.CORES)
    cores.give_back(got)
    return got == cores.CORES - 1


@pytest.mark.parametrize("threads", [1, 2, 4])
def test_spread_returns_the_items_order_whatever_order_they_ran_in(threads):
    ran = []

    def work(x):
        ran.append(x)
        time.sleep(0.002 * (x % 3))
        return x * x

    items = list(range(9))
    order = sorted(items, key=lambda i: -((i * 7) % 5))  # costly first, as estimate_scene orders them
    assert cores.spread(items, work, threads, order) == [x * x for x in items]
    assert sorted(ran) == items
    if threads == 1:
        assert ran == order
    assert _all_tokens_back()


def test_an_error_in_one_item_is_raised_in_the_caller_and_stops_new_items():
    started = []

    def work(x):
        started.append(x)
        if x == 1:
            raise ValueError("item 1")
        time.sleep(0.01)
        return x

    with pytest.raises(ValueError, match="item 1"):
        cores.spread(list(range(20)), work, 2)
    assert len(started) < 20
    assert _all_tokens_back()


def test_map_spare_uses_an_idle_core_and_none_that_is_busy():
    seen = set()

    def work(x):
        seen.add(threading.get_ident())
        time.sleep(0.02)
        return x

    assert cores.map_spare(work, range(4)) == [0, 1, 2, 3]
    assert len(seen) == min(2, cores.CORES)  # this thread's core and the idle one
    busy = cores.take_spare(cores.CORES)  # every other core taken (by other objects' threads)
    try:
        seen.clear()
        assert cores.map_spare(work, range(4)) == [0, 1, 2, 3]
        assert seen == {threading.get_ident()}
    finally:
        cores.give_back(busy)
    assert _all_tokens_back()
