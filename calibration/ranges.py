"""Range of motion: record each joint's safe range by hand, then centre it in the encoder's turn.

How calibration uses the servo's registers (and why the drivers stay simple):

* **Homing Offset register** (Dynamixel: Present = encoder + offset; Feetech STS: Present =
  encoder − offset, sign-magnitude with the sign in bit 11, so ±2047) is set so that the joint's
  neutral reads at the middle of the turn (tick 2048 of 4096), or, for a range too wide for that,
  so that the range's middle does. Either way the whole range is read without crossing the
  encoder's wrap from 4095 to 0, so Min/Max Position Limits can hold it and ticks never jump.
  The value written is kept in the profile as `eeprom_homing_offset` for verify.
* **profile `homing_offset`** (software, applied by the drivers) takes what the register could
  not: the tick between ±2047 and ±2048 on Feetech, the whole offset on SCS (no register), and
  the neutral's distance from the middle when the range was centred instead. With it, joint
  degrees are 0 at neutral.
* **Drive Mode** (Dynamixel) is cleared: direction stays the profile's `direction`, in software.
* **Min/Max Position Limit** get the calibrated range in ticks (exactly the ticks the driver may
  command), and are read back.

Recording unwraps the readings (a step of more than half a turn between two readings is a wrap),
so a linkage assembled across the wrap is measured correctly before the offset moves it away.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

from animaface.controller.profile import HeadProfile, parse_profile
from animaface.calibration.readback import DRIVE_MODE_REVERSE_BIT
from animaface.controller.bus.serial_bus import SerialBus
from animaface.controller.bus.tables import ServoModel
from animaface.controller.bus.tables import model as lookup_model
from animaface.controller.bus.units import AngleMap
from animaface.controller.errors import AnimafaceError, BusError

log = logging.getLogger(__name__)

EDGE_MARGIN_TICKS = 16  # keep the range this far from the ends of the turn
DEFAULT_MARGIN_DEG = 1.0  # stay this far inside the recorded extremes
MIN_SPAN_DEG = 2.0


class RangeError(AnimafaceError):
    """A recorded range that cannot be used (too small, a whole turn, …), with what to do."""


@dataclass
class Track:
    """One servo's readings while it is moved by hand, unwrapped across the encoder's wrap."""

    resolution: int
    wraps: bool = True  # False for potentiometer servos (SCS), which cannot wrap
    first: float | None = None
    last_tick: int | None = None
    turns: int = 0
    lo: float = math.inf
    hi: float = -math.inf
    current: float = math.nan
    samples: int = 0

    def update(self, tick: int) -> float:
        """Add a Present Position reading; returns it unwrapped."""
        if self.last_tick is not None and self.wraps:
            step = tick - self.last_tick
            if step > self.resolution / 2:
                self.turns -= 1
            elif step < -self.resolution / 2:
                self.turns += 1
        self.last_tick = tick
        value = float(tick + self.turns * self.resolution)
        if self.first is None:
            self.first = value
        self.current = value
        self.lo, self.hi = min(self.lo, value), max(self.hi, value)
        self.samples += 1
        return value


@dataclass(frozen=True)
class RangeSolution:
    """What range calibration writes for one servo."""

    name: str
    register_offset: int | None  # Homing Offset register value (None: the model has none)
    homing_offset: int  # profile (software) offset, ticks
    direction: int
    min_deg: float
    max_deg: float
    neutral_deg: float  # 0 (joint zero is the rest position) unless rest is within the margin of a stop
    limits: tuple[int, int]  # Min/Max Position Limit ticks
    span_deg: float  # recorded, before the margin
    centred_on: str  # "neutral" or "range"

    def describe(self) -> str:
        reg = "no register" if self.register_offset is None else f"register {self.register_offset:+d}"
        return (f"{self.name}: {self.min_deg:+.1f}..{self.max_deg:+.1f}° (recorded span {self.span_deg:.1f}°), "
                f"homing offset {reg}, software {self.homing_offset:+d}, limits {self.limits[0]}..{self.limits[1]}, "
                f"centred on the {self.centred_on}")


def register_sign(model: ServoModel) -> int:
    """+1: Present = encoder + register (Dynamixel); −1: Present = encoder − register (Feetech)."""
    return 1 if model.family == "dynamixel" else -1


def register_bound(model: ServoModel) -> int:
    """The largest |Homing Offset| this model stores: ±2047 on STS (bit 11 is the sign)."""
    reg = model.table["homing_offset"]
    if reg.sign_bit is not None:
        return (1 << reg.sign_bit) - 1
    return model.resolution // 2


def solve(name: str, track: Track, neutral: float, model: ServoModel, direction: int,
          margin_deg: float = DEFAULT_MARGIN_DEG) -> RangeSolution:
    """The register offset, software offset, limits and degrees for a recorded range.

    `track` holds the unwrapped readings taken with the register offset at 0, `neutral` the
    unwrapped reading at rest. The shift s (Present = unwrapped + s) puts neutral at the middle
    of the turn, or the range's middle when the range does not fit that way.
    """
    r, c = model.resolution, model.center_tick
    if track.samples == 0:
        raise RangeError(f"{name}: no readings were recorded; check the servo answers")
    lo, hi = track.lo, track.hi
    neutral = min(max(neutral, lo), hi)
    span_deg = (hi - lo) * model.deg_per_tick
    if hi - lo > r - 1 - 2 * EDGE_MARGIN_TICKS:
        raise RangeError(f"{name}: the recorded range covers {span_deg:.0f}°, nearly a whole turn; a joint's range "
                         "must leave room in the servo's turn. Record again, moving only to the safe stops")
    if span_deg < MIN_SPAN_DEG + 2 * margin_deg:
        raise RangeError(f"{name}: the joint moved only {span_deg:.1f}°; move it through its whole safe range "
                         "(torque is off) while recording")
    has_register = "homing_offset" in model.table
    want = c - neutral
    centred = "neutral"
    if lo + want < EDGE_MARGIN_TICKS or hi + want > r - 1 - EDGE_MARGIN_TICKS:
        want = c - (lo + hi) / 2
        centred = "range"
    if has_register:
        shift = int(round(want))
        shift = ((shift + r // 2) % r) - r // 2  # one turn's worth, in −r/2..r/2−1
        bound = register_bound(model)
        if abs(shift) > bound:  # STS: −2048 cannot be stored; 1 tick less of shift is the same turn
            shift = int(math.copysign(bound, shift))
        register = register_sign(model) * shift
        # Present Position of the recorded readings with this register: wrapped into one turn
        turns = math.floor((neutral + shift) / r)
        shift -= turns * r
    else:
        register, shift = None, 0
        if lo < EDGE_MARGIN_TICKS or hi > r - 1 - EDGE_MARGIN_TICKS:
            raise RangeError(f"{name}: the range reaches the end of the servo's travel (ticks {lo:.0f}..{hi:.0f} "
                             f"of 0..{r - 1}); re-mount the horn so the joint's range sits inside it")
    p_lo, p_hi, p_n = lo + shift, hi + shift, neutral + shift
    if p_lo < 0 or p_hi > r - 1:
        raise RangeError(f"{name}: the range does not fit in one turn after centring ({p_lo:.0f}..{p_hi:.0f}); "
                         "record again")
    software = int(round(p_n)) - c
    amap = AngleMap(model.deg_per_tick, c, software, direction)
    a, b = sorted((amap.to_degrees(p_lo), amap.to_degrees(p_hi)))
    a, b = round(a + margin_deg, 2), round(b - margin_deg, 2)
    # a joint that rests against a stop (a closed jaw) keeps its margin: neutral moves off the stop
    neutral_deg = min(max(0.0, a), b)
    limits = amap.tick_range(a, b)
    return RangeSolution(name, register, software, direction, a, b, neutral_deg, limits, round(span_deg, 2), centred)


# --- the bus side -------------------------------------------------------------------------------

def release_for_recording(bus: SerialBus, names: Iterable[str]) -> None:
    """Torque off, Homing Offset 0, Drive Mode normal, limits wide open: the encoder as it is."""
    chosen = list(names)
    bus.set_torque(False, tuple(chosen))
    for name in chosen:
        m = lookup_model(bus.profile.servo(name).model)
        t = m.table
        if "homing_offset" in t and bus.read(name, "homing_offset") != 0:
            bus.write(name, "homing_offset", 0)
        if "drive_mode" in t:
            mode = bus.read(name, "drive_mode")
            if mode & DRIVE_MODE_REVERSE_BIT:
                bus.write(name, "drive_mode", mode & ~DRIVE_MODE_REVERSE_BIT)
        lo_reg, hi_reg = t["min_position_limit"], t["max_position_limit"]
        full = (lo_reg.lo or 0, min(hi_reg.hi if hi_reg.hi is not None else m.resolution - 1, m.resolution - 1))
        if (bus.read(name, "min_position_limit"), bus.read(name, "max_position_limit")) != full:
            bus.write(name, "min_position_limit", full[0])
            bus.write(name, "max_position_limit", full[1])


def read_ticks(bus: SerialBus, names: Iterable[str]) -> dict[str, int]:
    """Present Position of each servo, raw ticks (servos that did not answer are left out)."""
    out: dict[str, int] = {}
    for name in names:
        try:
            out[name] = bus.read(name, "present_position")
        except BusError as err:
            log.warning("%s", err)
    return out


@dataclass
class Recorder:
    """Tracks of several servos, fed from the bus (the live table shows them)."""

    bus: SerialBus
    names: tuple[str, ...]
    tracks: dict[str, Track] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in self.names:
            m = lookup_model(self.bus.profile.servo(name).model)
            self.tracks[name] = Track(m.resolution, wraps=m.family != "scs")

    def poll(self) -> dict[str, int]:
        ticks = read_ticks(self.bus, self.names)
        for name, t in ticks.items():
            self.tracks[name].update(t)
        return ticks

    def span_deg(self, name: str) -> float:
        t = self.tracks[name]
        m = lookup_model(self.bus.profile.servo(name).model)
        return 0.0 if t.samples == 0 else (t.hi - t.lo) * m.deg_per_tick


def write_solution(bus: SerialBus, name: str, sol: RangeSolution) -> None:
    """Write one servo's homing offset and limits to its EEPROM and read them back."""
    m = lookup_model(bus.profile.servo(name).model)
    if sol.register_offset is not None:
        bus.write(name, "homing_offset", sol.register_offset)
    bus.write(name, "min_position_limit", sol.limits[0])
    bus.write(name, "max_position_limit", sol.limits[1])
    back = {"min_position_limit": bus.read(name, "min_position_limit"),
            "max_position_limit": bus.read(name, "max_position_limit")}
    if sol.register_offset is not None:
        back["homing_offset"] = bus.read(name, "homing_offset")
    want = {"min_position_limit": sol.limits[0], "max_position_limit": sol.limits[1],
            **({"homing_offset": sol.register_offset} if sol.register_offset is not None else {})}
    wrong = {k: (v, want[k]) for k, v in back.items() if v != want[k]}
    if wrong:
        raise BusError(f"servo {name!r} ({m.name}): read-back after writing its calibration differs: "
                       + ", ".join(f"{k} reads {v}, wrote {w}" for k, (v, w) in wrong.items())
                       + "; check power (EEPROM writes need a steady supply) and record again")


