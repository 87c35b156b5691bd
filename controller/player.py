"""Playing a baked plan on a head, the sound card's clock the master.

The sound starts with a short silence (the plan's lead-in, max L_i, and a margin); from then on
every control cycle k is sent when the sound card says show time t0 + k·period is being heard
(`SoundOut.clock`), so over a show of any length servos and sound cannot drift apart. Without
sound the monotonic clock paces the cycles. The control loop runs in the main thread: a stop
signal (SIGINT, SIGTERM) reaches it at once, the sound is aborted first, and the caller's
`driving(bus)` brings the head to neutral with torque off. A bus fault mid-show does not stop the
sound: the loop counts it and goes on, the driver skips the servo and recovers it, and the end
report says what happened.

On a head of PWM-bridge channels (firmware/) the goals go as timed frames instead (docs/firmware.md,
"Timed frames"): each cycle is sent a few PWM periods before it is due, tagged with the pulse start
at or after the instant the sound card plays it, mapped onto the board's clock; the board shows it
then, so the host's and the USB's delays never reach the servos. The sound clock stays the master
(show time → monotonic through the sound card → board through the clock sync). On the way out the
board's frame buffer is emptied before the caller's neutral pose, so no buffered frame follows it.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from animaface.controller.bake import Plan
from animaface.controller.bus.base import Bus, ServoState
from animaface.controller.errors import BusError
from animaface.controller.loop import ControlLoop, GoalSender, trajectory_row, trajectory_source
from animaface.controller.profile import HeadProfile
from animaface.controller.safety import SafetyLimiter
from animaface.controller.stopping import signals_held

if TYPE_CHECKING:
    from animaface.controller.bus.timed_frames import TimedFrames
    from animaface.controller.sound import SoundOut

log = logging.getLogger(__name__)

START_MARGIN_S = 0.05
"""Silence before the plan's first cycle: the loop is running before anything is due."""
RAMP_LIMIT_S = 10.0
"""At most this long to bring the head from where it is to the plan's first pose."""
LEAD_PERIODS = 2.5
"""Timed frames go out about this many PWM periods before they are due: room for the host's and the
USB's delays, as long as the frame still reaches the board before the motion step ahead of its pulse."""
LEAD_RANGE = (1.5, 3.5)
"""The lead, in PWM periods, may follow the clocks' drift within this range before it is re-centred."""
SEND_PHASE = 0.05
"""Where in the board's PWM period a timed cycle goes out, as a fraction of it: just after a pulse
start, so the cycle's traffic (its frame, the state read and its answers) is mostly over before the
board's motion step (8 ms into the period), which then has its own time to the quiet part's end (the
firmware copes with a burst landing on the step too: docs/firmware.md, "Timed frames")."""
RESYNC_S = 2.0
"""How often a timed show reads the board's clock again (the clocks' rates drift apart)."""
RESYNC_SAMPLES = 3
"""Clock reads per re-sync within a show (the first sync takes TimedFrames' 8): they fit in a cycle."""
PLAY_OUT_LIMIT_S = 1.0
"""At a show's end, at most this long to wait for the board to show the frames still buffered."""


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
    goals: str = "plain"  # how the goals went: "plain" (each cycle when due) or "timed" (frames on the board's clock)
    goals_note: str = ""  # why plain on a PWM-bridge head, or what went wrong with the board's counters
    frames: dict[str, int] | None = None  # timed: lead_ms, capacity; at the end late, dropped (this play), queued

    def goal_lines(self) -> list[str]:
        """How the goals went, for a PWM-bridge head (other heads: nothing to say)."""
        f = self.frames
        if self.goals == "timed" and f is not None:
            counted = (f"the board counted {f['late']} late, {f['dropped']} dropped" if "late" in f
                       else self.goals_note)
            return [f"goals: timed frames on the PWM bridge's clock, sent {f['lead_ms']} ms ahead; {counted}"]
        return [f"goals: plain, each cycle when it is due ({self.goals_note})"] if self.goals_note else []

    def goals_report(self) -> dict[str, object]:
        """The same, for the JSON end report."""
        return {"way": self.goals, "note": self.goals_note, **(self.frames or {})}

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


