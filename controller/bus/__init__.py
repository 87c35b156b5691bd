"""The servo buses: the seam (`base.Bus`), the control tables, and the serial drivers.

`open_bus` is the one place that picks the driver for a head profile's bus: every command that
opens a real bus (monitor, calibration, the benchmarks, playback) goes through it. The sim face
has no serial bus: its `SimBus` (sim/simbus.py) is opened by the sim layer.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from animaface.controller.errors import BusError

if TYPE_CHECKING:
    from animaface.controller.bus.serial_bus import SerialBus
    from animaface.controller.profile import HeadProfile

SERIAL_KINDS = ("dynamixel", "feetech")


def open_bus(profile: HeadProfile, port: str | None = None, *, connect: bool = True, **options: Any) -> SerialBus:
    """The driver for `profile`'s bus on `port` (default: the profile's `bus.port`), connected unless
    `connect` is False; `options` are the driver's (retries, latency_timer_ms, prepare, …)."""
    if profile.bus.kind == "dynamixel":
        from animaface.controller.bus.dynamixel import DynamixelBus as driver
    elif profile.bus.kind == "feetech":
        from animaface.controller.bus.feetech import FeetechBus as driver  # type: ignore[assignment]
    else:
        raise BusError(f"head {profile.name!r} has a {profile.bus.kind} bus, not a serial one; this needs a "
                       f"{' or '.join(SERIAL_KINDS)} head (the sim face is played by `animaface sim`)")
    bus = driver(profile, port=port, **options)
    if connect:
        bus.connect()
    return bus
