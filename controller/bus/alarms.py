"""Status and hardware-error bits → named alarms, with what each means and what to do.

Dynamixel reports hardware trouble in two steps: bit 7 (Alert) of every status packet's error
byte says "read Hardware Error Status (70)", and that register's bits name the trouble. Feetech
puts the trouble bits straight into every status packet's error byte (and the Status register).
The low 7 bits of a Dynamixel status error are an instruction result, not an alarm.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType


@dataclass(frozen=True)
class Alarm:
    """One alarm bit: its name (what ServoState.alarms carries), meaning and fix."""

    bit: int
    name: str
    meaning: str
    action: str


DYNAMIXEL_ALERT_BIT = 0x80

DYNAMIXEL_HARDWARE_ALARMS: tuple[Alarm, ...] = (
    Alarm(0, "input_voltage", "supply voltage outside Min/Max Voltage Limit",
          "check the power supply and its cable; then reboot the servo"),
    Alarm(2, "overheating", "internal temperature above Temperature Limit",
          "let it cool, reduce load or duty; then reboot the servo"),
    Alarm(3, "motor_encoder", "the motor encoder is not working",
          "power-cycle; if it persists the servo needs repair"),
    Alarm(4, "electrical_shock", "electrical fault in the motor circuit",
          "check wiring and supply for shorts; power-cycle"),
    Alarm(5, "overload", "load beyond the servo's torque for too long",
          "free the mechanism, lower limits or speed; then reboot the servo"),
)

FEETECH_ALARMS: tuple[Alarm, ...] = (
    Alarm(0, "input_voltage", "supply voltage outside the voltage limits",
          "check the power supply and its cable"),
    Alarm(1, "encoder", "the magnetic angle sensor reads badly",
          "power-cycle; if it persists the servo needs repair"),
    Alarm(2, "overheating", "temperature above Max Temperature Limit",
          "let it cool, reduce load or duty; re-enable torque"),
    Alarm(3, "overcurrent", "motor current above Protection Current",
          "free the mechanism, check for a stall; re-enable torque"),
    Alarm(5, "overload", "load above Overload Torque for Protection Time",
          "free the mechanism, lower limits or speed; re-enable torque"),
)

DYNAMIXEL_RESULT_ERRORS: Mapping[int, str] = MappingProxyType({
    1: "result_fail",
    2: "instruction_error",
    3: "crc_error",
    4: "data_range_error",
    5: "data_length_error",
    6: "data_limit_error",
    7: "access_error",
})

ALARMS_BY_NAME: Mapping[str, Alarm] = MappingProxyType(
    {a.name: a for a in DYNAMIXEL_HARDWARE_ALARMS + FEETECH_ALARMS})


def decode(bits: int, alarms: tuple[Alarm, ...]) -> tuple[str, ...]:
    """The names of the alarms whose bits are set, in bit order."""
    return tuple(a.name for a in alarms if bits & (1 << a.bit))


def encode(names: tuple[str, ...] | list[str], alarms: tuple[Alarm, ...]) -> int:
    """Alarm names → the bits that carry them (unknown names raise KeyError naming the known ones)."""
    by_name = {a.name: a for a in alarms}
    bits = 0
    for n in names:
        if n not in by_name:
            raise KeyError(f"unknown alarm {n!r}; use one of {', '.join(by_name)}")
        bits |= 1 << by_name[n].bit
    return bits


def dynamixel_result(error: int) -> str | None:
    """The instruction-result name in a Dynamixel status error byte, or None when it succeeded."""
    return DYNAMIXEL_RESULT_ERRORS.get(error & 0x7F, f"error_{error & 0x7F}") if error & 0x7F else None
