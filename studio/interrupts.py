"""One interrupt policy: a stop request is never taken for a failure, and never outlives cleanup.

The policy
----------
- **SIGINT** (Ctrl-C) is Python's :class:`KeyboardInterrupt`; **SIGTERM** and **SIGHUP** raise
  :class:`Interrupted` (a :class:`KeyboardInterrupt` too) inside :func:`signals_as_exceptions`,
  which the command line holds around every command.  Both travel up as exceptions, so every
  ``finally`` and context manager on the way removes its temporary file or staged directory, and
  the previous output is left as it was.
- No fallback swallows them.  A broad ``except`` around a compile or a solve catches
  :class:`Exception` (never :class:`BaseException`), and a child process killed by a signal
  (:func:`raise_if_signalled`: a negative return code, or a shell's ``128 + signal``) is a stop
  request, not a failed compile: the C compiler gets the terminal's Ctrl-C along with the studio.
- Signals are seen within about a second: long CasADi evaluations run in segments
  (:func:`studio.numerics.horizon.run_segmented`), because CasADi does not return to Python, and
  so cannot raise, before a call has finished.
- The exit code is ``128 + signal``: 130 for SIGINT, 143 for SIGTERM, 129 for SIGHUP
  (:func:`exit_code`).
- Moving a finished output into place is not cut in half (:func:`signals_deferred`): a signal
  that arrives meanwhile is acted on right after, and the command line then says that the
  output was written.
"""

from __future__ import annotations

import functools
import signal
import threading
from contextlib import contextmanager

__all__ = ["Interrupted", "STOP_SIGNALS", "exit_code", "signal_of_returncode",
           "raise_if_signalled", "signals_as_exceptions", "signals_deferred", "deferring_signals",
           "stops_noted", "raise_if_stop_pending"]

#: signals that ask the studio to stop (SIGHUP where the platform has it)
STOP_SIGNALS = tuple(s for s in (signal.SIGINT, signal.SIGTERM, getattr(signal, "SIGHUP", None))
                     if s is not None)


class Interrupted(KeyboardInterrupt):
    """A stop signal other than SIGINT (SIGTERM, SIGHUP) received while a command ran.

    A :class:`KeyboardInterrupt`, so that code which cleans up after Ctrl-C cleans up after it
    too, and no ``except Exception`` catches it.

    Parameters
    ----------
    signum : int
        The signal number.
    """

    def __init__(self, signum: int):
        self.signum = int(signum)
        super().__init__(f"received {signal.Signals(self.signum).name}")


def exit_code(exc: BaseException) -> int:
    """The process exit code for a stop: ``128 + signal`` (130 for Ctrl-C, 143 for SIGTERM)."""
    return 128 + getattr(exc, "signum", signal.SIGINT)


def signal_of_returncode(returncode: int, only=None) -> int | None:
    """The stop signal that ended a child process, or None if it ended on its own.

    Parameters
    ----------
    returncode : int
        :attr:`subprocess.Popen.returncode`: ``-N`` for a child killed by signal ``N``; a shell
        or a compiler driver that caught the signal exits with ``128 + N`` instead.
    only : collection of int, optional
        Signals that count (default: any signal for a negative code, :data:`STOP_SIGNALS` for
        ``128 + N``).  A program whose own crash is a result (a sanitizer's abort) passes
        :data:`STOP_SIGNALS`.

    Returns
    -------
    int or None
    """
    if returncode < 0:
        sig = -returncode
    elif returncode - 128 in STOP_SIGNALS:
        sig = returncode - 128
    else:
        return None
    if only is not None and sig not in only:
        return None
    return sig


def raise_if_signalled(returncode: int, only=None) -> None:
    """Raise the stop a child process died of (see :func:`signal_of_returncode`).

    Raises
    ------
    Interrupted
        The child was stopped by SIGTERM or SIGHUP.
    KeyboardInterrupt
        By SIGINT or any other signal (a compiler does not die of a signal on bad input: one
        that did was killed from outside, which is a stop request).
    """
    sig = signal_of_returncode(returncode, only)
    if sig is None:
        return
    if sig in STOP_SIGNALS and sig != signal.SIGINT:
        raise Interrupted(sig)
    raise KeyboardInterrupt(f"child process stopped by signal {sig}")


