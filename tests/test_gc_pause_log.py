"""The services' garbage-collection pause log (shared.service.GcPauseLog)."""

from __future__ import annotations

import gc
import logging

import pytest

from shared.service import GcPauseLog


def _garbage(n: int) -> None:
    for _ in range(n):
        a: list[object] = []
        a.append(a)  # a cycle: only the collector frees it


def test_a_long_collection_is_logged_with_its_generation(caplog: pytest.LogCaptureFixture) -> None:
    log = logging.getLogger("test.gc")
    _garbage(1000)
    watch = GcPauseLog(log, threshold=0.0)  # every collection counts as long
    with caplog.at_level(logging.WARNING, logger="test.gc"):
        watch.install()
        try:
            gc.collect(2)
        finally:
            watch.remove()
    assert watch.count >= 1
    assert watch.longest > 0.0
    # the first one is logged (then at most one line per second)
    assert any("generation 2" in r.getMessage() for r in caplog.records), caplog.records
    assert watch not in gc.callbacks


def test_short_collections_are_timed_but_not_logged(caplog: pytest.LogCaptureFixture) -> None:
    log = logging.getLogger("test.gc.quiet")
    watch = GcPauseLog(log, threshold=10.0)
    watch.install()
    try:
        with caplog.at_level(logging.WARNING, logger="test.gc.quiet"):
            gc.collect(0)
    finally:
        watch.remove()
    assert watch.count == 0
    assert 0.0 < watch.longest < 10.0
    assert not caplog.records


def test_collections_while_starting_up_are_not_warned_about(
    caplog: pytest.LogCaptureFixture,
) -> None:
    log = logging.getLogger("test.gc.startup")
    _garbage(1000)
    watch = GcPauseLog(log, threshold=0.0, serving=False)
    watch.install()
    try:
        with caplog.at_level(logging.DEBUG, logger="test.gc.startup"):
            gc.collect(2)
            assert watch.count == 0 and watch.longest == 0.0
            assert all(r.levelno == logging.DEBUG for r in caplog.records)
            assert any("starting up" in r.getMessage() for r in caplog.records)
            watch.serving = True  # ready: from now on a long one is a warning
            _garbage(1000)
            gc.collect(2)
    finally:
        watch.remove()
    assert watch.count >= 1
    assert any(r.levelno == logging.WARNING for r in caplog.records)
