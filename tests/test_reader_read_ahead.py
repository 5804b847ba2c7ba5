"""The read-ahead thread keeps order, re-raises errors in place, and stops when the reader does."""

from __future__ import annotations

import threading

import pytest

from sgpr_logs.reader.read_ahead import read_ahead


def test_order_and_completion():
    assert list(read_ahead(lambda: iter(range(100)), depth=3)) == list(range(100))


def test_error_after_items_is_raised_after_them():
    def produce():
        yield 1
        yield 2
        raise ValueError("damaged")

    got = []
    with pytest.raises(ValueError, match="damaged"):
        for x in read_ahead(produce):
            got.append(x)
    assert got == [1, 2]


def test_early_stop_ends_the_worker_and_runs_its_cleanup():
    closed = threading.Event()

    def produce():
        try:
            yield from range(10_000)
        finally:
            closed.set()

    it = read_ahead(produce, depth=2)
    assert next(it) == 0
    it.close()
    assert closed.wait(2.0)
    assert not any(t.name == "sgpr-read-ahead" and t.is_alive() for t in threading.enumerate())