class _Timed:
    """A show's timed frames: the board's clock synced at the start and every RESYNC_S after, each
    cycle's goals tagged with the pulse start at or after the instant the pacer plays that cycle and
    sent `lead_s` before it (at SEND_PHASE of the board's period, where the control rate is a whole
    number of PWM periods and the board holds the frames that takes), the buffer emptied at the end."""

    def __init__(self, frames: TimedFrames, control_period_s: float) -> None:
        frames.sync()
        frames.clear()  # nothing left over from an earlier show
        self.frames = frames
        self.before = frames.status()
        pwm = frames.period_us / 1e6
        self.pwm_s = pwm
        spacing = max(control_period_s, pwm)  # goals for one pulse start make one frame on the board
        whole = control_period_s / pwm
        # the phase holds from cycle to cycle only when cycles are whole periods apart; the lead's range
        # needs room in the buffer (not the Uno/Nano's 2 frames)
        self.aligned = (abs(whole - round(whole)) < 0.01 and round(whole) >= 1
                        and frames.capacity - 1 >= LEAD_RANGE[1] * pwm / spacing)
        self.lead_s = max(pwm, min(LEAD_PERIODS * pwm, (frames.capacity - 1) * spacing))
        self.last_play_us: int | None = None
        self._synced_at = time.monotonic()

    def clock(self, pacer: SoundOut | _MonotonicClock) -> Callable[[], float]:
        """The pacer's show time, `lead_s` ahead (as it is at each call): a loop on it sends each cycle
        that long before the pacer plays it."""
        return lambda: pacer.clock() + self.lead_s

    def resync(self) -> None:
        """The board's clock read again, in full, before a pass (the ramp took a while, and the board's
        clock may run at another rate than the host's: the map is fresh when the sound starts)."""
        self.frames.sync()
        self._synced_at = time.monotonic()

    def align(self, pacer: SoundOut | _MonotonicClock, due_show_s: float) -> None:
        """Set the lead so that cycles due at `due_show_s` + whole periods go out at SEND_PHASE of the
        board's period: the lead nearest the present one, re-centred when it leaves LEAD_RANGE."""
        if not self.aligned:
            return
        frames = self.frames
        due = frames.board_us(pacer.monotonic_at(due_show_s))
        base = ((frames.phase_us(due) - round(SEND_PHASE * frames.period_us)) % frames.period_us) / 1e6
        near = base + round((self.lead_s - base) / self.pwm_s) * self.pwm_s
        lo, hi = LEAD_RANGE
        self.lead_s = near if lo * self.pwm_s <= near <= hi * self.pwm_s else base + 2 * self.pwm_s
        log.debug("timed frames: cycles lead by %.1f ms (due %.1f ms into a period)", self.lead_s * 1e3,
                  frames.phase_us(due) / 1e3)

    def sender(self, pacer: SoundOut | _MonotonicClock, times: np.ndarray) -> GoalSender:
        """The loop's goal sender for one pass of the plan (`times`: its rows' show times) on `pacer`."""
        frames = self.frames

        def send(t: float, targets: Mapping[str, float]) -> None:
            row = trajectory_row(times, t)
            due_show = float(times[-1 if row is None else row])
            play = frames.next_period_start(frames.board_us(pacer.monotonic_at(due_show)))
            frames.send(play, targets)
            self.last_play_us = play
            if time.monotonic() - self._synced_at >= RESYNC_S:
                self._synced_at = time.monotonic()
                frames.sync(RESYNC_SAMPLES)
                self.align(pacer, due_show)

        return send

    def play_out(self) -> None:
        """At the show's end: wait (bounded) until the board has shown the last frame sent."""
        if self.last_play_us is not None:
            left = self.frames.host_s(self.last_play_us + self.frames.period_us) - time.monotonic()
            time.sleep(min(max(0.0, left), PLAY_OUT_LIMIT_S))

    def finish(self, res: PlayResult) -> None:
        """Empty the board's buffer, so no frame shows after the neutral pose the caller sends next (a
        second stop signal held off meanwhile), and note the board's counters in `res`."""
        if res.frames is not None:
            res.frames["lead_ms"] = round(self.lead_s * 1e3)  # as it was at the end (it follows the clocks)
        with signals_held():
            try:
                self.frames.clear()
            except BusError as err:
                log.warning("timed frames: could not empty the board's buffer: %s", err)
            try:
                st = self.frames.status().since(self.before)
            except BusError as err:
                res.goals_note = f"the board's frame counters could not be read at the end ({err})"
                return
            if res.frames is not None:
                res.frames.update(late=st.late, dropped=st.dropped, queued=st.queued)
            log.info("timed frames: %d late, %d dropped", st.late, st.dropped)


