"""The bounded-queue reader every live source runs, and the virtual clock's scheduler hook."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import pytest

from drivers.clock import Clock, ManualClock
from drivers.errors import DeviceTimeout, EndOfStream, LinkLost
from drivers.reader import BoundedReader


def _counting(n: int, *, then: Exception | None = None):
    def produce(put: Callable[[int], None], stopping: Callable[[], bool]) -> None:
        for k in range(n):
            put(k)
        if then is not None:
            raise then
    return produce


def test_items_come_in_order_then_the_end() -> None:
    r = BoundedReader(_counting(5), url="test://a", max_items=8).start()
    assert [r.get(timeout_s=2) for _ in range(5)] == [0, 1, 2, 3, 4]
    with pytest.raises(EndOfStream, match="test://a"):
        r.get(timeout_s=2)
    assert r.counters() == {"items": 5, "dropped": 0}


def test_a_full_queue_drops_the_oldest_and_counts_it() -> None:
    r = BoundedReader(_counting(10), url="test://b", max_items=3).start()
    while not r.done:
        time.sleep(0.01)
    assert [r.get(timeout_s=1) for _ in range(3)] == [7, 8, 9]
    assert r.counters() == {"items": 10, "dropped": 7}


@pytest.mark.parametrize(
    ("raised", "expect", "text"),
    [
        (ValueError("bad table"), ValueError, "bad table"),
        (OSError(104, "Connection reset by peer"), LinkLost, "test://c: Connection reset"),
        (KeyError("x"), LinkLost, "test://c: reader stopped"),
    ],
)
def test_what_ends_the_stream_is_raised_after_the_items_before_it(raised, expect, text) -> None:
    r = BoundedReader(_counting(2, then=raised), url="test://c").start()
    assert [r.get(timeout_s=2), r.get(timeout_s=2)] == [0, 1]
    with pytest.raises(expect, match=text):
        r.get(timeout_s=2)


def test_a_silent_producer_times_out_and_stop_ends_it_promptly() -> None:
    def silent(put: Callable[[int], None], stopping: Callable[[], bool]) -> None:
        while not stopping():
            time.sleep(0.01)

    r = BoundedReader(silent, url="test://d", timeout_message=lambda s: f"nothing in {s} s")
    r.start()
    t0 = time.monotonic()
    with pytest.raises(DeviceTimeout, match=r"test://d: nothing in 0\.3 s"):
        r.get(timeout_s=0.3)
    assert 0.3 <= time.monotonic() - t0 < 1.0
    t0 = time.monotonic()
    r.stop()
    assert time.monotonic() - t0 < 1.0
    with pytest.raises(EndOfStream):
        r.get(timeout_s=1)


def test_bad_queue_size_is_refused_naming_it() -> None:
    with pytest.raises(ValueError, match="max_items=0"):
        BoundedReader(_counting(1), url="x", max_items=0)


def test_manual_clock_moves_only_when_told_and_runs_its_hooks_at_each_step() -> None:
    clock = ManualClock(time_ns=1_700_000_000_000_000_000, monotonic_ns=5)
    assert isinstance(clock, Clock)
    seen: list[int] = []
    clock.on_advance(seen.append)
    assert (clock.time_ns(), clock.monotonic_ns()) == (1_700_000_000_000_000_000, 5)
    clock.sleep(0.25)
    clock.sleep(0)  # no time, no hook
    clock.advance_ns(10)
    assert seen == [5 + 250_000_000, 5 + 250_000_010]
    assert clock.time_ns() - 1_700_000_000_000_000_000 == 250_000_010
    with pytest.raises(ValueError, match="negative"):
        clock.advance_ns(-1)
    clock.on_advance(lambda _t: clock.sleep(1.0))
    with pytest.raises(RuntimeError, match="hook"):
        clock.sleep(0.1)


def test_manual_clock_is_safe_to_read_from_another_thread() -> None:
    clock = ManualClock(time_ns=0)
    stop = threading.Event()
    reads: list[int] = []

    def reader() -> None:
        while not stop.is_set():
            reads.append(clock.monotonic_ns())

    t = threading.Thread(target=reader)
    t.start()
    for _ in range(1000):
        clock.advance_ns(1)
    stop.set()
    t.join()
    assert reads == sorted(reads) and clock.monotonic_ns() == 1000
