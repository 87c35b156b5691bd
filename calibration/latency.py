"""Latency: small steps, present position read as fast as the bus allows, a dead-time + lag fit.

Each servo gets a few small steps around neutral (small, so its speed limit never shapes the
response). After each goal write, Present Position is read back to back for a window of time,
each reading stamped with the middle of its transaction. The response is fitted with the model
the controller compensates for and the sim plays: nothing for a dead time, then a first-order
approach with a time constant (least squares, robust loss). The median over the steps is kept.

Times are measured from the moment the goal is handed to the driver, so the dead time includes
everything the controller will see: the bus, the USB adapter, the servo's firmware.

Top speed (optional): one large step with the servo's own speed backstop lifted; the steepest
stretch of the response is its speed limit, if the step was large enough to reach it (a
response whose steepest slope is what the lag alone gives never hit the limit, and no speed is
reported).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from animaface.controller.profile import HeadProfile, parse_profile
from animaface.controller.bus.serial_bus import SerialBus
from animaface.controller.bus.tables import model as lookup_model
from animaface.controller.bus.units import AngleMap
from animaface.controller.errors import AnimafaceError

log = logging.getLogger(__name__)

SPEED_WINDOW_S = 0.02  # slope window for the top-speed estimate
SLOW_READ_FACTOR = 3.0  # a reading whose transaction took this many times the median is left out
SATURATION_RATIO = 0.85  # steepest slope below this fraction of the lag's own: the speed limit shaped the move


class LatencyError(AnimafaceError):
    """A latency measurement that could not be made or fitted, with what to try."""


@dataclass(frozen=True)
class StepRecord:
    """Readings after one goal write: seconds since the write, joint degrees."""

    name: str
    start_deg: float
    target_deg: float
    t: np.ndarray
    deg: np.ndarray


@dataclass(frozen=True)
class StepFit:
    """Dead time, time constant and amplitude fitted to one step."""

    dead_time_s: float
    time_constant_s: float
    amplitude_deg: float
    rms: float  # residual, fraction of the amplitude
    settled: bool  # the response had settled before the window ended


@dataclass(frozen=True)
class LatencyResult:
    """One servo's measured latency (medians over steps) and, if measured, top speed."""

    name: str
    dead_time_s: float
    time_constant_s: float
    steps: tuple[StepFit, ...]
    max_speed_dps: float | None = None
    speed_note: str = ""

    @property
    def spread_s(self) -> float:
        """Range of the dead times over the steps (how repeatable the measurement was)."""
        d = [s.dead_time_s for s in self.steps]
        return max(d) - min(d) if d else math.nan

    def describe(self) -> str:
        speed = f", top speed {self.max_speed_dps:.0f}°/s" if self.max_speed_dps else (
            f" ({self.speed_note})" if self.speed_note else "")
        return (f"{self.name}: dead time {self.dead_time_s * 1e3:.1f} ms, time constant {self.time_constant_s * 1e3:.1f} ms "
                f"({len(self.steps)} steps, dead time spread {self.spread_s * 1e3:.1f} ms){speed}")


def _angles(bus: SerialBus, name: str) -> AngleMap:
    s = bus.profile.servo(name)
    return AngleMap.for_servo(s, lookup_model(s.model))


def record_step(bus: SerialBus, name: str, target_deg: float, window_s: float) -> StepRecord:
    """Send one goal and read Present Position back to back for `window_s`."""
    amap = _angles(bus, name)
    start = amap.to_degrees(bus.read(name, "present_position"))
    ts: list[float] = []
    ticks: list[int] = []
    took: list[float] = []
    t0 = time.monotonic()
    bus.sync_write_goal({name: target_deg})
    while True:
        a = time.monotonic()
        tick = bus.read(name, "present_position")
        b = time.monotonic()
        ts.append((a + b) / 2 - t0)
        took.append(b - a)
        ticks.append(tick)
        if b - t0 >= window_s:
            break
    # A reading is stamped with the middle of its transaction; one that took far longer than the
    # usual (a busy computer, a USB hiccup) has an uncertain time and is left out.
    spans = np.array(took)
    keep = spans <= SLOW_READ_FACTOR * float(np.median(spans))
    deg = np.array([amap.to_degrees(k) for k in ticks])
    return StepRecord(name, start, target_deg, np.array(ts)[keep], deg[keep])