def _timed(bus: Bus, plan: Plan, wanted: bool, res: PlayResult) -> _Timed | None:
    """Timed frames for this play when the head is all PWM-bridge channels and they are `wanted`;
    None (plain goals) otherwise, or when the board cannot do them (noted in `res`)."""
    from animaface.controller.bus.timed_frames import TimedFrames, on_bridge

    if not on_bridge(bus):
        return None
    if not wanted:
        res.goals_note = "timed frames turned off"
        return None
    try:
        timed = _Timed(TimedFrames(bus), plan.period_s)
    except BusError as err:
        log.warning("timed frames unavailable, sending plain goals: %s", err)
        res.goals_note = f"timed frames unavailable: {err}"
        return None
    res.goals = "timed"
    res.frames = {"lead_ms": round(timed.lead_s * 1e3), "capacity": timed.frames.capacity}
    log.info("goals: timed frames on the board's clock, %.0f ms ahead", timed.lead_s * 1e3)
    return timed


def play_plan(plan: Plan, bus: Bus, *, audio: bool = True, audio_device: str | int | None = None,
              loops: int = 1, on_cycle: Callable[[Cycle], None] | None = None,
              result: PlayResult | None = None, timed_frames: bool = True) -> PlayResult:
    """Play `plan` `loops` times (0: until stopped) on a connected `bus`; does not shut the head down
    (the caller holds the bus in `driving`). `result` is filled as it goes, so a stopped play still
    has its report. On a PWM-bridge head the goals go as timed frames unless `timed_frames` is False."""
    res = result if result is not None else PlayResult()
    commands = plan.commands.astype(np.float64)
    timed = _timed(bus, plan, timed_frames, res)
    bus.set_torque(True)
    try:
        ramp_to(bus, dict(zip(plan.names, commands[0].tolist())), plan.head)
        _play_loops(plan, commands, bus, res, timed, audio, audio_device, loops, on_cycle)
        if timed is not None:
            timed.play_out()
    finally:
        if timed is not None:
            timed.finish(res)  # before the caller's neutral pose
    return res


def _play_loops(plan: Plan, commands: np.ndarray, bus: Bus, res: PlayResult, timed: _Timed | None, audio: bool,
                audio_device: str | int | None, loops: int, on_cycle: Callable[[Cycle], None] | None) -> None:
    """The plan's passes, each paced by its own sound (or the monotonic clock), filling `res`."""
    period = plan.period_s
    names = plan.names
    times = plan.times
    lead = LEAD_RANGE[1] * timed.pwm_s if timed is not None else 0.0  # the most a timed cycle leads
    device = audio_device if audio_device is not None else plan.audio_device
    n = 0
    while loops == 0 or n < loops:
        source = trajectory_source(times, names, commands)
        if audio and plan.sound.size:
            from animaface.controller.sound import SoundOut

            pacer: SoundOut | _MonotonicClock = SoundOut(plan.sound_float(), plan.sound_rate, device,
                                                        lead_in_s=-plan.t0_s + START_MARGIN_S + lead)
        else:
            pacer = _MonotonicClock(plan.t0_s - START_MARGIN_S - lead)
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
            if timed is not None:
                timed.resync()
            pacer.start()
            if n == 0:
                res.first_sound_monotonic = pacer.monotonic_at(0.0)
            if timed is not None:
                timed.align(pacer, plan.t0_s)
            loop = ControlLoop(bus, source, plan.head.control_rate_hz, read_every=1, on_state=on_state,
                               clock=pacer.clock if timed is None else timed.clock(pacer), wait=_sleep,
                               send=None if timed is None else timed.sender(pacer, times))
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


def _sleep(seconds: float) -> None:
    if seconds > 0:
        time.sleep(seconds)
