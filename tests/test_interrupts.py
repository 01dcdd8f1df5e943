"""A signal that lands inside a finaliser is swallowed by Python; the command still stops,
with its one line and no traceback (the moment the signal tests hit only by chance)."""

from __future__ import annotations

import signal
import sys

import pytest

from pipeline import interrupts


class _SignalsWhenCollected:
    def __del__(self) -> None:
        signal.raise_signal(signal.SIGTERM)  # the handler raises inside __del__: swallowed


def test_an_interrupt_swallowed_by_a_finaliser_is_raised_again_without_a_traceback(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    reported: list[BaseException | None] = []  # what would print "Exception ignored in ..."
    monkeypatch.setattr(sys, "unraisablehook", lambda u: reported.append(u.exc_value))
    steps: list[str] = []

    def run() -> int:
        _SignalsWhenCollected()  # collected at once: its __del__ runs here
        steps.append("carried on")  # Python carries on after the swallowed raise
        interrupts.check()  # what the store writer calls on every append
        steps.append("never")
        return 0

    status = interrupts.run_command(run, "s2", debug=False)
    err = capsys.readouterr().err
    assert status == 128 + signal.SIGTERM and steps == ["carried on"] and reported == []
    assert err.strip() == "s2: interrupted (SIGTERM); no partial output is left"
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL


def test_other_unraisable_exceptions_are_still_reported(monkeypatch: pytest.MonkeyPatch) -> None:
    seen: list[BaseException | None] = []
    monkeypatch.setattr(sys, "unraisablehook", lambda u: seen.append(u.exc_value))

    class Broken:
        def __del__(self) -> None:
            raise ValueError("a real bug in a finaliser")

    def run() -> int:
        Broken()
        return 0

    assert interrupts.run_command(run, "s2", debug=False) == 0
    assert [type(e) for e in seen] == [ValueError]
