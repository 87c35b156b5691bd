"""Servo control tables as data: one declarative table per model family, shared by driver and emulator.

The drivers read and write registers by name through these tables, and the emulator builds each
servo's memory from the same tables, so an address typo cannot hide (both sides would agree on
it) only if the tables themselves are right: they follow the vendors' e-manuals (ROBOTIS
X-series Protocol 2.0 control tables; Feetech SMS/STS and SCS memory tables).

Byte order: Dynamixel and Feetech STS store multi-byte registers little-endian, Feetech SCS
big-endian. Signed registers are two's complement on Dynamixel; Feetech uses sign-magnitude with
the sign in a model-specific bit (STS position bit 15, homing offset bit 11, load bit 10).
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Literal

Access = Literal["R", "RW"]
Area = Literal["EEPROM", "RAM"]
Family = Literal["dynamixel", "sts", "scs"]
ByteOrder = Literal["little", "big"]


def normalize(name: str) -> str:
    """Register names are matched case-insensitively, with spaces and dashes as underscores."""
    return name.strip().lower().replace(" ", "_").replace("-", "_")


@dataclass(frozen=True)
class Register:
    """One control-table item: where it lives, how wide, how it is encoded, who may write it."""

    name: str
    address: int
    size: int
    access: Access
    area: Area
    default: int = 0
    signed: bool = False  # two's complement (Dynamixel)
    sign_bit: int | None = None  # sign-magnitude sign bit (Feetech)
    lo: int | None = None  # writable range, raw units, when the manual gives one
    hi: int | None = None
    unit: str = ""

    @property
    def end(self) -> int:
        """One past the last byte."""
        return self.address + self.size

    def in_range(self, value: int) -> bool:
        """Whether `value` may be written (range of the manual, and what the encoding can hold)."""
        if self.lo is not None and value < self.lo:
            return False
        if self.hi is not None and value > self.hi:
            return False
        bits = 8 * self.size
        if self.sign_bit is not None:
            return abs(value) < (1 << self.sign_bit)
        if self.signed:
            return -(1 << (bits - 1)) <= value < (1 << (bits - 1))
        return 0 <= value < (1 << bits)


@dataclass(frozen=True)
class ControlTable:
    """A model family's registers plus the byte order that turns values into memory bytes."""

    family: Family
    byteorder: ByteOrder
    size: int  # bytes of memory the emulator allocates
    registers: tuple[Register, ...]
    _by_name: Mapping[str, Register] = field(init=False, repr=False, compare=False)
    _owner: tuple[Register | None, ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        by_name = {normalize(r.name): r for r in self.registers}
        if len(by_name) != len(self.registers):
            raise ValueError(f"{self.family}: duplicate register names")
        owner: list[Register | None] = [None] * self.size
        for r in self.registers:
            if r.end > self.size or any(owner[a] is not None for a in range(r.address, r.end)):
                raise ValueError(f"{self.family}: register {r.name} overlaps another or the table's end")
            owner[r.address:r.end] = [r] * r.size
        object.__setattr__(self, "_by_name", MappingProxyType(by_name))
        object.__setattr__(self, "_owner", tuple(owner))

    def __contains__(self, name: object) -> bool:
        return isinstance(name, str) and normalize(name) in self._by_name

    def __getitem__(self, name: str) -> Register:
        try:
            return self._by_name[normalize(name)]
        except KeyError:
            close = difflib.get_close_matches(normalize(name), list(self._by_name), n=3)
            hint = f"; did you mean {', '.join(close)}?" if close else ""
            raise KeyError(f"no register {name!r} in the {self.family} control table{hint}") from None

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(r.name for r in self.registers)

    def overlapping(self, address: int, length: int) -> tuple[Register, ...]:
        """Registers that share at least one byte with [address, address + length)."""
        found: list[Register] = []
        for a in range(max(0, address), min(address + length, self.size)):
            r = self._owner[a]
            if r is not None and (not found or found[-1] is not r):
                found.append(r)
        return tuple(found)

    def encode(self, reg: Register, value: int) -> bytes:
        """A raw value as the bytes the servo stores (sign handling and byte order applied)."""
        value = int(value)
        if reg.sign_bit is not None:
            raw = (-value) | (1 << reg.sign_bit) if value < 0 else value
        elif reg.signed:
            raw = value & ((1 << (8 * reg.size)) - 1)
        else:
            raw = value
        return raw.to_bytes(reg.size, self.byteorder)

    def decode(self, reg: Register, data: bytes | bytearray | Iterable[int]) -> int:
        """Memory bytes of one register → its raw value (signed where the register is)."""
        raw = int.from_bytes(bytes(data), self.byteorder)
        if reg.sign_bit is not None:
            bit = 1 << reg.sign_bit
            return -(raw & ~bit) if raw & bit else raw
        if reg.signed and raw & (1 << (8 * reg.size - 1)):
            return raw - (1 << (8 * reg.size))
        return raw

    def span(self, names: Iterable[str]) -> tuple[int, int]:
        """(start address, length) of the contiguous block that holds the named registers."""
        regs = [self[n] for n in names]
        start = min(r.address for r in regs)
        return start, max(r.end for r in regs) - start

    def decode_at(self, block_start: int, data: bytes, name: str) -> int:
        """One register's value out of a block of memory read from `block_start` (`span`)."""
        r = self[name]
        return self.decode(r, data[r.address - block_start:r.end - block_start])

    def memory_defaults(self) -> bytearray:
        """Power-on memory image: every register at its default."""
        mem = bytearray(self.size)
        for r in self.registers:
            mem[r.address:r.end] = self.encode(r, r.default)
        return mem


@dataclass(frozen=True)
class ServoModel:
    """Everything the driver and emulator need to know about one servo model."""

    name: str
    family: Family
    model_number: int
    table: ControlTable
    resolution: int  # position ticks across `range_deg`
    range_deg: float  # mechanical angle that `resolution` ticks span
    velocity_unit_dps: float  # one raw velocity unit in degrees per second
    baud_rates: Mapping[int, int] = field(compare=False)  # Baud Rate register value → bits per second
    max_velocity: int  # raw velocity used when no speed is commanded (no-load speed)
    load_register: str
    load_full_scale: float | str  # raw value meaning 100 % load, or the register that holds it
    nominal_voltage_dv: int  # emulator's Present Voltage, 0.1 V units
    supports_sync_read: bool = True
    supports_fast_sync_read: bool = False
    lock_register: str | None = None  # Feetech EEPROM lock
    return_delay_unit_us: float = 2.0

    @property
    def protocol(self) -> Literal["2.0", "sts", "scs"]:
        return "2.0" if self.family == "dynamixel" else self.family

    @property
    def byteorder(self) -> ByteOrder:
        return self.table.byteorder

    @property
    def center_tick(self) -> int:
        """The tick in the middle of the range: joint zero before any homing offset."""
        return self.resolution // 2

    @property
    def deg_per_tick(self) -> float:
        return self.range_deg / self.resolution

    def baud_register_value(self, baud: int) -> int:
        """The Baud Rate register value for `baud` bits per second."""
        for value, bps in self.baud_rates.items():
            if bps == baud:
                return value
        raise ValueError(f"{self.name} cannot run at {baud} baud; it supports "
                         f"{', '.join(str(b) for b in sorted(self.baud_rates.values()))}")


FACTORY_ID = 1
FACTORY_BAUD: Mapping[str, int] = MappingProxyType({"dynamixel": 57_600, "feetech": 1_000_000})
"""Where servos leave the factory, by bus kind: ID 1, Dynamixel X at 57 600 baud, Feetech at 1 Mbps."""


def _reg(name: str, address: int, size: int, access: Access, area: Area, default: int = 0, **kw: object) -> Register:
    return Register(name, address, size, access, area, default, **kw)  # type: ignore[arg-type]


# --- Dynamixel X series, Protocol 2.0 (emanual.robotis.com/docs/en/dxl/x/<model>/#control-table) ---

DYNAMIXEL_X_BAUD_RATES: Mapping[int, int] = MappingProxyType({
    0: 9_600, 1: 57_600, 2: 115_200, 3: 1_000_000, 4: 2_000_000, 5: 3_000_000, 6: 4_000_000,
})
DYNAMIXEL_X_BAUD_RATES_45M: Mapping[int, int] = MappingProxyType({**DYNAMIXEL_X_BAUD_RATES, 7: 4_500_000})


def _x_series(*, model_number: int, firmware: int, temperature_limit: int, max_voltage: int, min_voltage: int,
              velocity_limit: int, current_limit: int | None, gains: tuple[int, int, int, int, int],
              baud_max: int) -> ControlTable:
    """The X-series control table; models differ in defaults and in current sensing."""
    vel_i, vel_p, pos_d, pos_i, pos_p = gains
    regs = [
        # EEPROM: written only while Torque Enable is 0 (else the servo answers Access Error)
        _reg("model_number", 0, 2, "R", "EEPROM", model_number),
        _reg("model_information", 2, 4, "R", "EEPROM"),
        _reg("firmware_version", 6, 1, "R", "EEPROM", firmware),
        _reg("id", 7, 1, "RW", "EEPROM", 1, lo=0, hi=252),
        _reg("baud_rate", 8, 1, "RW", "EEPROM", 1, lo=0, hi=baud_max),
        _reg("return_delay_time", 9, 1, "RW", "EEPROM", 250, lo=0, hi=254, unit="2 µs"),
        _reg("drive_mode", 10, 1, "RW", "EEPROM", 0, lo=0, hi=13),
        _reg("operating_mode", 11, 1, "RW", "EEPROM", 3, lo=0, hi=16),
        _reg("secondary_id", 12, 1, "RW", "EEPROM", 255, lo=0, hi=255),
        _reg("protocol_type", 13, 1, "RW", "EEPROM", 2, lo=1, hi=2),
        _reg("homing_offset", 20, 4, "RW", "EEPROM", 0, signed=True, lo=-1_044_479, hi=1_044_479, unit="tick"),
        _reg("moving_threshold", 24, 4, "RW", "EEPROM", 10, lo=0, hi=1023, unit="0.229 rpm"),
        _reg("temperature_limit", 31, 1, "RW", "EEPROM", temperature_limit, lo=0, hi=100, unit="°C"),
        _reg("max_voltage_limit", 32, 2, "RW", "EEPROM", max_voltage, lo=min_voltage, hi=max_voltage, unit="0.1 V"),
        _reg("min_voltage_limit", 34, 2, "RW", "EEPROM", min_voltage, lo=min_voltage, hi=max_voltage, unit="0.1 V"),
        _reg("pwm_limit", 36, 2, "RW", "EEPROM", 885, lo=0, hi=885),
    ]
    if current_limit is not None:
        regs.append(_reg("current_limit", 38, 2, "RW", "EEPROM", current_limit, lo=0, hi=current_limit))
    regs += [
        _reg("acceleration_limit", 40, 4, "RW", "EEPROM", 32767, lo=0, hi=32767),
        _reg("velocity_limit", 44, 4, "RW", "EEPROM", velocity_limit, lo=0, hi=1023, unit="0.229 rpm"),
        _reg("max_position_limit", 48, 4, "RW", "EEPROM", 4095, lo=0, hi=4095, unit="tick"),
        _reg("min_position_limit", 52, 4, "RW", "EEPROM", 0, lo=0, hi=4095, unit="tick"),
        _reg("shutdown", 63, 1, "RW", "EEPROM", 52, lo=0, hi=255),
        # RAM: reset to defaults on power-up and reboot
        _reg("torque_enable", 64, 1, "RW", "RAM", 0, lo=0, hi=1),
        _reg("led", 65, 1, "RW", "RAM", 0, lo=0, hi=1),
        _reg("status_return_level", 68, 1, "RW", "RAM", 2, lo=0, hi=2),
        _reg("registered_instruction", 69, 1, "R", "RAM", 0),
        _reg("hardware_error_status", 70, 1, "R", "RAM", 0),
        _reg("velocity_i_gain", 76, 2, "RW", "RAM", vel_i, lo=0, hi=16383),
        _reg("velocity_p_gain", 78, 2, "RW", "RAM", vel_p, lo=0, hi=16383),
        _reg("position_d_gain", 80, 2, "RW", "RAM", pos_d, lo=0, hi=16383),
        _reg("position_i_gain", 82, 2, "RW", "RAM", pos_i, lo=0, hi=16383),
        _reg("position_p_gain", 84, 2, "RW", "RAM", pos_p, lo=0, hi=16383),
        _reg("feedforward_2nd_gain", 88, 2, "RW", "RAM", 0, lo=0, hi=16383),
        _reg("feedforward_1st_gain", 90, 2, "RW", "RAM", 0, lo=0, hi=16383),
        _reg("bus_watchdog", 98, 1, "RW", "RAM", 0, lo=0, hi=127, unit="20 ms"),
        _reg("goal_pwm", 100, 2, "RW", "RAM", 885, signed=True, lo=-885, hi=885),
    ]
    if current_limit is not None:
        regs.append(_reg("goal_current", 102, 2, "RW", "RAM", current_limit, signed=True,
                         lo=-current_limit, hi=current_limit))
    regs += [
        _reg("goal_velocity", 104, 4, "RW", "RAM", 0, signed=True, lo=-velocity_limit, hi=velocity_limit,
             unit="0.229 rpm"),
        _reg("profile_acceleration", 108, 4, "RW", "RAM", 0, lo=0, hi=32767, unit="214.577 rev/min²"),
        _reg("profile_velocity", 112, 4, "RW", "RAM", 0, lo=0, hi=32767, unit="0.229 rpm"),
        _reg("goal_position", 116, 4, "RW", "RAM", 2048, signed=True, unit="tick"),
        _reg("realtime_tick", 120, 2, "R", "RAM", 0, unit="ms"),
        _reg("moving", 122, 1, "R", "RAM", 0),
        _reg("moving_status", 123, 1, "R", "RAM", 0),
        _reg("present_pwm", 124, 2, "R", "RAM", 0, signed=True),
        (_reg("present_current", 126, 2, "R", "RAM", 0, signed=True) if current_limit is not None
         else _reg("present_load", 126, 2, "R", "RAM", 0, signed=True, unit="0.1 %")),
        _reg("present_velocity", 128, 4, "R", "RAM", 0, signed=True, unit="0.229 rpm"),
        _reg("present_position", 132, 4, "R", "RAM", 2048, signed=True, unit="tick"),
        _reg("velocity_trajectory", 136, 4, "R", "RAM", 0, signed=True),
        _reg("position_trajectory", 140, 4, "R", "RAM", 2048, signed=True),
        _reg("present_input_voltage", 144, 2, "R", "RAM", 0, unit="0.1 V"),
        _reg("present_temperature", 146, 1, "R", "RAM", 30, unit="°C"),
    ]
    return ControlTable("dynamixel", "little", 148, tuple(regs))


XL330_M288 = ServoModel(
    name="XL330-M288", family="dynamixel", model_number=1200,
    table=_x_series(model_number=1200, firmware=52, temperature_limit=70, max_voltage=70, min_voltage=35,
                    velocity_limit=445, current_limit=1750, gains=(1000, 100, 0, 0, 400), baud_max=6),
    resolution=4096, range_deg=360.0, velocity_unit_dps=0.229 * 6.0, baud_rates=DYNAMIXEL_X_BAUD_RATES,
    max_velocity=445, load_register="present_current", load_full_scale="current_limit",
    nominal_voltage_dv=50, supports_fast_sync_read=True,
)
XL430_W250 = ServoModel(
    name="XL430-W250", family="dynamixel", model_number=1060,
    table=_x_series(model_number=1060, firmware=46, temperature_limit=72, max_voltage=140, min_voltage=60,
                    velocity_limit=265, current_limit=None, gains=(1920, 100, 4000, 0, 640), baud_max=7),
    resolution=4096, range_deg=360.0, velocity_unit_dps=0.229 * 6.0, baud_rates=DYNAMIXEL_X_BAUD_RATES_45M,
    max_velocity=265, load_register="present_load", load_full_scale=1000.0,
    nominal_voltage_dv=111, supports_fast_sync_read=True,
)
XM430_W350 = ServoModel(
    name="XM430-W350", family="dynamixel", model_number=1020,
    table=_x_series(model_number=1020, firmware=46, temperature_limit=80, max_voltage=160, min_voltage=95,
                    velocity_limit=200, current_limit=1193, gains=(1920, 100, 0, 0, 800), baud_max=7),
    resolution=4096, range_deg=360.0, velocity_unit_dps=0.229 * 6.0, baud_rates=DYNAMIXEL_X_BAUD_RATES_45M,
    max_velocity=200, load_register="present_current", load_full_scale="current_limit",
    nominal_voltage_dv=120, supports_fast_sync_read=True,
)


# The animaface PWM bridge (firmware/, docs/firmware.md): one hobby servo per PWM channel of an AVR
# board, answering as an X-series servo at the X addresses, plus the channel's pulse calibration
# (µs) and watchdog in gaps the X table leaves. Present Position is the firmware's own estimate.
PWM_BRIDGE = ServoModel(
    name="PWM-BRIDGE", family="dynamixel", model_number=0x5057,
    table=ControlTable("dynamixel", "little", 178, (
        _reg("model_number", 0, 2, "R", "EEPROM", 0x5057),
        _reg("firmware_version", 6, 1, "R", "EEPROM", 1),
        _reg("id", 7, 1, "RW", "EEPROM", 1, lo=0, hi=252),
        _reg("baud_rate", 8, 1, "RW", "EEPROM", 3, lo=0, hi=4),
        _reg("return_delay_time", 9, 1, "RW", "EEPROM", 0, lo=0, hi=254, unit="2 µs"),
        _reg("drive_mode", 10, 1, "RW", "EEPROM", 0, lo=0, hi=1),
        _reg("operating_mode", 11, 1, "RW", "EEPROM", 3, lo=3, hi=3),
        _reg("pulse_min_us", 14, 2, "RW", "EEPROM", 1000, lo=500, hi=2500, unit="µs"),
        _reg("pulse_max_us", 16, 2, "RW", "EEPROM", 2000, lo=500, hi=2500, unit="µs"),
        _reg("pulse_center_us", 18, 2, "RW", "EEPROM", 1500, lo=500, hi=2500, unit="µs"),
        _reg("homing_offset", 20, 4, "RW", "EEPROM", 0, signed=True, lo=-1_044_479, hi=1_044_479, unit="tick"),
        _reg("moving_threshold", 24, 4, "RW", "EEPROM", 10, lo=0, hi=1023, unit="0.229 rpm"),
        _reg("pulse_per_90deg_us", 28, 2, "RW", "EEPROM", 1000, lo=100, hi=2000, unit="µs"),
        _reg("watchdog_action", 30, 1, "RW", "EEPROM", 1, lo=0, hi=1),  # 0 release, 1 neutral
        _reg("velocity_limit", 44, 4, "RW", "EEPROM", 437, lo=1, hi=1023, unit="0.229 rpm"),
        _reg("max_position_limit", 48, 4, "RW", "EEPROM", 4095, lo=0, hi=4095, unit="tick"),
        _reg("min_position_limit", 52, 4, "RW", "EEPROM", 0, lo=0, hi=4095, unit="tick"),
        _reg("neutral_position", 56, 2, "RW", "EEPROM", 2048, lo=0, hi=4095, unit="tick"),
        _reg("watchdog_timeout_ms", 58, 2, "RW", "EEPROM", 1000, lo=0, hi=60000, unit="ms"),
        _reg("estimate_time_constant_ms", 60, 2, "RW", "EEPROM", 30, lo=0, hi=5000, unit="ms"),
        _reg("pwm_channel", 62, 1, "R", "EEPROM", 0),
        _reg("torque_enable", 64, 1, "RW", "RAM", 0, lo=0, hi=1),
        _reg("status_return_level", 68, 1, "RW", "RAM", 2, lo=0, hi=2),
        _reg("hardware_error_status", 70, 1, "R", "RAM", 0),
        _reg("watchdog_status", 71, 1, "R", "RAM", 0),
        _reg("present_pulse_us", 86, 2, "R", "RAM", 0, unit="µs"),
        _reg("profile_velocity", 112, 4, "RW", "RAM", 0, lo=0, hi=32767, unit="0.229 rpm"),
        _reg("goal_position", 116, 4, "RW", "RAM", 2048, signed=True, unit="tick"),
        _reg("realtime_tick", 120, 2, "R", "RAM", 0, unit="ms"),
        _reg("moving", 122, 1, "R", "RAM", 0),
        _reg("moving_status", 123, 1, "R", "RAM", 0),
        _reg("present_load", 126, 2, "R", "RAM", 0, signed=True, unit="0.1 %"),
        _reg("present_velocity", 128, 4, "R", "RAM", 0, signed=True, unit="0.229 rpm"),
        _reg("present_position", 132, 4, "R", "RAM", 2048, signed=True, unit="tick"),
        _reg("velocity_trajectory", 136, 4, "R", "RAM", 0, signed=True),
        _reg("position_trajectory", 140, 4, "R", "RAM", 2048, signed=True),
        _reg("present_input_voltage", 144, 2, "R", "RAM", 0, unit="0.1 V"),
        _reg("present_temperature", 146, 1, "R", "RAM", 0, unit="°C"),
        # timed frames (docs/firmware.md "Timed frames"): a play time and a goal, written together
        _reg("timed_play_time", 148, 4, "RW", "RAM", 0, unit="µs"),
        _reg("timed_goal_position", 152, 4, "RW", "RAM", 0, signed=True, unit="tick"),
        _reg("board_clock_us", 156, 4, "R", "RAM", 0, unit="µs"),  # board-wide, from here to the end
        _reg("period_start_us", 160, 4, "R", "RAM", 0, unit="µs"),
        _reg("pwm_period_us", 164, 2, "R", "RAM", 20000, unit="µs"),
        _reg("frame_capacity", 166, 1, "R", "RAM", 16),
        _reg("frames_queued", 167, 1, "RW", "RAM", 0, lo=0, hi=0),
        _reg("frames_late", 168, 2, "R", "RAM", 0),
        _reg("frames_dropped", 170, 2, "R", "RAM", 0),
        # a standalone show in the board's flash (docs/firmware.md "Standalone shows"): 0 none,
        # 1 ready, 2 lead-in, 3 playing, 4 ending
        _reg("show_state", 172, 1, "R", "RAM", 0),
        _reg("show_rows", 174, 4, "R", "RAM", 0),
    )),
    resolution=4096, range_deg=360.0, velocity_unit_dps=0.229 * 6.0,
    baud_rates=MappingProxyType({k: v for k, v in DYNAMIXEL_X_BAUD_RATES.items() if k <= 4}),
    max_velocity=437, load_register="present_load", load_full_scale=1000.0, nominal_voltage_dv=0,
)

# --- Feetech (FT-SCS protocol). STS/SMS: little-endian, sign-magnitude; SCS: big-endian. ---

FEETECH_BAUD_RATES: Mapping[int, int] = MappingProxyType({
    0: 1_000_000, 1: 500_000, 2: 250_000, 3: 128_000, 4: 115_200, 5: 76_800, 6: 57_600, 7: 38_400,
})


def _feetech_common(model_number: int, max_position: int, max_temperature: int, max_voltage: int,
                    min_voltage: int, max_torque: int, p: int, d: int, unload: int) -> list[Register]:
    """Registers the STS and SCS memory tables share (addresses 0..27)."""
    return [
        _reg("firmware_major_version", 0, 1, "R", "EEPROM", 3),
        _reg("firmware_minor_version", 1, 1, "R", "EEPROM", 9),
        _reg("model_number", 3, 2, "R", "EEPROM", model_number),
        _reg("id", 5, 1, "RW", "EEPROM", 1, lo=0, hi=253),
        _reg("baud_rate", 6, 1, "RW", "EEPROM", 0, lo=0, hi=7),
        _reg("return_delay_time", 7, 1, "RW", "EEPROM", 0, lo=0, hi=254, unit="2 µs"),
        _reg("response_status_level", 8, 1, "RW", "EEPROM", 1, lo=0, hi=1),
        _reg("min_position_limit", 9, 2, "RW", "EEPROM", 0, lo=0, hi=max_position, unit="tick"),
        _reg("max_position_limit", 11, 2, "RW", "EEPROM", max_position, lo=0, hi=max_position, unit="tick"),
        _reg("max_temperature_limit", 13, 1, "RW", "EEPROM", max_temperature, lo=0, hi=100, unit="°C"),
        _reg("max_voltage_limit", 14, 1, "RW", "EEPROM", max_voltage, lo=0, hi=254, unit="0.1 V"),
        _reg("min_voltage_limit", 15, 1, "RW", "EEPROM", min_voltage, lo=0, hi=254, unit="0.1 V"),
        _reg("max_torque_limit", 16, 2, "RW", "EEPROM", max_torque, lo=0, hi=1000, unit="0.1 %"),
        _reg("phase", 18, 1, "RW", "EEPROM", 12),
        _reg("unloading_condition", 19, 1, "RW", "EEPROM", unload),
        _reg("led_alarm_condition", 20, 1, "RW", "EEPROM", unload | 1),
        _reg("p_coefficient", 21, 1, "RW", "EEPROM", p),
        _reg("d_coefficient", 22, 1, "RW", "EEPROM", d),
        _reg("i_coefficient", 23, 1, "RW", "EEPROM", 0),
        _reg("minimum_startup_force", 24, 2, "RW", "EEPROM", 16, lo=0, hi=1000),
        _reg("cw_dead_zone", 26, 1, "RW", "EEPROM", 1, lo=0, hi=32),
        _reg("ccw_dead_zone", 27, 1, "RW", "EEPROM", 1, lo=0, hi=32),
    ]


STS_TABLE = ControlTable("sts", "little", 87, tuple(_feetech_common(777, 4095, 70, 140, 40, 1000, 32, 32, 44) + [
    _reg("protection_current", 28, 2, "RW", "EEPROM", 500, lo=0, hi=511),
    _reg("angular_resolution", 30, 1, "RW", "EEPROM", 1, lo=1, hi=3),
    _reg("homing_offset", 31, 2, "RW", "EEPROM", 0, sign_bit=11, unit="tick"),  # ±2047
    _reg("operating_mode", 33, 1, "RW", "EEPROM", 0, lo=0, hi=3),
    _reg("protective_torque", 34, 1, "RW", "EEPROM", 20, lo=0, hi=100),
    _reg("protection_time", 35, 1, "RW", "EEPROM", 200, lo=0, hi=254),
    _reg("overload_torque", 36, 1, "RW", "EEPROM", 80, lo=0, hi=100),
    _reg("velocity_p_coefficient", 37, 1, "RW", "EEPROM", 10),
    _reg("over_current_protection_time", 38, 1, "RW", "EEPROM", 200),
    _reg("velocity_i_coefficient", 39, 1, "RW", "EEPROM", 200),
    # SRAM
    _reg("torque_enable", 40, 1, "RW", "RAM", 0, lo=0, hi=128),
    _reg("acceleration", 41, 1, "RW", "RAM", 0, lo=0, hi=254, unit="100 step/s²"),
    _reg("goal_position", 42, 2, "RW", "RAM", 2048, sign_bit=15, unit="tick"),
    _reg("goal_time", 44, 2, "RW", "RAM", 0, unit="ms"),
    _reg("goal_velocity", 46, 2, "RW", "RAM", 0, sign_bit=15, unit="step/s"),
    _reg("torque_limit", 48, 2, "RW", "RAM", 1000, lo=0, hi=1000, unit="0.1 %"),
    _reg("lock", 55, 1, "RW", "RAM", 0, lo=0, hi=1),
    _reg("present_position", 56, 2, "R", "RAM", 2048, sign_bit=15, unit="tick"),
    _reg("present_velocity", 58, 2, "R", "RAM", 0, sign_bit=15, unit="step/s"),
    _reg("present_load", 60, 2, "R", "RAM", 0, sign_bit=10, unit="0.1 %"),
    _reg("present_voltage", 62, 1, "R", "RAM", 0, unit="0.1 V"),
    _reg("present_temperature", 63, 1, "R", "RAM", 30, unit="°C"),
    _reg("async_write_flag", 64, 1, "R", "RAM", 0),
    _reg("status", 65, 1, "R", "RAM", 0),
    _reg("moving", 66, 1, "R", "RAM", 0),
    _reg("present_current", 69, 2, "R", "RAM", 0, sign_bit=15, unit="6.5 mA"),
]))


def _scs_table(model_number: int, max_voltage: int, min_voltage: int, max_torque: int) -> ControlTable:
    return ControlTable("scs", "big", 84, tuple(_feetech_common(model_number, 1023, 80, max_voltage, min_voltage,
                                                                max_torque, 15, 0, 37) + [
        _reg("protective_torque", 37, 1, "RW", "EEPROM", 20, lo=0, hi=100),
        _reg("protection_time", 38, 1, "RW", "EEPROM", 200, lo=0, hi=254),
        # SRAM
        _reg("torque_enable", 40, 1, "RW", "RAM", 0, lo=0, hi=1),
        _reg("goal_position", 42, 2, "RW", "RAM", 512, lo=0, hi=1023, unit="tick"),
        _reg("goal_time", 44, 2, "RW", "RAM", 0, unit="ms"),
        _reg("goal_velocity", 46, 2, "RW", "RAM", 0, lo=0, hi=1000, unit="step/s"),
        _reg("lock", 48, 1, "RW", "RAM", 0, lo=0, hi=1),
        _reg("present_position", 56, 2, "R", "RAM", 512, unit="tick"),
        _reg("present_velocity", 58, 2, "R", "RAM", 0, sign_bit=15, unit="step/s"),
        _reg("present_load", 60, 2, "R", "RAM", 0, sign_bit=10, unit="0.1 %"),
        _reg("present_voltage", 62, 1, "R", "RAM", 0, unit="0.1 V"),
        _reg("present_temperature", 63, 1, "R", "RAM", 30, unit="°C"),
        _reg("sync_write_flag", 64, 1, "R", "RAM", 0),
        _reg("status", 65, 1, "R", "RAM", 0),
        _reg("moving", 66, 1, "R", "RAM", 0),
    ]))


STS3215 = ServoModel(
    name="STS3215", family="sts", model_number=777, table=STS_TABLE,
    resolution=4096, range_deg=360.0, velocity_unit_dps=360.0 / 4096, baud_rates=FEETECH_BAUD_RATES,
    max_velocity=3400, load_register="present_load", load_full_scale=1000.0, nominal_voltage_dv=74,
    lock_register="lock",
)
# SCS models: position 0..1023 over the datasheet's working angle; no SYNC_READ on their firmware.
SCS0009 = ServoModel(
    name="SCS0009", family="scs", model_number=1284, table=_scs_table(1284, 90, 40, 1000),
    resolution=1024, range_deg=300.0, velocity_unit_dps=300.0 / 1024, baud_rates=FEETECH_BAUD_RATES,
    max_velocity=1000, load_register="present_load", load_full_scale=1000.0, nominal_voltage_dv=50,
    supports_sync_read=False, lock_register="lock",
)
# SCS15's Model Number (addresses 3-4) is not in the material we had; 1281 (0x0501) is a placeholder
# that the emulator and driver agree on. A real SCS15 that reads otherwise is still driven (with a warning).
SCS15 = ServoModel(
    name="SCS15", family="scs", model_number=1281, table=_scs_table(1281, 250, 50, 1000),
    resolution=1024, range_deg=200.0, velocity_unit_dps=200.0 / 1024, baud_rates=FEETECH_BAUD_RATES,
    max_velocity=1000, load_register="present_load", load_full_scale=1000.0, nominal_voltage_dv=74,
    supports_sync_read=False, lock_register="lock",
)

MODELS: Mapping[str, ServoModel] = MappingProxyType({m.name: m for m in (
    XL330_M288, XL430_W250, XM430_W350, PWM_BRIDGE, STS3215, SCS0009, SCS15)})


def model(name: str) -> ServoModel:
    """The model called `name` (case-insensitive), or a KeyError that lists the known ones."""
    for key, m in MODELS.items():
        if key.lower() == name.strip().lower():
            return m
    raise KeyError(f"unknown servo model {name!r}; known models: {', '.join(MODELS)}")


def models_of(family: Family | Iterable[Family]) -> tuple[ServoModel, ...]:
    """Models of one family (or of several)."""
    fams = {family} if isinstance(family, str) else set(family)
    return tuple(m for m in MODELS.values() if m.family in fams)


def model_by_number(family: Family | Iterable[Family], number: int) -> ServoModel | None:
    """The model whose Model Number register reads `number`, among `family`'s models."""
    for m in models_of(family):
        if m.model_number == number:
            return m
    return None
