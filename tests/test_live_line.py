"""The operator's live status line (shared.operator_cli.LiveLine): in place on a terminal,
cut to its width; whole lines, at most one a period per state, elsewhere."""

from __future__ import annotations

import io
import os

import pytest

from shared.operator_cli import LiveLine


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


@pytest.fixture
def terminal(monkeypatch: pytest.MonkeyPatch) -> _Terminal:
    """A terminal 41 columns wide."""
    monkeypatch.setattr("shutil.get_terminal_size", lambda *a, **k: os.terminal_size((41, 24)))
    return _Terminal()


def test_on_a_terminal_the_line_is_rewritten_within_its_width(terminal: _Terminal) -> None:
    out = terminal
    line = LiveLine(out)
    line.show("following " + "x" * 100)
    line.show("done")
    line.end()
    parts = out.getvalue().split("\r")
    assert parts[0] == ""
    assert parts[1] == ("following " + "x" * 100)[:40]  # never wraps: width - 1
    assert parts[2] == "done".ljust(40) + "\n"  # not cut: nothing more


def test_on_a_terminal_a_cut_last_line_is_written_in_full_at_the_end(terminal: _Terminal) -> None:
    out = terminal
    line = LiveLine(out)
    stopped = "stopped   target 3/40 " + "y" * 40 + " | pose_stale: no pose for 60 ms"
    line.show(stopped)
    line.end()
    assert out.getvalue().endswith("\r" + stopped + "\n")  # the reason is seen


def test_elsewhere_whole_lines_at_most_one_a_period_and_on_each_new_state() -> None:
    out = io.StringIO()
    line = LiveLine(out, period=3600.0)
    for text in ("preparing a", "preparing b", "following c", "following d", "done e"):
        line.show(text)
    line.end()
    assert out.getvalue().splitlines() == ["preparing a", "following c", "done e"]
    assert "\r" not in out.getvalue()
