"""Joint degrees ↔ servo ticks, raw velocity/load/voltage ↔ physical units, and wire time.

Above the bus everything is joint degrees from the profile; only the drivers (and whoever links
the emulator to the sim) see ticks. The conversion is done in software from the profile, so the
servo's own Homing Offset and Drive Mode registers are left as calibration found them:

    ticks = center + homing_offset + direction · degrees / deg_per_tick

`center` is the middle of the position range (2048 of 4096, 512 of 1024), `homing_offset` the
profile's offset in ticks, `direction` ±1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from animaface.controller.profile import Servo
from animaface.controller.bus.tables import ServoModel

BITS_PER_BYTE = 10  # start + 8 data + stop on the UART


@dataclass(frozen=True)
class AngleMap:
    """One servo's mapping between joint degrees and position-register ticks."""

    deg_per_tick: float
    center: int
    homing_offset: int = 0
    direction: int = 1

    @classmethod
    def for_servo(cls, servo: Servo, model: ServoModel) -> AngleMap:
        """The map a profile's servo implies on its model."""
        return cls(model.deg_per_tick, model.center_tick, servo.homing_offset, servo.direction)

    def ticks_float(self, degrees: float) -> float:
        """Unrounded ticks for `degrees` (used to clamp to the interior of a range)."""
        return self.center + self.homing_offset + self.direction * degrees / self.deg_per_tick

    def to_ticks(self, degrees: float) -> int:
        """Joint degrees → nearest position tick."""
        return round(self.ticks_float(degrees))

    def to_degrees(self, ticks: float) -> float:
        """Position ticks → joint degrees."""
        return self.direction * (ticks - self.center - self.homing_offset) * self.deg_per_tick

    def tick_range(self, min_deg: float, max_deg: float) -> tuple[int, int]:
        """The widest integer tick interval whose every tick lies within [min_deg, max_deg]."""
        a, b = self.ticks_float(min_deg), self.ticks_float(max_deg)
        lo, hi = min(a, b), max(a, b)
        lo_i, hi_i = math.ceil(lo - 1e-9), math.floor(hi + 1e-9)
        if lo_i > hi_i:  # a range narrower than a tick: the nearest tick to its middle
            lo_i = hi_i = round((lo + hi) / 2)
        return lo_i, hi_i


def velocity_to_dps(raw: int, model: ServoModel, direction: int = 1) -> float:
    """Raw Present Velocity → joint degrees per second."""
    return direction * raw * model.velocity_unit_dps


def dps_to_velocity(dps: float, model: ServoModel) -> int:
    """A speed in degrees per second → raw velocity units (rounded up, at least 1, so 0 never means 'max')."""
    return max(1, math.ceil(abs(dps) / model.velocity_unit_dps - 1e-9))


def wire_time_s(n_bytes: int, baud: int) -> float:
    """Seconds a UART needs for `n_bytes` at `baud` (10 bits per byte)."""
    return n_bytes * BITS_PER_BYTE / baud
