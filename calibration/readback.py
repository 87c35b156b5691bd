"""What the servos hold against what the profile says: the basis of verify and of refusing a profile.

Calibration leaves a fingerprint in each servo's EEPROM: its Homing Offset register and its
Min/Max Position Limits (the calibrated range in ticks). A servo whose fingerprint is another
profile servo's has been swapped with it (IDs exchanged, or servos moved between linkages);
one whose fingerprint matches nobody was replaced or reset; one that reads a position far
outside its calibrated range is not on the joint the profile thinks it is. Every finding names
the servo and says what to do.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Literal

from animaface.controller.profile import HeadProfile, Servo
from animaface.controller.bus.serial_bus import SerialBus
from animaface.controller.bus.tables import ServoModel
from animaface.controller.bus.tables import model as lookup_model
from animaface.controller.bus.units import AngleMap
from animaface.controller.errors import BusError, ProfileError

log = logging.getLogger(__name__)

POSITION_TOLERANCE_DEG = 5.0  # how far outside its range a limp joint may read before it is suspect
DRIVE_MODE_REVERSE_BIT = 0x01  # Dynamixel Drive Mode bit 0: reverse; direction is applied in software

Severity = Literal["error", "warning"]


@dataclass(frozen=True)
class Reading:
    """One servo's calibration registers and position, raw, as read from the bus."""

    name: str
    id: int
    model_number: int
    homing_offset: int | None  # None: the model has no Homing Offset register (SCS)
    min_limit: int
    max_limit: int
    drive_mode: int | None
    return_delay: int
    position: int

    @property
    def fingerprint(self) -> tuple[int | None, int, int]:
        return (self.homing_offset, self.min_limit, self.max_limit)


@dataclass(frozen=True)
class Finding:
    """Something off on one servo, and the fix."""

    servo: str
    problem: str
    fix: str
    severity: Severity = "error"
    identity: bool = False  # the servo is not the one the profile describes (swapped, replaced)

    def line(self) -> str:
        return f"{self.servo}: {self.problem}; {self.fix}"


def expected_limits(servo: Servo, model: ServoModel) -> tuple[int, int]:
    """The Min/Max Position Limit ticks the profile's range implies (what calibration writes)."""
    return AngleMap.for_servo(servo, model).tick_range(servo.min_deg, servo.max_deg)


def expected_fingerprint(servo: Servo) -> tuple[int | None, int, int]:
    m = lookup_model(servo.model)
    lo, hi = expected_limits(servo, m)
    return (servo.eeprom_homing_offset if "homing_offset" in m.table else None, lo, hi)


def read_servo(bus: SerialBus, name: str) -> Reading:
    """Read one servo's calibration registers (raises BusError if it does not answer)."""
    m = lookup_model(bus.profile.servo(name).model)
    t = m.table
    return Reading(
        name=name,
        id=bus.profile.servo(name).id,
        model_number=bus.read(name, "model_number"),
        homing_offset=bus.read(name, "homing_offset") if "homing_offset" in t else None,
        min_limit=bus.read(name, "min_position_limit"),
        max_limit=bus.read(name, "max_position_limit"),
        drive_mode=bus.read(name, "drive_mode") if "drive_mode" in t else None,
        return_delay=bus.read(name, "return_delay_time"),
        position=bus.read(name, "present_position"),
    )


def read_all(bus: SerialBus, names: Iterable[str] | None = None, head: str = "HEAD.yaml") -> tuple[dict[str, Reading], list[Finding]]:
    """Readings of every servo that answers, and a finding for each that does not."""
    readings: dict[str, Reading] = {}
    missing: list[Finding] = []
    for name in names if names is not None else bus.servo_names:
        try:
            readings[name] = read_servo(bus, name)
        except BusError as err:
            missing.append(Finding(name, f"does not answer ({err})",
                                   f"check its cable and power, or set it up: `animaface calibrate setup --head {head} --servo {name}`"))
    return readings, missing


def _deg(servo: Servo, ticks: int) -> float:
    return AngleMap.for_servo(servo, lookup_model(servo.model)).to_degrees(ticks)


