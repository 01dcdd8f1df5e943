"""Ctrl-C, SIGTERM and SIGHUP: one way to stop, and it is never lost.

A signal handler raises `Interrupted` (a `KeyboardInterrupt`) at whatever bytecode the main
thread runs next. When that happens inside a `__del__`, a generator's finaliser or a weakref
callback, Python hands it to `sys.unraisablehook` (which prints "Exception ignored in ..."
with a traceback) and carries on, so an import could print a traceback and still finish with
exit 0. The signal is therefore also recorded: `check()`, which the store writer calls on every
append and before it commits, raises it again, so a swallowed interrupt still stops the work
before anything is committed, and the command exits 128 + the signal's number; and for the
duration the unraisable hook drops our own swallowed `Interrupted` silently (any other
unraisable exception is reported as before). `deferred()` holds signals back across a
few lines that must not be cut in half (the rename that puts a store in place).
`run_command` is the shell of every command (`s2` and the DVC stage scripts alike).
"""

from __future__ import annotations

import contextlib
import logging
import signal
import sys
import threading
import traceback
from collections.abc import Callable, Iterator
from types import FrameType

from pipeline.errors import S2Error, os_error_message

SIGNALS = tuple(s for s in (signal.SIGINT, signal.SIGTERM, getattr(signal, "SIGHUP", None)) if s)


class Interrupted(KeyboardInterrupt):
    """The process was asked to stop by `signum` (SIGINT for Ctrl-C, SIGTERM, SIGHUP)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum

    @property
    def name(self) -> str:
        return signal.Signals(self.signum).name

    @property
    def exit_status(self) -> int:
        return 128 + self.signum


_state: dict[str, int | None] = {"pending": None, "defer": 0, "raised": 0}


def pending() -> int | None:
    """The signal received since `handle_signals()` began, if any."""
    return _state["pending"]


def check() -> None:
    """Raise `Interrupted` if a signal was received (even if its first raise was swallowed)."""
    signum = _state["pending"]
    if signum is not None and not _state["defer"]:
        raise Interrupted(signum)


def _handler(signum: int, frame: FrameType | None) -> None:
    first = _state["pending"] is None
    _state["pending"] = signum if first else _state["pending"]
    if _state["defer"]:
        return  # raised when the deferred section ends
    if first or not _state["raised"]:
        _state["raised"] = 1
        raise Interrupted(signum)
    # A second signal while cleaning up after the first: let the clean-up finish.


Hook = Callable[["sys.UnraisableHookArgs"], object]


def _unraisable_hook(previous: Hook) -> Hook:
    def hook(unraisable: sys.UnraisableHookArgs) -> None:
        if isinstance(unraisable.exc_value, Interrupted):
            _state["raised"] = 0  # swallowed: `check()` raises it where it can stop the work
            return
        previous(unraisable)

    return hook


@contextlib.contextmanager
def deferred() -> Iterator[None]:
    """Hold signals back for the duration; one received meanwhile is raised at the end."""
    _state["defer"] = (_state["defer"] or 0) + 1
    try:
        yield
    finally:
        _state["defer"] = (_state["defer"] or 1) - 1
        check()


@contextlib.contextmanager
def handle_signals() -> Iterator[None]:
    """Turn SIGINT, SIGTERM and SIGHUP into `Interrupted` for the duration (main thread only;
    elsewhere a no-op). The previous handlers are restored afterwards."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.getsignal(s) for s in SIGNALS}
    previous_hook = sys.unraisablehook
    _state.update(pending=None, defer=0, raised=0)
    sys.unraisablehook = _unraisable_hook(previous_hook)
    for s in SIGNALS:
        signal.signal(s, _handler)
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        sys.unraisablehook = previous_hook
        _state.update(pending=None, defer=0, raised=0)


def run_command(run: Callable[[], int], label: str, *, debug: bool) -> int:
    """Run a command: a user-caused error is one line on stderr and exit status 2; Ctrl-C,
    SIGTERM and SIGHUP stop it cleanly (its partial output removed) with status 128 + the
    signal's number, even when Python swallowed the first raise inside a finaliser."""
    # zarr reads on an asyncio loop: when a read fails, the loop's logger reports the reads
    # still pending, hundreds of lines after the one error line that says what happened.
    logging.getLogger("asyncio").setLevel(logging.CRITICAL)
    with handle_signals():
        try:
            status = run()
            check()
            return status
        except S2Error as exc:
            return _fail(label, str(exc), debug)
        except BrokenPipeError:  # `s2 inspect STORE | head`: the reader has all it wants
            _quiet_stdout()
            return 128 + signal.SIGPIPE
        except OSError as exc:  # e.g. an output folder without write permission
            return _fail(label, os_error_message(exc), debug)
        except KeyboardInterrupt as exc:
            signum = exc.signum if isinstance(exc, Interrupted) else signal.SIGINT
            name = signal.Signals(signum).name
            print(f"{label}: interrupted ({name}); no partial output is left", file=sys.stderr)
            return 128 + signum


def _quiet_stdout() -> None:
    """Point stdout at /dev/null, so flushing it at exit does not fail a second time."""
    import os

    with contextlib.suppress(OSError, ValueError):
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())


def _fail(label: str, message: str, debug: bool) -> int:
    if debug:
        traceback.print_exc()
    print(f"{label}: error: {message}", file=sys.stderr)
    return 2
