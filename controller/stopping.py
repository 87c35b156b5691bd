"""How every command stops: SIGINT and SIGTERM alike, and always with the head safe.

One path for every way a command can end. `stop_on_signals()` (the `animaface` entry point
wraps every command in it) turns SIGINT and SIGTERM into a `Stopped` exception in the main
thread, so a stop unwinds through the same `finally` blocks as an error does: SIGTERM's default
(die at once, no cleanup) would leave servos holding torque mid-pose, an emulator process and
temporary files behind. `driving(bus)` is what a command that moves servos holds its bus in: on
the way out — normal end, exception, either signal — the head goes to neutral and torque is
released (`safe_shutdown`), with signals held off meanwhile (`signals_held`), then the bus is
closed. `Stopped` is a BaseException, like KeyboardInterrupt, so `except Exception` never
swallows it, and Click does not turn it into "Aborted!".
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING, TypeVar

if TYPE_CHECKING:  # every command imports this module; `infer` needs no bus
    from animaface.controller.bus.base import Bus

SIGNALS: tuple[signal.Signals, ...] = (signal.SIGINT, signal.SIGTERM)

B = TypeVar("B", bound="Bus")


class Stopped(BaseException):
    """A stop signal arrived (SIGINT: Ctrl-C; SIGTERM: a service manager, `kill`)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum

    @property
    def name(self) -> str:
        return signal.Signals(self.signum).name

    @property
    def exit_code(self) -> int:
        """What a shell expects of a process ended by this signal: 128 + its number."""
        return 128 + self.signum


def stop_behind(err: BaseException) -> Stopped | None:
    """The stop that `err` was raised while unwinding, if any: a clean-up that fails on the way out
    of a stop (a renderer's context, an encoder's pipe) must not turn the stop into a crash."""
    seen: set[int] = set()
    cause: BaseException | None = err
    while cause is not None and id(cause) not in seen:
        if isinstance(cause, Stopped):
            return cause
        seen.add(id(cause))
        cause = cause.__context__
    return None


def _raise_stopped(signum: int, _frame: object) -> None:
    raise Stopped(signum)


def _main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


@contextmanager
def stop_on_signals() -> Iterator[None]:
    """While inside, SIGINT and SIGTERM raise `Stopped` in the main thread; the previous handlers
    come back after. Elsewhere than the main thread (which alone may set handlers) it does nothing."""
    if not _main_thread():
        yield
        return
    previous = {s: signal.signal(s, _raise_stopped) for s in SIGNALS}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


@contextmanager
def signals_held() -> Iterator[None]:
    """While inside, SIGINT and SIGTERM are only noted; the first one noted is raised again after,
    to whatever handler was there. A safe shutdown runs in here, so a second Ctrl-C cannot cut it."""
    if not _main_thread():
        yield
        return
    noted: list[int] = []
    previous = {s: signal.signal(s, lambda signum, _frame: noted.append(signum)) for s in SIGNALS}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        if noted:
            signal.raise_signal(noted[0])


@contextmanager
def driving(bus: B, *, connect: bool = True) -> Iterator[B]:
    """Hold a bus that moves servos: connected on entry (unless `connect` is False: it already is);
    on exit, whatever the reason, neutral and torque off (signals held), then closed."""
    if connect:
        bus.connect()
    try:
        yield bus
    finally:
        with signals_held():
            try:
                bus.safe_shutdown()
            finally:
                bus.close()
