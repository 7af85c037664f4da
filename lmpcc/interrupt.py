"""Graceful stops on SIGINT / SIGTERM: a flag the long loops check, instead of an exception.

A ``KeyboardInterrupt`` raised inside a native solver is lost: CasADi's IPOPT interface turns it into
``NonIpopt_Exception_Thrown`` (one failed solve, a fallback command, and the run goes on), sqpmethod into
a ``RuntimeError``. Inside :func:`stop_on_signals` the first SIGINT or SIGTERM only *records* the
signal; the solver in flight finishes its call undisturbed, and the loops that call it (the closed loop
once per controller step, the sweep runner between runs) ask :func:`requested` and stop cleanly, keeping
what they have. The same signal again within :data:`FORCE_AFTER` seconds is ignored (a user pressing
Ctrl-C three times must not lose the log being written); after that it raises (``KeyboardInterrupt`` /
``SystemExit``) for a user whose program did not stop.

Usage::

    with stop_on_signals():
        for k in range(n):
            if requested():
                break
            ...
    code = exit_code()   # 130 after SIGINT, 143 after SIGTERM, 0 without a signal

Commands without such loops (``train``, ``evaluate-models``, ...) stop by an exception instead:
:func:`raise_on_signals` makes SIGTERM raise :class:`Interrupted` (a ``KeyboardInterrupt``, as SIGINT raises
by default), so the ``finally`` blocks of the atomic writers run and remove what was half written, and the
command line turns it into exit 130 / 143 with one line instead of a traceback.

The context nests (inner ones share the outer handlers and flag) and is a no-op outside the main thread
(signal handlers can only be installed there; such callers see :func:`requested` stay ``None`` unless
:func:`request` is called). Entering the outermost context clears the flag; leaving it keeps the flag,
so the caller can still ask which signal stopped the work.
"""

from __future__ import annotations

import contextlib
import signal
import threading
import time
from collections.abc import Iterator
from typing import Any

__all__ = ["EXIT_CODES", "FORCE_AFTER", "Interrupted", "clear", "exit_code", "raise_on_signals", "request",
           "requested", "signal_name", "stop_on_signals"]

EXIT_CODES: dict[int, int] = {int(signal.SIGINT): 130, int(signal.SIGTERM): 143}
"""Shell convention: 128 + the signal number."""

FORCE_AFTER = 3.0
"""Seconds after the first signal from which a repeated one stops the program at once."""

_lock = threading.Lock()
_state: dict[str, Any] = {"signum": None, "since": 0.0, "depth": 0, "previous": {}}


def requested() -> int | None:
    """The signal number that asked for a stop, or ``None``."""
    return _state["signum"]


def request(signum: int = int(signal.SIGINT)) -> None:
    """Ask for a stop as if ``signum`` had arrived (tests, other threads, a supervising process)."""
    _state["signum"] = int(signum)
    _state["since"] = time.monotonic()


def clear() -> None:
    """Forget a recorded stop request."""
    _state["signum"] = None


def signal_name(signum: int | None) -> str:
    """``"SIGINT"`` for 2, ``"SIGTERM"`` for 15 (``""`` for None)."""
    if signum is None:
        return ""
    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"


def exit_code(signum: int | None = None) -> int:
    """Process exit code for a stop by ``signum`` (default: the recorded one): 130, 143, 0 for none."""
    s = requested() if signum is None else signum
    return 0 if s is None else EXIT_CODES.get(int(s), 128 + int(s))


class Interrupted(KeyboardInterrupt):
    """SIGTERM (or another signal) as an exception: ``signum`` says which (:func:`raise_on_signals`)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal_name(signum))
        self.signum = int(signum)


def _raise(signum: int, frame: Any) -> None:
    raise Interrupted(signum)


@contextlib.contextmanager
def raise_on_signals(signals: tuple[int, ...] = (signal.SIGTERM,)) -> Iterator[None]:
    """Within the block, ``signals`` (default SIGTERM; SIGINT raises ``KeyboardInterrupt`` by itself) raise
    :class:`Interrupted`. A :func:`stop_on_signals` block inside replaces this with its recording handler for
    its duration. No-op outside the main thread."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.signal(s, _raise) for s in signals}
    try:
        yield
    finally:
        for s, prev in previous.items():
            signal.signal(s, prev if prev is not None else signal.SIG_DFL)


def _handler(signum: int, frame: Any) -> None:
    if _state["signum"] is not None:
        if _state["signum"] == signum and time.monotonic() - _state["since"] > FORCE_AFTER:
            # the program did not stop in time and the user insists: stop now
            if signum == signal.SIGINT:
                raise KeyboardInterrupt
            raise SystemExit(exit_code(signum))
        return
    request(signum)


@contextlib.contextmanager
def stop_on_signals(signals: tuple[int, ...] = (signal.SIGINT, signal.SIGTERM)) -> Iterator[None]:
    """Record SIGINT / SIGTERM in a flag instead of raising, for the duration of the block."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    with _lock:
        outer = _state["depth"] == 0
        if outer:
            _state["signum"] = None
            _state["previous"] = {s: signal.signal(s, _handler) for s in signals}
        _state["depth"] += 1
    try:
        yield
    finally:
        with _lock:
            _state["depth"] -= 1
            if _state["depth"] == 0:
                for s, prev in _state["previous"].items():
                    signal.signal(s, prev if prev is not None else signal.SIG_DFL)
                _state["previous"] = {}
