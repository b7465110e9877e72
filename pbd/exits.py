"""How a command ends: one line and an exit code. A PbdError gives its own (2 for bad input, 1
for a stage that failed); anything unexpected is an internal error (1). Ctrl-C (SIGINT) and
SIGTERM give 130 = 128 + SIGINT and 143 = 128 + SIGTERM, after the command kept what it could.

SIGTERM is turned into a KeyboardInterrupt (TerminateRequest) in the main thread while a
command runs (:func:`terminate_as_interrupt`), so that whatever keeps its work on Ctrl-C (a
teaching session, the atomic writers) keeps it on SIGTERM too. A loop that must end between
its steps takes both signals as a request instead (:func:`stop_requests`). While streaming, the
streamer's own handlers take both signals as a stop request; its Stop says which signal.
"""

from __future__ import annotations

import signal
import threading
from contextlib import contextmanager

from pbd.errors import PbdError


class Interrupted(PbdError):
    """The user interrupted a command (Ctrl-C) after it kept what it could: exit code 130
    (128 + SIGINT), as for an interrupt anywhere else; Terminated for SIGTERM."""

    exit_code = 130
    word = "interrupted (Ctrl-C)"


class Terminated(Interrupted):
    """A command ended by SIGTERM after it kept what it could: exit code 143 (128 + SIGTERM)."""

    exit_code = 143
    word = "terminated (SIGTERM)"


class MotionStopped(PbdError):
    """A motion that a stop request (Ctrl-C, SIGTERM) ended in a controlled stop, the files
    written so far kept: what was done, and the streamer's Stop (its .signal says which
    signal); run: the execution (drivers.execute.Execution) if there is one."""

    exit_code = 130

    def __init__(self, what: str, stop, run=None):
        super().__init__(what)
        self.what, self.stop, self.run = what, stop, run


class TerminateRequest(KeyboardInterrupt):
    """What the SIGTERM handler of :func:`terminate_as_interrupt` raises: a KeyboardInterrupt."""


_received: set[int] = set()  # the signals received while the current command runs


def _on_sigterm(signum, frame):
    _received.add(signum)
    raise TerminateRequest


def kind_of(exc: KeyboardInterrupt | None = None) -> type[Interrupted]:
    """Terminated if SIGTERM ended the command (exc a TerminateRequest, or SIGTERM received),
    else Interrupted."""
    return Terminated if isinstance(exc, TerminateRequest) or signal.SIGTERM in _received else Interrupted


def interrupted(what: str, stop=None) -> Interrupted:
    """The error for a command a signal ended after `what` (what it did, what it kept); stop: the
    streamer's Stop when the signal ended a motion (its handlers took the signal)."""
    kind = Terminated if stop is not None and stop.signal == signal.SIGTERM else kind_of()
    return kind(f"{kind.word}: {what}")


@contextmanager
def terminate_as_interrupt():
    """While the block runs: SIGTERM raises TerminateRequest in the main thread (elsewhere,
    nothing changes); the signals received are forgotten at its start."""
    _received.clear()
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


@contextmanager
def signals_to(handler):
    """While the block runs (main thread only): SIGINT and SIGTERM call ``handler(signum)``
    instead of what they called before, which is put back when the block ends, however it ends.
    Outside the main thread (where Python takes no signal) nothing changes."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {s: signal.signal(s, lambda signum, _frame: handler(signum)) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, previous in old.items():
            signal.signal(s, previous)


@contextmanager
def stop_requests():
    """While the block runs (main thread only, :func:`signals_to`): SIGINT and SIGTERM set the
    yielded threading.Event instead of raising, so that a loop that checks it between steps
    ends at a step's end, never inside a lock's acquire or release; kind_of() still says which
    signal came. Outside the main thread the event is never set (a signal then raises as
    before)."""
    requested = threading.Event()

    def _on_signal(signum):
        _received.add(signum)
        requested.set()

    with signals_to(_on_signal):
        yield requested


def one_line(exc: BaseException) -> tuple[str, int]:
    """An error's line and exit code: an interrupt's; a motion stopped by request
    (pbd.pipeline.StoppedByRequest) as an interrupt; a PbdError's own; anything else an
    internal error (exit code 1)."""
    if isinstance(exc, KeyboardInterrupt):
        return kind_of(exc).word, kind_of(exc).exit_code
    if isinstance(exc, MotionStopped):
        exc = interrupted(exc.what, exc.stop)
    if isinstance(exc, PbdError):
        return str(exc), exc.exit_code
    return f"internal error: {type(exc).__name__}: {exc} (run with --debug for details)", 1
