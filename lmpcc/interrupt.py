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
command line turns it into exit 130 / 143 with one line instead of a traceback. A Python-level handler runs
only when the interpreter gets control back, and a native call can block for good (a library opening a FIFO
retries the interrupted call): inside :func:`raise_on_signals` a watchdog thread sees every SIGINT / SIGTERM
as it arrives (``signal.set_wakeup_fd``) and, when no handler has run :data:`GRACE` seconds later, ends the
process with the signal's exit code, so a SIGTERM is never swallowed.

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

GRACE = 10.0
"""Seconds a signal may wait for its handler (the interpreter blocked in a native call) before the watchdog of
:func:`raise_on_signals` ends the process without cleanup."""

_lock = threading.Lock()
_state: dict[str, Any] = {"signum": None, "since": 0.0, "depth": 0, "previous": {}, "handled": {}}


def _handled(signum: int) -> None:
    _state["handled"][int(signum)] = time.monotonic()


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
    _handled(signum)
    raise Interrupted(signum)


def _interrupt(signum: int, frame: Any) -> None:
    _handled(signum)
    raise KeyboardInterrupt


def _watch(sock: Any, grace: float) -> None:
    """The watchdog of :func:`raise_on_signals`: a byte per signal arrives on ``sock`` at once; when the
    handler of a SIGINT / SIGTERM has not run ``grace`` seconds later, the process ends."""
    import os
    import sys

    watched = {int(signal.SIGINT), int(signal.SIGTERM)}
    while True:
        try:
            data = sock.recv(64)
        except OSError:
            return
        if not data:
            return
        seen = time.monotonic()
        for signum in {b for b in data if b in watched}:
            while time.monotonic() - seen < grace:
                # handled shortly before we woke up, or since: the interpreter has control
                if _state["handled"].get(signum, -1.0) >= seen - 1.0:
                    break
                time.sleep(0.05)
            else:
                with contextlib.suppress(OSError):
                    sys.stderr.flush()
                    os.write(2, f"lmpcc: {signal_name(signum)} not handled within {grace:g} s (blocked in a native "
                                "call): exiting without cleanup\n".encode())
                os._exit(exit_code(signum))


@contextlib.contextmanager
def raise_on_signals(signals: tuple[int, ...] = (signal.SIGTERM,), grace: float = GRACE) -> Iterator[None]:
    """Within the block, ``signals`` (default SIGTERM) raise :class:`Interrupted` and SIGINT raises
    ``KeyboardInterrupt``; a watchdog ends the process when a handler has not run ``grace`` seconds after its
    signal (module docstring). A :func:`stop_on_signals` block inside replaces the handlers with its recording
    one for its duration (the watchdog stays). No-op outside the main thread."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    import socket

    previous = {s: signal.signal(s, _raise) for s in signals}
    if signal.SIGINT not in previous and signal.getsignal(signal.SIGINT) is signal.default_int_handler:
        previous[signal.SIGINT] = signal.signal(signal.SIGINT, _interrupt)
    reader, writer = socket.socketpair()
    writer.setblocking(False)
    try:
        old_fd = signal.set_wakeup_fd(writer.fileno(), warn_on_full_buffer=False)
    except ValueError:  # pragma: no cover -- not the main thread after all
        old_fd = None
    if old_fd is not None:
        threading.Thread(target=_watch, args=(reader, grace), name="lmpcc-signal-watchdog", daemon=True).start()
    try:
        yield
    finally:
        if old_fd is not None:
            signal.set_wakeup_fd(old_fd)
        for s, prev in previous.items():
            signal.signal(s, prev if prev is not None else signal.SIG_DFL)
        writer.close()
        reader.close()


def _handler(signum: int, frame: Any) -> None:
    _handled(signum)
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
