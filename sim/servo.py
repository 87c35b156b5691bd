"""Servo dynamics: what makes a simulated joint respond like a real servo, not instantly.

A real hobby or smart servo answers a new goal position late and smoothly: first nothing for a
dead time (bus, firmware cycle, gear backlash), then a roughly first-order approach to the goal,
never faster than its top speed. ServoDynamics models exactly that, in sim time, and its output
is the setpoint of the stiff position actuator in the MuJoCo face. The calibration CLI measures
the same two numbers (dead time, time constant) on real servos, so compensation code can be
tested against the sim and trusted on hardware.

Pure Python/numpy and deterministic: time only moves when the caller says so.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

from animaface.controller.profile import Servo

_EPS_S = 1e-9  # so a command sent exactly one dead time ago counts as arrived


@dataclass
class ServoDynamics:
    """Dead time → first-order lag (time constant) → slew limit, stepped at a fixed dt.

    `plant_lag_s` is the lag that whatever follows this model adds on its own (the MuJoCo
    actuator's tracking lag); it is taken off the dead time so that the joint as a whole shows
    the profile's dead time. Commands must arrive in time order.
    """

    dead_time_s: float
    time_constant_s: float
    max_speed_dps: float
    dt_s: float
    position_deg: float = 0.0
    plant_lag_s: float = 0.0
    _goal_deg: float = field(init=False)
    _active_deg: float = field(init=False)
    _pending: deque[tuple[float, float]] = field(init=False, default_factory=deque)
    _last_cmd_s: float = field(init=False, default=-math.inf)
    _alpha: float = field(init=False)
    _max_step_deg: float = field(init=False)

    def __post_init__(self) -> None:
        if self.dt_s <= 0.0:
            raise ValueError(f"dt_s must be positive, not {self.dt_s}")
        if self.dead_time_s < 0.0 or self.time_constant_s < 0.0 or self.max_speed_dps <= 0.0:
            raise ValueError("dead time and time constant must be >= 0 and max speed > 0")
        # Exact discretisation of a first-order lag for an input held over one step.
        tau = self.time_constant_s
        self._alpha = 1.0 if tau == 0.0 else -math.expm1(-self.dt_s / tau)
        self._max_step_deg = self.max_speed_dps * self.dt_s
        self._goal_deg = self._active_deg = self.position_deg

    @classmethod
    def from_servo(
        cls, servo: Servo, dt_s: float, *, start_deg: float | None = None, plant_lag_s: float = 0.0
    ) -> ServoDynamics:
        """Dynamics with a profile servo's latency and speed limit, at rest at start (or neutral)."""
        return cls(
            dead_time_s=servo.latency.dead_time_s,
            time_constant_s=servo.latency.time_constant_s,
            max_speed_dps=servo.max_speed_dps,
            dt_s=dt_s,
            position_deg=servo.neutral_deg if start_deg is None else start_deg,
            plant_lag_s=plant_lag_s,
        )

    @property
    def delay_s(self) -> float:
        """The pure delay this model applies (dead time less the plant's own lag)."""
        return max(0.0, self.dead_time_s - self.plant_lag_s)

    @property
    def goal_deg(self) -> float:
        """The most recent command, whether or not it has arrived yet."""
        return self._goal_deg

    def command(self, t_s: float, target_deg: float) -> None:
        """A new goal sent at sim time t_s; it takes effect one dead time later."""
        if not math.isfinite(target_deg):
            raise ValueError(f"servo target must be finite, not {target_deg!r}")
        if t_s < self._last_cmd_s:
            raise ValueError(f"command at {t_s:.6f} s is older than the last one ({self._last_cmd_s:.6f} s)")
        self._last_cmd_s = t_s
        self._goal_deg = target_deg
        self._pending.append((t_s, target_deg))

    def step(self, t_s: float) -> float:
        """Advance one dt ending at t_s; returns the setpoint (degrees) for that instant."""
        arrived = t_s - self.delay_s + _EPS_S
        while self._pending and self._pending[0][0] <= arrived:
            self._active_deg = self._pending.popleft()[1]
        move = (self._active_deg - self.position_deg) * self._alpha
        limit = self._max_step_deg
        self.position_deg += min(max(move, -limit), limit)
        return self.position_deg

    def hold(self, t_s: float, position_deg: float) -> None:
        """Forget pending commands and rest at position_deg (e.g. when torque comes back on)."""
        self._pending.clear()
        self.position_deg = self._goal_deg = self._active_deg = position_deg
        self._last_cmd_s = t_s