def _in_main_thread() -> bool:
    # signal.signal() works in the main thread only; elsewhere the handlers are the main's
    return threading.current_thread() is threading.main_thread()


@contextmanager
def signals_as_exceptions():
    """SIGTERM and SIGHUP raise :class:`Interrupted` in the block (main thread only).

    Without it they would end the process at once, leaving its temporary files behind.
    """
    if not _in_main_thread():
        yield
        return

    def handler(signum, frame):
        _PENDING.append(signum)
        raise Interrupted(signum)

    _PENDING.clear()
    old = {sig: signal.signal(sig, handler) for sig in STOP_SIGNALS if sig != signal.SIGINT}
    try:
        yield
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)
        _PENDING.clear()


#: stop signals received inside :func:`signals_as_exceptions` (see :func:`raise_if_stop_pending`)
_PENDING: list[int] = []


def raise_if_stop_pending() -> None:
    """Raise the stop that a library swallowed.

    The handler's exception can be lost: raised while CasADi converts arguments it comes out as
    CasADi's own error, which a fallback (``except Exception``) may take for a failed
    computation.  The flow calls this after every stage, before its result is cached, so a
    SIGTERM is never lost and never leaves a result computed half-way in the cache.

    Raises
    ------
    Interrupted
        If a SIGTERM or SIGHUP was received inside :func:`signals_as_exceptions`.
    """
    if _PENDING:
        raise Interrupted(_PENDING[0])


def _deliver(signum: int, handler) -> None:
    """Act on ``signum`` as ``handler`` (what was installed before the deferral) would have."""
    if handler is signal.SIG_IGN:
        return
    if callable(handler):
        handler(signum, None)
    elif signum == signal.SIGINT:
        raise KeyboardInterrupt
    else:  # SIG_DFL of SIGTERM or SIGHUP: stop, but as an exception so cleanup still runs
        raise Interrupted(signum)


@contextmanager
def signals_deferred():
    """Hold stop signals until the block is over, then act on the first one received.

    For the few lines that move a finished output into place, so that a signal can neither
    leave the old and the new output half swapped nor stop the cleanup of the old one.  A
    Python-level handler (not a signal mask) because a process-directed signal may be delivered
    to any thread that does not block it: Python handlers always run in the main thread.
    """
    if not _in_main_thread():
        yield
        return
    pending: list[int] = []

    def note(signum, frame):
        pending.append(signum)

    old = {sig: signal.signal(sig, note) for sig in STOP_SIGNALS}
    try:
        yield
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)
        if pending:
            _deliver(pending[0], old[pending[0]])


def deferring_signals(fn):
    """Decorator: run ``fn`` inside :func:`signals_deferred`."""
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with signals_deferred():
            return fn(*args, **kwargs)
    return wrapper


def _stop(signum: int) -> KeyboardInterrupt:
    return KeyboardInterrupt() if signum == signal.SIGINT else Interrupted(signum)


@contextmanager
def stops_noted():
    """Note the stop signals received in the block, acted on as before; an ordinary exception
    that leaves the block after one is replaced by the stop.

    For calls into CasADi: a :class:`KeyboardInterrupt` raised while it converts numpy
    arguments is swallowed by its bindings and comes out as ``NotImplementedError: Wrong
    number or type of arguments`` (seen on Ctrl-C between two segments of a horizon).

    Yields
    ------
    list of int
        The signals received so far.
    """
    seen: list[int] = []
    if not _in_main_thread():
        yield seen
        return
    old = {sig: signal.getsignal(sig) for sig in STOP_SIGNALS}

    def noting(previous):
        def handler(signum, frame):
            seen.append(signum)
            _deliver(signum, signal.SIG_DFL if previous is None else previous)
        return handler

    for sig, h in old.items():
        signal.signal(sig, noting(h))
    try:
        yield seen
    except Exception:
        if seen:
            raise _stop(seen[0]) from None
        raise
    finally:
        for sig, h in old.items():
            signal.signal(sig, signal.SIG_DFL if h is None else h)
