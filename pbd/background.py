"""Work done on the machine's other core while this process goes on: a function called in a
forked child process, its result read back when it is needed.

Method: ``os.fork`` through :mod:`multiprocessing`'s "fork" context, so the child starts
with this process's memory (imported modules, demonstrations, geometry: nothing is pickled
on the way in) and only the result is pickled back through a pipe. The child runs the same
code on the same inputs, so the result is the one the function gives in this process, bit
for bit; a function whose result depends on nothing but its arguments (a seeded random
stream included) gives the same figures whether it ran beside the rest or after it.

Where ``fork`` is not available (Windows; macOS does not offer it by default), in a daemonic
process (which may have no children), where no process can be started, or if the child
fails or dies, :meth:`Background.result` calls the function in this process instead: the
same result, only later. A child that failed on bad input (a file the reader refuses) thus
gives the caller the same error, raised here, as the function would have without a child.

What the child logs is kept, not written: its records go back with the result and are
handed to this process's loggers when the result is read, so a message appears once, at
the point of the caller's work where the result is taken, whichever process computed it
(a failed child's records are dropped with it; the call made here logs its own). Times are
wall-clock seconds.
"""

from __future__ import annotations

import logging
import multiprocessing
import pickle
import signal
from collections.abc import Callable
from typing import Any

from pbd.errors import PbdError

log = logging.getLogger(__name__)


class _Kept(logging.Handler):
    """The records logged in a child, their messages formatted (arguments need not pickle)."""

    def __init__(self) -> None:
        super().__init__()
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        if record.exc_info and not record.exc_text:
            record.exc_text = logging.Formatter().formatException(record.exc_info)
        record.msg, record.args, record.exc_info = record.getMessage(), None, None
        self.records.append(record)


def _child(fn: Callable[..., Any], args: tuple, conn) -> None:
    """In the forked child: ignore Ctrl-C and SIGTERM (the parent reports them and ends the
    child), keep what is logged (:class:`_Kept`, in place of the root logger's handlers), call
    fn and send ("ok", result, records) or ("error", text, []) to the parent."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    kept = _Kept()
    logging.getLogger().handlers[:] = [kept]
    try:
        conn.send(("ok", fn(*args), kept.records))
    except (PbdError, ArithmeticError, LookupError, ValueError, TypeError, RuntimeError, OSError,
            pickle.PicklingError) as exc:
        conn.send(("error", f"{type(exc).__name__}: {exc}", []))
    finally:
        conn.close()


class Background:
    """fn(*args) started in a forked child process (see the module's notes); :meth:`result`
    waits for it. Use as a context manager, so that the child is ended if the parent stops
    before it asked for the result."""

    def __init__(self, fn: Callable[..., Any], *args: Any, parallel: bool = True):
        self.fn, self.args = fn, args
        self._proc = self._conn = None
        # a daemonic process (a multiprocessing.Pool worker) may not have children
        if parallel and "fork" in multiprocessing.get_all_start_methods() \
                and not multiprocessing.current_process().daemon:
            ctx = multiprocessing.get_context("fork")
            self._conn, child_conn = ctx.Pipe(duplex=False)
            proc = ctx.Process(target=_child, args=(fn, args, child_conn), daemon=True)
            try:
                proc.start()
                self._proc = proc
            except OSError as exc:  # no process to be had (a limit): the work is done here, later
                log.debug("no background process for %s (%s)", fn.__name__, exc)
                self._conn.close()
            child_conn.close()

    def result(self) -> Any:
        """The function's result: the child's (its log records handed to this process's
        loggers now), or (no child, or it failed) computed here, where bad input raises its
        error as it would have without a child."""
        failed = None
        if self._proc is not None:
            try:
                status, value, records = self._conn.recv()
            except EOFError:  # the child died before it sent anything
                status, value, records = "error", f"child process ended with exit code {self._proc.exitcode}", []
            finally:
                self.close()
            if status == "ok":
                for record in records:
                    logging.getLogger(record.name).handle(record)
                return value
            failed = value
        out = self.fn(*self.args)  # the same result, only later
        if failed is not None:  # a child that fails where this process does not is a fault to see
            log.warning("background %s failed (%s): computed in this process", self.fn.__name__, failed)
        return out

    def close(self) -> None:
        """End the child (if still running) and release the pipe."""
        if self._proc is not None:
            if self._proc.is_alive():
                self._proc.terminate()
            self._proc.join()
            self._conn.close()
            self._proc = None

    def __enter__(self) -> Background:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class Claims:
    """Indices 0, 1, 2, ... handed out once each, to this process and the children it forks
    after making it (a counter in shared memory, taken under its lock): work split
    dynamically, each process taking the next item when it is free, so that neither waits
    for the other however the items' costs or the machine's load turn out. ``shared`` False
    (or no ``fork``): a counter of this process alone."""

    def __init__(self, shared: bool = True):
        self._value = None
        if shared and "fork" in multiprocessing.get_all_start_methods():
            self._value = multiprocessing.get_context("fork").Value("q", 0)
        self._local = 0

    def take(self) -> int:
        """The next index not yet taken by any process."""
        if self._value is None:
            self._local += 1
            return self._local - 1
        with self._value.get_lock():
            self._value.value += 1
            return self._value.value - 1