def _fopdt(p: np.ndarray, t: np.ndarray) -> np.ndarray:
    td, tau = p
    return -np.expm1(-np.clip(t - td, 0.0, None) / max(tau, 1e-5))


def fit_step(rec: StepRecord) -> StepFit:
    """Dead time and time constant of one step response (least squares on the normalised response)."""
    t, y = rec.t, rec.deg - rec.start_deg
    n_tail = max(5, len(t) // 10)
    final = float(np.mean(y[-n_tail:]))
    if abs(final) < 4 * 0.1:  # a few ticks: nothing moved
        raise LatencyError(f"{rec.name}: did not move for a step of {rec.target_deg - rec.start_deg:+.1f}°; is torque "
                           "on and the joint free? (or use a larger --amplitude)")
    yn = y / final
    settled = bool(np.ptp(yn[-n_tail:]) < 0.05)
    # starting point from threshold crossings: 10 % and 63 %
    t10 = float(t[np.argmax(yn > 0.1)])
    t63 = float(t[np.argmax(yn > 0.632)])
    tau0 = max(1e-3, (t63 - t10) / (1.0 - 0.105 / 1.0))
    td0 = max(0.0, t10 - 0.105 * tau0)
    fit = least_squares(lambda p: _fopdt(p, t) - yn, x0=[td0, tau0], bounds=([0.0, 1e-5], [0.5, 1.0]),
                        loss="soft_l1", f_scale=0.05, x_scale=[0.01, 0.01])
    td, tau = (float(v) for v in fit.x)
    rms = float(np.sqrt(np.mean((_fopdt(fit.x, t) - yn) ** 2)))
    return StepFit(td, tau, final, rms, settled)


def step_targets(neutral: float, lo: float, hi: float, amplitude: float, steps: int) -> list[float]:
    """Goals around neutral: up, back, down, back, … (one side only when the other has no room)."""
    up = min(amplitude, hi - neutral)
    down = min(amplitude, neutral - lo)
    out: list[float] = []
    while len(out) < steps:
        if up > 0.5:
            out += [neutral + up, neutral]
        if down > 0.5:
            out += [neutral - down, neutral]
        if up <= 0.5 and down <= 0.5:
            raise LatencyError(f"no room for a latency step around neutral {neutral:g}° in {lo:g}..{hi:g}°")
    return out[:steps]


def _hold(bus: SerialBus, name: str, deg: float, settle_s: float) -> None:
    bus.sync_write_goal({name: deg})
    time.sleep(settle_s)


def measure_latency(bus: SerialBus, name: str, *, amplitude_deg: float = 4.0, steps: int = 4,
                    window_s: float = 0.4, progress: Callable[[str], None] | None = None) -> LatencyResult:
    """Dead time and time constant of one servo (torque must be on), median over `steps` steps."""
    s = bus.profile.servo(name)
    amplitude = min(amplitude_deg, 0.25 * (s.max_deg - s.min_deg))
    _hold(bus, name, s.neutral_deg, min(0.5, window_s))
    fits: list[StepFit] = []
    for target in step_targets(s.neutral_deg, s.min_deg, s.max_deg, amplitude, steps):
        rec = record_step(bus, name, target, window_s)
        f = fit_step(rec)
        if not f.settled:
            log.warning("%s: the response had not settled within %.2f s; use a longer --window", name, window_s)
        fits.append(f)
        if progress:
            progress(f"{name}: step to {target:+.1f}°: dead {f.dead_time_s * 1e3:.1f} ms, τ {f.time_constant_s * 1e3:.1f} ms")
    td = float(np.median([f.dead_time_s for f in fits]))
    tau = float(np.median([f.time_constant_s for f in fits]))
    return LatencyResult(name, td, tau, tuple(fits))


def _lift_speed_limit(bus: SerialBus, name: str) -> tuple[str, int] | None:
    """Set the servo's own speed backstop to 'no limit'; returns (register, old value) to restore."""
    m = lookup_model(bus.profile.servo(name).model)
    reg = "profile_velocity" if m.family == "dynamixel" else "goal_velocity"
    if reg not in m.table:
        return None
    old = bus.read(name, reg)
    bus.write(name, reg, 0)  # 0: the model's top speed (Dynamixel: no profile; Feetech: maximum)
    return reg, old


def top_speed(rec: StepRecord, time_constant_s: float, window_s: float = SPEED_WINDOW_S) -> tuple[float | None, str]:
    """The speed limit seen in a large step, or None (and why) when the step never reached it."""
    t, y = rec.t, rec.deg
    best = 0.0
    j = 0
    for i in range(len(t)):
        while t[i] - t[j] > window_s:
            j += 1
        if i - j >= 4:
            slope = abs(float(np.polyfit(t[j:i + 1], y[j:i + 1], 1)[0]))
            best = max(best, slope)
    amplitude = abs(rec.target_deg - rec.start_deg)
    # the steepest window-average a lag alone gives: A/τ · (1 − e^(−w/τ)) / (w/τ)
    tau = max(time_constant_s, 1e-3)
    lag_only = amplitude / tau * -math.expm1(-window_s / tau) / (window_s / tau)
    if best >= SATURATION_RATIO * lag_only:
        return None, (f"not reached: a {amplitude:.0f}° step peaks at {best:.0f}°/s, what the lag alone gives; the "
                      "limit is higher than that")
    return best, ""


def measure_speed(bus: SerialBus, name: str, time_constant_s: float, window_s: float = 0.6) -> tuple[float | None, str]:
    """One large step (15 %..85 % of the range) with the servo's speed backstop lifted."""
    s = bus.profile.servo(name)
    span = s.max_deg - s.min_deg
    a, b = s.min_deg + 0.15 * span, s.max_deg - 0.15 * span
    lifted = _lift_speed_limit(bus, name)
    try:
        _hold(bus, name, a, 0.5)
        rec = record_step(bus, name, b, window_s)
    finally:
        if lifted is not None:
            bus.write(name, lifted[0], lifted[1])
        _hold(bus, name, s.neutral_deg, 0.2)
    return top_speed(rec, time_constant_s)


def calibrate_latency(bus: SerialBus, names: Iterable[str] | None = None, *, amplitude_deg: float = 4.0,
                      steps: int = 4, window_s: float = 0.4, speed: bool = False,
                      progress: Callable[[str], None] | None = None) -> dict[str, LatencyResult]:
    """Measure every named servo (all when None), one at a time; the others hold neutral."""
    chosen = list(names) if names is not None else list(bus.servo_names)
    bus.set_torque(True)
    bus.sync_write_goal({n: bus.profile.servo(n).neutral_deg for n in bus.servo_names})
    out: dict[str, LatencyResult] = {}
    for name in chosen:
        r = measure_latency(bus, name, amplitude_deg=amplitude_deg, steps=steps, window_s=window_s, progress=progress)
        if speed:
            v, note = measure_speed(bus, name, r.time_constant_s)
            r = LatencyResult(name, r.dead_time_s, r.time_constant_s, r.steps, v, note)
        out[name] = r
        if progress:
            progress(r.describe())
    return out


def apply_latency(profile: HeadProfile, results: dict[str, LatencyResult]) -> HeadProfile:
    """The profile with measured latencies (and top speeds where measured)."""
    data = profile.model_dump(mode="json", exclude_none=True)
    for s in data["servos"]:
        r = results.get(s["name"])
        if r is None:
            continue
        s["latency"] = {"dead_time_s": round(r.dead_time_s, 4), "time_constant_s": round(r.time_constant_s, 4)}
        if r.max_speed_dps:
            s["max_speed_dps"] = round(min(r.max_speed_dps, 5000.0), 1)
    return parse_profile(data, profile.name)
