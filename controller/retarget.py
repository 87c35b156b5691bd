"""Blendshape frames → servo angles, and the safety limiter every command passes through.

Two stages, kept apart on purpose: `Retargeter` is a pure map (weights, then the linkage curve,
then the calibrated limits); `SafetyLimiter` is stateful and makes the stream of commands obey
each servo's speed and acceleration limits. Whatever arrives — NaN, inf, values far outside
[0, 1], channels missing — what leaves the limiter is inside the limits and never too fast.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping

import numpy as np

from animaface.calibration.profile import HeadProfile
from animaface.controller.arkit import ARKIT_INDEX, ARKIT_NAMES, canonical_name

log = logging.getLogger(__name__)


def sanitize_frame(values: np.ndarray) -> np.ndarray:
    """Blendshape weights made safe to map: NaN/inf → 0 (neutral), everything clipped to [0, 1]."""
    v = np.asarray(values, dtype=np.float64)
    return np.clip(np.nan_to_num(v, nan=0.0, posinf=0.0, neginf=0.0), 0.0, 1.0)


def frame_from_mapping(weights: Mapping[str, float]) -> np.ndarray:
    """A 52-channel ARKit frame from {name: weight}; missing channels are neutral, unknown ones ignored."""
    frame = np.zeros(len(ARKIT_NAMES))
    for name, value in weights.items():
        canon = canonical_name(name)
        if canon is None:
            log.warning("ignoring unknown blendshape %r", name)
            continue
        frame[ARKIT_INDEX[canon]] = value
    return frame


class Retargeter:
    """The profile's mapping as matrices: angles = limits(neutral + curve(W @ frame))."""

    def __init__(self, profile: HeadProfile) -> None:
        self.names = profile.servo_names
        n = len(self.names)
        self.weights = np.zeros((n, len(ARKIT_NAMES)))
        self.curves: list[tuple[np.ndarray, np.ndarray]] = []
        self.neutral = np.array([s.neutral_deg for s in profile.servos])
        self.lower = np.array([s.min_deg for s in profile.servos])
        self.upper = np.array([s.max_deg for s in profile.servos])
        for i, servo in enumerate(profile.servos):
            if servo.mapping is None:
                self.curves.append((np.array([0.0, 1.0]), np.array([0.0, 0.0])))
                continue
            for name, w in servo.mapping.weights.items():
                self.weights[i, ARKIT_INDEX[name]] = w
            xs, ys = zip(*servo.mapping.curve)
            self.curves.append((np.array(xs), np.array(ys)))

    def angles(self, frames: np.ndarray) -> np.ndarray:
        """(T, 52) ARKit frames → (T, S) servo angles in degrees, inside the calibrated limits."""
        f = sanitize_frame(np.atleast_2d(frames))
        act = f @ self.weights.T
        out = np.empty_like(act)
        for i, (xs, ys) in enumerate(self.curves):
            out[:, i] = self.neutral[i] + np.interp(act[:, i], xs, ys)
        return np.clip(out, self.lower, self.upper)

    def angles_at(self, frames_per_servo: np.ndarray) -> np.ndarray:
        """(T, S, 52): servo i mapped from its own frame → (T, S) angles. Used when servos lead by different times."""
        f = sanitize_frame(frames_per_servo)
        act = np.einsum("tsc,sc->ts", f, self.weights)
        out = np.empty_like(act)
        for i, (xs, ys) in enumerate(self.curves):
            out[:, i] = self.neutral[i] + np.interp(act[:, i], xs, ys)
        return np.clip(out, self.lower, self.upper)


class SafetyLimiter:
    """Turns desired angles into commands that respect limits, speed and acceleration.

    Velocity is chosen so the servo can still brake to the target at its acceleration limit,
    then clipped to the acceleration and speed limits, and the position clipped to the limits.
    Because the last command is always inside the limits, clipping only shortens a move, so the
    speed bound holds exactly. A non-finite target holds the last command.
    """

    def __init__(self, profile: HeadProfile, dt_s: float, start_deg: np.ndarray | None = None) -> None:
        if not dt_s > 0:
            raise ValueError("control period must be positive")
        self.names = profile.servo_names
        self.dt = dt_s
        self.lower = np.array([s.min_deg for s in profile.servos])
        self.upper = np.array([s.max_deg for s in profile.servos])
        self.vmax = np.array([s.max_speed_dps for s in profile.servos])
        self.amax = np.array([s.max_accel_dps2 for s in profile.servos])
        start = np.array([s.neutral_deg for s in profile.servos]) if start_deg is None else np.asarray(start_deg, float)
        start = np.where(np.isfinite(start), start, [s.neutral_deg for s in profile.servos])
        self.position = np.clip(start, self.lower, self.upper)
        self.velocity = np.zeros_like(self.position)

    def step(self, targets_deg: np.ndarray) -> np.ndarray:
        """One control cycle: desired angles (S,) → safe commands (S,)."""
        target = np.asarray(targets_deg, dtype=np.float64)
        target = np.where(np.isfinite(target), target, self.position)
        target = np.clip(target, self.lower, self.upper)
        err = target - self.position
        dist = np.abs(err)
        speed = np.minimum.reduce([dist / self.dt, self.vmax, np.sqrt(2.0 * self.amax * dist)])
        v = np.sign(err) * speed
        dv = self.amax * self.dt
        v = np.clip(v, self.velocity - dv, self.velocity + dv)
        v = np.clip(v, -self.vmax, self.vmax)
        new = np.clip(self.position + v * self.dt, self.lower, self.upper)
        self.velocity = (new - self.position) / self.dt
        self.position = new
        return new.copy()

    def step_named(self, targets_deg: Mapping[str, float]) -> dict[str, float]:
        """Like step, by servo name; a servo missing from `targets_deg` holds its last command."""
        arr = np.array([targets_deg.get(n, np.nan) for n in self.names], dtype=np.float64)
        return dict(zip(self.names, self.step(arr).tolist()))
