"""Playing a baked plan on a head, the sound card's clock the master.

The sound starts with a short silence (the plan's lead-in, max L_i, and a margin); from then on
every control cycle k is sent when the sound card says show time t0 + k·period is being heard
(`SoundOut.clock`), so over a show of any length servos and sound cannot drift apart. Without
sound the monotonic clock paces the cycles. The control loop runs in the main thread: a stop
signal (SIGINT, SIGTERM) reaches it at once, the sound is aborted first, and the caller's
`driving(bus)` brings the head to neutral with torque off. A bus fault mid-show does not stop the
sound: the loop counts it and goes on, the driver skips the servo and recovers it, and the end
report says what happened.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np

from animaface.controller.bake import Plan
from animaface.controller.bus.base import Bus, ServoState
from animaface.controller.loop import ControlLoop, trajectory_source
from animaface.controller.profile import HeadProfile
from animaface.controller.safety import SafetyLimiter

log = logging.getLogger(__name__)

START_MARGIN_S = 0.05
"""Silence before the plan's first cycle: the loop is running before anything is due."""
RAMP_LIMIT_S = 10.0
"""At most this long to bring the head from where it is to the plan's first pose."""


@dataclass
class Cycle:
    """What one control cycle sent and read (for the live view and the benchmark)."""

    show_s: float  # the show time this cycle's row was due at
    due_monotonic: float  # when the sound card plays that show time, on the monotonic clock
    late_s: float  # how long after its due time it went out, on the pacing clock
    state: Mapping[str, ServoState]
    goals: np.ndarray


@dataclass
class PlayResult:
    """What a play did, for its end report."""

    loops: int = 0
    loop_stats: list[dict[str, float]] = field(default_factory=list)
    sound: dict[str, object] | None = None
    first_sound_monotonic: float | None = None  # when show time 0 was (to be) heard, first loop
    sound_closed_monotonic: float | None = None  # when the sound was last stopped
    bus_lines: list[str] = field(default_factory=list)
    missed: dict[str, int] = field(default_factory=dict)  # by servo: cycles it did not answer
    alarms: dict[str, set[str]] = field(default_factory=dict)  # by servo: alarms it raised

    def fault_lines(self) -> list[str]:
        """What went wrong on the bus during the show, one line per servo."""
        out = [f"servo {n!r} did not answer in {k} cycles (skipped, probed and picked up again)"
               for n, k in self.missed.items()]
        out += [f"servo {n!r} raised {', '.join(sorted(a))}" for n, a in self.alarms.items()]
        return out

    @property
    def deadline_misses(self) -> int:
        return int(sum(s["deadline_misses"] for s in self.loop_stats))


class _MonotonicClock:
    """Show time on the monotonic clock, for --no-audio: starts at `start` now."""

    def __init__(self, start: float) -> None:
        self._zero = time.monotonic() - start

    def start(self) -> None:
        """Nothing to open: the monotonic clock is always running."""

    def clock(self) -> float:
        return time.monotonic() - self._zero

    def monotonic_at(self, t: float) -> float:
        return self._zero + t


def ramp_to(bus: Bus, target: Mapping[str, float], profile: HeadProfile) -> None:
    """Bring the head from where it is to `target` within its speed limits (before the show starts)."""
    state = bus.sync_read_state()
    names = profile.servo_names
    start = np.array([state[n].position_deg if n in state and not state[n].faulted else np.nan for n in names])
    limiter = SafetyLimiter(profile, profile.control_period_s, start_deg=start)
    goal = np.array([target[n] for n in names])
    deadline = time.monotonic() + RAMP_LIMIT_S
    next_t = time.monotonic()
    while time.monotonic() < deadline:
        cmd = limiter.step(goal)
        bus.sync_write_goal(dict(zip(names, cmd.tolist())))
        if np.all(np.abs(cmd - goal) < 0.05):
            break
        next_t += profile.control_period_s
        time.sleep(max(0.0, next_t - time.monotonic()))


def play_plan(plan: Plan, bus: Bus, *, audio: bool = True, audio_device: str | int | None = None,
              loops: int = 1, on_cycle: Callable[[Cycle], None] | None = None,
              result: PlayResult | None = None) -> PlayResult:
    """Play `plan` `loops` times (0: until stopped) on a connected `bus`; does not shut the head down
    (the caller holds the bus in `driving`). `result` is filled as it goes, so a stopped play still
    has its report."""
    res = result if result is not None else PlayResult()
    period = plan.period_s
    names = plan.names
    times = plan.times
    commands = plan.commands.astype(np.float64)
    bus.set_torque(True)
    ramp_to(bus, dict(zip(names, commands[0].tolist())), plan.head)
    device = audio_device if audio_device is not None else plan.audio_device
    n = 0
    while loops == 0 or n < loops:
        source = trajectory_source(times, names, commands)
        if audio and plan.sound.size:
            from animaface.controller.sound import SoundOut

            pacer: SoundOut | _MonotonicClock = SoundOut(plan.sound_float(), plan.sound_rate, device,
                                                        lead_in_s=-plan.t0_s + START_MARGIN_S)
        else:
            pacer = _MonotonicClock(plan.t0_s - START_MARGIN_S)
        loop_ref: list[ControlLoop] = []

        def on_state(t: float, state: dict[str, ServoState]) -> None:
            for name, st in state.items():
                if st.faulted:
                    res.missed[name] = res.missed.get(name, 0) + 1
                if st.alarms:
                    res.alarms.setdefault(name, set()).update(st.alarms)
            if on_cycle is None:
                return
            k = int(round(t / period))
            row = min(max(k, 0), len(times) - 1)
            st = loop_ref[0].stats
            late = st.lateness_s[-1] if st.lateness_s else 0.0
            on_cycle(Cycle(float(times[row]), pacer.monotonic_at(float(times[row])), late, state, commands[row]))

        try:
            pacer.start()
            if n == 0:
                res.first_sound_monotonic = pacer.monotonic_at(0.0)
            loop = ControlLoop(bus, source, plan.head.control_rate_hz, read_every=1,
                               on_state=on_state, clock=pacer.clock, wait=_sleep)
            loop_ref.append(loop)
            loop.run(shutdown=False, origin=plan.t0_s)
        finally:  # sound off first (a stop must silence it at once), then the accounting
            if not isinstance(pacer, _MonotonicClock):
                pacer.close()
                res.sound_closed_monotonic = time.monotonic()
                res.sound = {"device": pacer.device.name, "rate_hz": pacer.rate, "latency_ms": pacer.latency_s * 1e3,
                             "underflows": pacer.underflows, "held_to_real_time": bool(pacer.held_back)}
            if loop_ref:  # a stopped loop's cycles count too
                res.loop_stats.append(loop_ref[0].stats.summary())
            n += 1
            res.loops = n
    return res


def _sleep(seconds: float) -> None:
    if seconds > 0:
        time.sleep(seconds)
