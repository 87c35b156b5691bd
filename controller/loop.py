"""The fixed-rate control loop: targets from a source, one sync write per cycle, state read back.

It runs on the monotonic clock: cycle k starts at t0 + k·period. A cycle that overruns makes
the next start late (a deadline miss, counted); missed slots are skipped, never made up in a
burst. SIGINT/SIGTERM set a stop flag that wakes the loop's sleep at once, and the loop then
shuts the head down safely (neutral, torque off) — well within 200 ms.
"""

from __future__ import annotations

import logging
import signal
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np

from animaface.controller.bus.base import Bus, ServoState
from animaface.controller.errors import AnimafaceError

log = logging.getLogger(__name__)

#: Gives the targets (degrees by servo name) for loop time t (seconds since start), or None to stop.
Source = Callable[[float], Mapping[str, float] | None]


@dataclass
class LoopStats:
    """Per-cycle timing, kept for the benchmark and for `animaface` to report."""

    rate_hz: float
    cycles: int = 0
    deadline_misses: int = 0
    skipped_slots: int = 0
    bus_errors: int = 0
    elapsed_s: float = 0.0
    cycle_s: list[float] = field(default_factory=list)  # work time of each cycle
    lateness_s: list[float] = field(default_factory=list)  # how late each cycle started

    def summary(self) -> dict[str, float]:
        """Achieved rate and cycle-time percentiles, in ms, as JSON-friendly numbers."""
        c = np.array(self.cycle_s) * 1e3 if self.cycle_s else np.zeros(1)
        late = np.array(self.lateness_s) * 1e3 if self.lateness_s else np.zeros(1)
        return {
            "rate_hz": self.rate_hz,
            "achieved_hz": self.cycles / self.elapsed_s if self.elapsed_s > 0 else 0.0,
            "cycles": self.cycles,
            "deadline_misses": self.deadline_misses,
            "skipped_slots": self.skipped_slots,
            "bus_errors": self.bus_errors,
            "cycle_ms_p50": float(np.percentile(c, 50)),
            "cycle_ms_p99": float(np.percentile(c, 99)),
            "cycle_ms_max": float(c.max()),
            "start_lateness_ms_p99": float(np.percentile(late, 99)),
        }


class ControlLoop:
    """Drives `bus` from `source` at `rate_hz`; reads state every `read_every` cycles."""

    def __init__(self, bus: Bus, source: Source, rate_hz: float = 100.0, read_every: int = 1,
                 on_state: Callable[[float, dict[str, ServoState]], None] | None = None) -> None:
        if not rate_hz > 0 or read_every < 1:
            raise AnimafaceError("the control rate must be positive and read_every at least 1")
        self.bus = bus
        self.source = source
        self.period = 1.0 / rate_hz
        self.read_every = read_every
        self.on_state = on_state
        self.stop_event = threading.Event()
        self.stop_signal: int | None = None
        self.stats = LoopStats(rate_hz)

    def stop(self) -> None:
        """Ask the loop to finish after the current cycle (from another thread)."""
        self.stop_event.set()

    def stop_from_signal(self, signum: int) -> None:
        """Ask the loop to finish, from a signal handler: a plain attribute store and nothing else.

        The handler runs on the main thread, possibly inside `stop_event.wait`, which holds the
        event's lock at moments; `Event.set` there would wait for that lock forever, with the
        servos' torque on. The loop sees the request within one period.
        """
        self.stop_signal = signum

    def run(self, duration_s: float | None = None, shutdown: bool = True) -> LoopStats:
        """Run until the source ends, `duration_s` passes or stop() is called; then shut down safely."""
        st = self.stats
        t0 = time.monotonic()
        k = 0
        try:
            while not self.stop_event.is_set() and self.stop_signal is None:
                start = time.monotonic()
                t = start - t0
                if duration_s is not None and t >= duration_s:
                    break
                targets = self.source(t)
                if targets is None:
                    break
                st.lateness_s.append(max(0.0, start - (t0 + k * self.period)))
                try:
                    self.bus.sync_write_goal(targets)
                    if k % self.read_every == 0:
                        state = self.bus.sync_read_state()
                        if self.on_state is not None:
                            self.on_state(t, state)
                except AnimafaceError as err:  # a lost port: reported, and the loop keeps trying
                    st.bus_errors += 1
                    log.warning("cycle %d: %s", k, err)
                end = time.monotonic()
                st.cycle_s.append(end - start)
                st.cycles += 1
                k += 1
                next_start = t0 + k * self.period
                if end > next_start:
                    st.deadline_misses += 1
                    behind = int((end - next_start) // self.period) + 1
                    st.skipped_slots += behind - 1
                    k += behind - 1
                    next_start = t0 + k * self.period
                    if end > next_start:
                        continue
                self.stop_event.wait(next_start - time.monotonic())
        finally:
            st.elapsed_s = time.monotonic() - t0
            if self.stop_signal is not None:
                log.info("signal %d: stopping the control loop", self.stop_signal)
            if shutdown:
                self.bus.safe_shutdown()
        return st


@contextmanager
def handling_signals(on_signal: Callable[[int], None],
                     signals: tuple[signal.Signals, ...] = (signal.SIGINT, signal.SIGTERM)) -> Iterator[None]:
    """While inside, each of `signals` calls `on_signal(signum)`; the previous handlers come back after.

    `on_signal` runs on the main thread between two bytecodes of whatever it was doing, maybe
    inside an `Event.wait` that holds the event's lock: it must only store a flag (an attribute,
    a list append), never take a lock, log or `Event.set`.
    """
    previous = {s: signal.signal(s, lambda signum, _frame: on_signal(signum)) for s in signals}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


@contextmanager
def stop_on_signals(loop: ControlLoop) -> Iterator[None]:
    """While inside, SIGINT and SIGTERM stop `loop` (which then goes to neutral, torque off).

    Only the main thread may install signal handlers; elsewhere this does nothing.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    with handling_signals(loop.stop_from_signal):
        yield


def trajectory_source(times: np.ndarray, names: tuple[str, ...], angles: np.ndarray, start_s: float = 0.0) -> Source:
    """A Source that plays precomputed commands (a ServoTrajectory's arrays) by loop time.

    Loop time 0 is the trajectory's time `times[0] + start_s`; it ends after the last row.
    """

    def source(t: float) -> Mapping[str, float] | None:
        tt = times[0] + start_s + t
        if tt > times[-1] + 1e-9:
            return None
        i = int(np.clip(np.searchsorted(times, tt, side="right") - 1, 0, len(times) - 1))
        return dict(zip(names, angles[i].tolist()))

    return source
