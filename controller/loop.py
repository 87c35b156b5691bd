"""The fixed-rate control loop: targets from a source, one sync write per cycle, state read back.

It runs on the monotonic clock: cycle k starts at t0 + k·period. A cycle that overruns makes
the next start late (a deadline miss, counted); missed slots are skipped, never made up in a
burst. SIGINT/SIGTERM reach it as `controller.stopping.Stopped`, raised wherever it is (even
in its sleep); on the way out it shuts the head down safely (neutral, torque off), signals held.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np

from animaface.controller.bus.base import Bus, ServoState
from animaface.controller.errors import AnimafaceError

log = logging.getLogger(__name__)

#: Gives the targets (degrees by servo name) for loop time t (seconds since start), or None to stop.
Source = Callable[[float], Mapping[str, float] | None]

#: Sends one cycle's targets, those the source gave for loop time t. The loop's own is the bus's
#: `sync_write_goal`; playback on the PWM bridge sends timed frames instead (controller/player.py).
GoalSender = Callable[[float, Mapping[str, float]], None]


CYCLE_HISTORY = 60_000
"""Cycles whose timing the stats keep for percentiles (10 minutes at 100 Hz): a loop that runs
for days keeps its memory flat; counts and the maximum cover every cycle."""


@dataclass
class LoopStats:
    """Per-cycle timing, kept for the benchmark and for `animaface` to report."""

    rate_hz: float
    cycles: int = 0
    deadline_misses: int = 0
    skipped_slots: int = 0
    bus_errors: int = 0
    elapsed_s: float = 0.0
    cycle_max_s: float = 0.0
    cycle_s: deque[float] = field(default_factory=lambda: deque(maxlen=CYCLE_HISTORY))  # work time, recent cycles
    lateness_s: deque[float] = field(default_factory=lambda: deque(maxlen=CYCLE_HISTORY))  # how late each started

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
            "cycle_ms_max": self.cycle_max_s * 1e3,
            "start_lateness_ms_p99": float(np.percentile(late, 99)),
        }


class ControlLoop:
    """Drives `bus` from `source` at `rate_hz`; reads state every `read_every` cycles."""

    def __init__(self, bus: Bus, source: Source, rate_hz: float = 100.0, read_every: int = 1,
                 on_state: Callable[[float, dict[str, ServoState]], None] | None = None, *,
                 clock: Callable[[], float] = time.monotonic,
                 wait: Callable[[float], object] | None = None, send: GoalSender | None = None) -> None:
        """`clock` and `wait(seconds)` pace the cycles (a test gives its own, so the loop's
        accounting can be checked without depending on how busy the machine is); `send` sends each
        cycle's goals (default: one `sync_write_goal`)."""
        if not math.isfinite(rate_hz) or not rate_hz > 0 or read_every < 1:
            raise AnimafaceError("the control rate must be a positive number and read_every at least 1")
        self.bus = bus
        self.source = source
        self.period = 1.0 / rate_hz
        self.read_every = read_every
        self.on_state = on_state
        self.stop_event = threading.Event()
        self.clock = clock
        self.wait = wait or self.stop_event.wait
        self.stats = LoopStats(rate_hz)
        self.send: GoalSender = send or (lambda _t, targets: bus.sync_write_goal(targets))

    def stop(self) -> None:
        """Ask the loop to finish after the current cycle (from another thread)."""
        self.stop_event.set()

    def run(self, duration_s: float | None = None, shutdown: bool = True, origin: float | None = None) -> LoopStats:
        """Run until the source ends, `duration_s` passes or stop() is called; then shut down safely.

        `origin`: the clock reading that is loop time 0 (default: now); the first cycle waits for it.
        Playback passes its plan's first instant on the sound card's clock, so cycle k is sent at
        exactly that clock's origin + k·period.
        """
        st = self.stats
        t0 = self.clock() if origin is None else origin
        k = 0
        try:
            while origin is not None and not self.stop_event.is_set() and self.clock() < t0:
                self.wait(t0 - self.clock())
            while not self.stop_event.is_set():
                start = self.clock()
                t = start - t0
                if duration_s is not None and t >= duration_s:
                    break
                targets = self.source(t)
                if targets is None:
                    break
                st.lateness_s.append(max(0.0, start - (t0 + k * self.period)))
                try:
                    self.send(t, targets)
                    if k % self.read_every == 0:
                        state = self.bus.sync_read_state()
                        if self.on_state is not None:
                            self.on_state(t, state)
                except AnimafaceError as err:  # a lost port: reported, and the loop keeps trying
                    st.bus_errors += 1
                    log.warning("cycle %d: %s", k, err)
                end = self.clock()
                st.cycle_s.append(end - start)
                st.cycle_max_s = max(st.cycle_max_s, end - start)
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
                self.wait(next_start - self.clock())
        finally:
            st.elapsed_s = self.clock() - t0
            if shutdown:
                self.bus.safe_shutdown()
        return st


def trajectory_source(times: np.ndarray, names: tuple[str, ...], angles: np.ndarray, start_s: float = 0.0) -> Source:
    """A Source that plays precomputed commands (a ServoTrajectory's arrays) by loop time.

    Loop time 0 is the trajectory's time `times[0] + start_s`; it ends after the last row.
    """

    def source(t: float) -> Mapping[str, float] | None:
        i = trajectory_row(times, t, start_s)
        return None if i is None else dict(zip(names, angles[i].tolist()))

    return source


def trajectory_row(times: np.ndarray, t: float, start_s: float = 0.0) -> int | None:
    """The row `trajectory_source` plays at loop time t (the last at or before it), None after the end."""
    tt = times[0] + start_s + t
    if tt > times[-1] + 1e-9:
        return None
    return int(np.clip(np.searchsorted(times, tt, side="right") - 1, 0, len(times) - 1))