def apply_to_profile(profile: HeadProfile, solutions: Mapping[str, RangeSolution]) -> tuple[HeadProfile, list[str]]:
    """The profile with the new ranges; mapping curves clipped into them, stale poses dropped.

    Returns the profile and notes for the user (what had to change beyond the range itself).
    """
    notes: list[str] = []
    data = profile.model_dump(mode="json", exclude_none=True)
    for s in data["servos"]:
        sol = solutions.get(s["name"])
        if sol is None:
            continue
        s.update(min_deg=sol.min_deg, max_deg=sol.max_deg, neutral_deg=sol.neutral_deg, homing_offset=sol.homing_offset,
                 direction=sol.direction)
        if sol.register_offset is None:
            s.pop("eeprom_homing_offset", None)
        else:
            s["eeprom_homing_offset"] = sol.register_offset
        mapping = s.get("mapping")
        if mapping:
            # the curve is in degrees from neutral: clip it to what the new range leaves either side
            lo, hi = sol.min_deg - sol.neutral_deg, sol.max_deg - sol.neutral_deg
            clipped = [[x, min(max(y, lo), hi)] for x, y in mapping["curve"]]
            if clipped != [list(p) for p in mapping["curve"]]:
                notes.append(f"{s['name']}: its mapping curve reached outside the new range and was clipped; "
                             "record its poses with `animaface calibrate pose`")
            mapping["curve"] = clipped
    if data.get("poses"):
        changed = set(solutions)
        stale = sorted({n for angles in data["poses"].values() for n in angles} & changed)
        if stale:
            for angles in data["poses"].values():
                for n in stale:
                    angles.pop(n, None)
            data["poses"] = {k: v for k, v in data["poses"].items() if v} or None
            if data["poses"] is None:
                data.pop("poses")
            notes.append(f"poses of {', '.join(stale)} were dropped (their joint frame changed); record them again "
                         "with `animaface calibrate pose`")
    return parse_profile(data, profile.name), notes



