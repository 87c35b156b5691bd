"""The safety stage: every command any source produces passes through `SafetyLimiter` on its way
to a bus, and leaves it inside the calibrated limits, never faster or more sudden than the
profile's speed and acceleration allow (tested property-based).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from animaface.controller.profile import HeadProfile

SLOWED_DEG = 0.5
"""A command this far behind its target counts as slowed by the limiter (its speed or acceleration)."""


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
        # what the limiter did, per servo, for a command's report: cycles whose target lay outside the
        # calibrated range (held at the limit), and cycles it slowed by more than SLOWED_DEG
        self.clipped = np.zeros(len(self.names), np.int64)
        self.slowed = np.zeros(len(self.names), np.int64)

    def step(self, targets_deg: np.ndarray) -> np.ndarray:
        """One control cycle: desired angles (S,) → safe commands (S,)."""
        target = np.asarray(targets_deg, dtype=np.float64)
        target = np.where(np.isfinite(target), target, self.position)
        outside = (target < self.lower - 1e-9) | (target > self.upper + 1e-9)
        self.clipped += outside
        target = np.clip(target, self.lower, self.upper)
        err = target - self.position
        dist = np.abs(err)
        speed = np.minimum(np.minimum(dist / self.dt, self.vmax), np.sqrt(2.0 * self.amax * dist))
        dv = self.amax * self.dt
        v = np.clip(np.copysign(speed, err), self.velocity - dv, self.velocity + dv)
        v = np.clip(v, -self.vmax, self.vmax)
        new = np.clip(self.position + v * self.dt, self.lower, self.upper)
        self.velocity = (new - self.position) / self.dt
        self.position = new
        self.slowed += np.abs(new - target) > SLOWED_DEG
        return new.copy()

    def report(self) -> dict[str, dict[str, int]]:
        """By servo, the cycles it was held at a limit or slowed (only servos it acted on)."""
        return {n: {"held_at_limit": int(c), "slowed": int(s)}
                for n, c, s in zip(self.names, self.clipped, self.slowed) if c or s}

    def step_named(self, targets_deg: Mapping[str, float]) -> dict[str, float]:
        """Like step, by servo name; a servo missing from `targets_deg` holds its last command."""
        arr = np.array([targets_deg.get(n, np.nan) for n in self.names], dtype=np.float64)
        return dict(zip(self.names, self.step(arr).tolist()))
