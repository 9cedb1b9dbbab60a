"""Running a supervisor in a process: SIGTERM as :class:`Terminated` in the main thread, and the
``with`` blocks :func:`run_supervised` (built from the config) and :func:`supervised` (already
built) that start its tick loop and always end in the safe shutdown.

Split out of :mod:`actuation.supervisor`, which re-exports every name.
"""
from __future__ import annotations

import contextlib
import signal
import threading
import time
from typing import TYPE_CHECKING, Callable, Iterator, Sequence

import can

if TYPE_CHECKING:
    from actuation.supervisor import Supervisor

__all__ = ["Terminated", "install_signal_handlers", "run_supervised", "supervised"]


class Terminated(SystemExit):
    """Raised in the main thread by the SIGTERM handler: unwinds ``with`` blocks, exits 0."""

    def __init__(self, signum: int) -> None:
        super().__init__(0)
        self.signum = signum


def install_signal_handlers(supervisor: Supervisor | None = None,
                            signals: Sequence[int] = (signal.SIGTERM,)) -> Callable[[], None]:
    """Make SIGTERM raise :class:`Terminated` (a ``SystemExit(0)``) in the main thread, so every
    ``with supervisor:`` block unwinds and shuts the outputs down. A second signal, or one that
    arrives while ``supervisor`` is already shutting down, is ignored so it cannot cut the
    shutdown short. Returns a function that restores the previous handlers."""
    fired = threading.Event()

    def handler(signum, frame) -> None:
        if fired.is_set() or (supervisor is not None and supervisor.shutting_down):
            return
        fired.set()
        raise Terminated(signum)

    previous = {s: signal.signal(s, handler) for s in signals}

    def restore() -> None:
        for s, h in previous.items():
            signal.signal(s, h)

    return restore


@contextlib.contextmanager
def run_supervised(app_config, *, bus: can.BusABC | None = None,
                   clock: Callable[[], float] = time.monotonic, handle_sigterm: bool = True,
                   ticker: bool = True, **kwargs) -> Iterator[Supervisor]:
    """``with run_supervised(cfg) as sup: ... sup.update(risk) ...``: a supervisor from the
    config (owning the bus it opens), its tick loop in a thread, SIGTERM handled, and the safe
    shutdown on leaving the block for any reason."""
    from actuation.supervisor import Supervisor  # here: actuation.supervisor imports this module

    sup = Supervisor.from_config(app_config, bus=bus, clock=clock, **kwargs)
    with supervised(sup, handle_sigterm=handle_sigterm, ticker=ticker):
        yield sup


@contextlib.contextmanager
def supervised(sup: Supervisor, *, handle_sigterm: bool = True,
               ticker: bool = True) -> Iterator[Supervisor]:
    """``with supervised(sup): ...``: an already built supervisor (PWM only, say) run the way
    :func:`run_supervised` runs one: SIGTERM handled (in the main thread), its tick loop in a
    thread, the safe shutdown on leaving the block for any reason."""
    in_main = threading.current_thread() is threading.main_thread()
    restore = install_signal_handlers(sup) if handle_sigterm and in_main else (lambda: None)
    try:
        with sup:
            if ticker:
                sup.start_ticker()
            yield sup
    finally:
        restore()