def compare(profile: HeadProfile, readings: dict[str, Reading], *, check_position: bool = True,
            head: str = "HEAD.yaml") -> list[Finding]:
    """Findings for every way the readings disagree with the profile (empty: they agree); the fixes
    are commands for the profile file `head`."""
    findings: list[Finding] = []
    prints = {s.name: expected_fingerprint(s) for s in profile.servos}
    for name, r in readings.items():
        servo = profile.servo(name)
        m = lookup_model(servo.model)
        if r.model_number != m.model_number:
            findings.append(Finding(name, f"ID {r.id} answers with model number {r.model_number}, not {m.model_number} "
                                    f"({m.name})", "connect the right servo or fix its model in the profile",
                                    identity=True))
            continue
        lo, hi = expected_limits(servo, m)
        swapped = False
        if not _same_fingerprint(prints[name], r.fingerprint):
            # whose calibration does it carry, if anyone's?
            owner = [n for n, fp in prints.items() if n != name and _same_fingerprint(fp, r.fingerprint)]
            if owner:
                swapped = True
                other = profile.servo(owner[0])
                back = readings.get(owner[0])
                pair = back is not None and _same_fingerprint(prints[name], back.fingerprint)
                findings.append(Finding(
                    name,
                    f"ID {r.id} holds the calibration of {owner[0]} (ID {other.id})"
                    + (f", and ID {other.id} holds {name}'s: the two servos were swapped" if pair else ""),
                    f"swap the servos back, or give them each other's IDs with `animaface calibrate setup --head {head}`; "
                    f"if the head was rebuilt on purpose, recalibrate both with `animaface calibrate range --head {head} "
                    f"--servo {name} --servo {owner[0]}`", identity=True))
        if not swapped:
            if servo.eeprom_homing_offset is not None and r.homing_offset is not None \
                    and r.homing_offset != servo.eeprom_homing_offset:
                findings.append(Finding(name, f"Homing Offset register reads {r.homing_offset}, the profile says "
                                        f"{servo.eeprom_homing_offset}",
                                        f"write the profile's calibration back with `animaface calibrate apply --head {head} "
                                        f"--servo {name}`, or recalibrate with `animaface calibrate range --head {head} --servo {name}` "
                                        "(a replaced or reset servo)", identity=True))
            if (r.min_limit, r.max_limit) != (lo, hi):
                findings.append(Finding(name, f"position limits in EEPROM are {r.min_limit}..{r.max_limit} ticks, the "
                                        f"profile's range {servo.min_deg:g}..{servo.max_deg:g}° needs {lo}..{hi}",
                                        f"`animaface calibrate apply --head {head} --servo {name}` writes the profile's limits "
                                        f"(or `animaface calibrate range --head {head} --servo {name}` to measure again)"))
        if r.drive_mode is not None and r.drive_mode & DRIVE_MODE_REVERSE_BIT:
            findings.append(Finding(name, "Drive Mode has the reverse bit set, but direction is applied in software "
                                    "(profile direction)", f"`animaface calibrate apply --head {head} --servo {name}` clears it"))
        if r.return_delay != 0:
            findings.append(Finding(name, f"Return Delay Time is {r.return_delay} (×2 µs per answer)",
                                    f"`animaface calibrate setup --head {head} --servo {name}` sets it to 0", severity="warning"))
        if check_position and not swapped:
            deg = _deg(servo, r.position)
            if not servo.min_deg - POSITION_TOLERANCE_DEG <= deg <= servo.max_deg + POSITION_TOLERANCE_DEG:
                fits = [s.name for s in profile.servos if s.name != name
                        and s.min_deg <= _deg(s, r.position) <= s.max_deg]
                hint = f" (the reading would fit {', '.join(fits)})" if fits else ""
                findings.append(Finding(name, f"reads {deg:+.1f}°, outside its calibrated {servo.min_deg:g}..{servo.max_deg:g}°"
                                        f"{hint}: it is not on the joint the profile describes, or its horn slipped",
                                        f"check which servo drives the {name} linkage; recalibrate with `animaface "
                                        f"calibrate range --head {head} --servo {name}`", identity=True))
    return findings


def _same_fingerprint(a: tuple[int | None, int, int], b: tuple[int | None, int, int]) -> bool:
    """Fingerprints match where both are known (no homing offset on SCS, or none recorded)."""
    if a[1:] != b[1:]:
        return False
    return a[0] is None or b[0] is None or a[0] == b[0]


def refuse_if_disagrees(profile: HeadProfile, bus: SerialBus, names: Sequence[str] | None = None,
                        source: str | None = None) -> None:
    """Raise ProfileError when the servos on the bus are not the ones this profile was calibrated
    on (swapped, replaced, reset or not on their joint): driving them with it would be unsafe."""
    readings, missing = read_all(bus, names, head=source or "HEAD.yaml")
    bad = [f for f in compare(profile, readings, head=source or "HEAD.yaml") if f.identity] + missing
    if bad:
        where = source or profile.name
        lines = "\n".join(f"  {f.line()}" for f in bad)
        raise ProfileError(f"{where}: the servos on {bus.port_name} do not match this profile, so it is not used:\n"
                           f"{lines}")

