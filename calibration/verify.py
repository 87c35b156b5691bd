"""Verify: does the head on the bus match its profile, and does it move through its poses?

Two parts, both reported by servo name with the fix:

1. Registers (torque stays off): every servo answers at its ID and the head's baud rate with the
   profile's model; its EEPROM holds the calibrated Homing Offset and position limits; Drive
   Mode is normal; Return Delay Time is 0; nobody holds another servo's calibration (swapped);
   each limp joint reads inside its range.
2. Motion (only when part 1 found no error): torque on, then a slow, rate-limited move to
   neutral and through every recorded pose, checking that each servo gets where it was sent,
   without alarms or a stall; then back to neutral and torque off.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

from animaface.calibration.poses import NEUTRAL, pose_angles
from animaface.controller.profile import HeadProfile
from animaface.calibration.readback import Finding, compare, read_all
from animaface.controller.bus.serial_bus import SerialBus
from animaface.controller.errors import BusError

log = logging.getLogger(__name__)

DEFAULT_SPEED_DPS = 30.0  # gentle: a face can be touched while it does this
POSITION_TOLERANCE_DEG = 2.0
STALL_LOAD = 0.9  # fraction of the torque limit


@dataclass
class Report:
    """Everything verify found; ok when there is no error."""

    findings: list[Finding] = field(default_factory=list)
    poses_checked: list[str] = field(default_factory=list)

    @property
    def errors(self) -> list[Finding]:
        return [f for f in self.findings if f.severity == "error"]

    @property
    def ok(self) -> bool:
        return not self.errors


def check_registers(profile: HeadProfile, bus: SerialBus, head: str = "HEAD.yaml") -> list[Finding]:
    """Part 1: EEPROM and identity checks, torque untouched (fixes name the profile file `head`)."""
    readings, missing = read_all(bus, head=head)
    return missing + compare(profile, readings, head=head)


def _move(bus: SerialBus, start: dict[str, float], goal: dict[str, float], speed_dps: float,
          rate_hz: float = 50.0) -> None:
    """Rate-limited straight-line move in joint space (every servo arrives together)."""
    travel = max((abs(goal[n] - start[n]) for n in goal), default=0.0)
    steps = max(1, int(travel / speed_dps * rate_hz))
    for k in range(1, steps + 1):
        f = k / steps
        bus.sync_write_goal({n: start[n] + (goal[n] - start[n]) * f for n in goal})
        time.sleep(1.0 / rate_hz)


def _clamped(profile: HeadProfile, angles: dict[str, float]) -> dict[str, float]:
    return {n: min(max(v, profile.servo(n).min_deg), profile.servo(n).max_deg) for n, v in angles.items()}


def check_motion(profile: HeadProfile, bus: SerialBus, *, speed_dps: float = DEFAULT_SPEED_DPS,
                 hold_s: float = 0.3, tolerance_deg: float = POSITION_TOLERANCE_DEG,
                 poses: Iterable[str] | None = None, progress: Callable[[str], None] | None = None,
                 head: str = "HEAD.yaml") -> tuple[list[Finding], list[str]]:
    """Part 2: drive gently through the poses; findings for servos that do not follow."""
    findings: list[Finding] = []
    names = [NEUTRAL] + [p for p in (poses if poses is not None else (profile.poses or {})) if p != NEUTRAL]
    neutral = {s.name: s.neutral_deg for s in profile.servos}
    bus.set_torque(True)
    here = {n: s.position_deg for n, s in bus.sync_read_state().items()}
    here = _clamped(profile, {n: here.get(n, neutral[n]) for n in neutral})
    done: list[str] = []
    try:
        for pose in names:
            goal = _clamped(profile, neutral if pose == NEUTRAL else pose_angles(profile, pose))
            if progress:
                progress(f"moving to {pose}")
            _move(bus, here, goal, speed_dps)
            time.sleep(hold_s)
            state = bus.sync_read_state()
            for n, target in goal.items():
                st = state[n]
                if st.faulted:
                    findings.append(Finding(n, f"stopped answering while moving to {pose}",
                                            "check its cable and power"))
                elif abs(st.position_deg - target) > tolerance_deg:
                    findings.append(Finding(n, f"in pose {pose} it reads {st.position_deg:+.1f}°, sent {target:+.1f}°",
                                            "something blocks the joint, or its homing offset is off: check the linkage, "
                                            f"then `animaface calibrate range --head {head} --servo {n}`"))
                if st.alarms:
                    findings.append(Finding(n, f"alarm in pose {pose}: {', '.join(st.alarms)}",
                                            "see the alarm table in docs/hardware.md"))
                if abs(st.load) > STALL_LOAD:
                    findings.append(Finding(n, f"works at {abs(st.load):.0%} of its torque limit in pose {pose}",
                                            "the linkage binds or the pose presses into a stop; narrow the pose or range",
                                            severity="warning"))
            done.append(pose)
            here = goal
        _move(bus, here, neutral, speed_dps)
    finally:
        try:
            bus.safe_shutdown()
        except BusError as err:
            log.warning("verify: %s", err)
    return findings, done


def verify(profile: HeadProfile, bus: SerialBus, *, motion: bool = True, speed_dps: float = DEFAULT_SPEED_DPS,
           progress: Callable[[str], None] | None = None, head: str = "HEAD.yaml") -> Report:
    """Both parts; motion only runs when the registers are right (a swapped servo must not move)."""
    report = Report(check_registers(profile, bus, head))
    if motion and report.ok:
        found, done = check_motion(profile, bus, speed_dps=speed_dps, progress=progress, head=head)
        report.findings += found
        report.poses_checked = done
    return report