def solution_from_profile(servo_name: str, profile: HeadProfile) -> RangeSolution:
    """The EEPROM calibration a saved profile implies for one servo (what `calibrate apply` writes)."""
    s = profile.servo(servo_name)
    m = lookup_model(s.model)
    lo, hi = AngleMap.for_servo(s, m).tick_range(s.min_deg, s.max_deg)
    register = s.eeprom_homing_offset if "homing_offset" in m.table else None
    return RangeSolution(s.name, register, s.homing_offset, s.direction, s.min_deg, s.max_deg, s.neutral_deg, (lo, hi),
                         s.max_deg - s.min_deg, "profile")


def write_profile_calibration(bus: SerialBus, profile: HeadProfile, names: Iterable[str] | None = None) -> list[str]:
    """Write the profile's calibration into the servos' EEPROM (homing offset, limits, Drive Mode
    normal, Return Delay 0) and read it back: the fix for a servo that was reset or replaced."""
    done: list[str] = []
    chosen = list(names) if names is not None else list(bus.servo_names)
    bus.set_torque(False, tuple(chosen))
    for name in chosen:
        sol = solution_from_profile(name, profile)
        t = lookup_model(profile.servo(name).model).table
        if "drive_mode" in t:
            mode = bus.read(name, "drive_mode")
            if mode & DRIVE_MODE_REVERSE_BIT:
                bus.write(name, "drive_mode", mode & ~DRIVE_MODE_REVERSE_BIT)
        if bus.read(name, "return_delay_time") != 0:
            bus.write(name, "return_delay_time", 0)
        write_solution(bus, name, sol)
        reg = "none" if sol.register_offset is None else f"{sol.register_offset:+d}"
        done.append(f"{name}: homing offset register {reg}, limits {sol.limits[0]}..{sol.limits[1]}")
    return done
