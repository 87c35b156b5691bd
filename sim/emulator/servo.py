"""One emulated servo: control-table memory with the model's defaults, write rules, motion, faults.

Memory is the exact byte image the real servo keeps (the model's byte order and sign encodings),
so a READ answers with the same bytes a servo would. EEPROM items are also kept in a `flash`
copy that survives reboot and power cycle: Dynamixel saves every accepted EEPROM write; Feetech
saves only while its Lock register is 0 (with Lock 1 the value works until power-off).

Motion is deliberately simple: with torque on, Present Position moves toward Goal Position at
the commanded speed (Dynamixel Profile Velocity, Feetech Goal Velocity; 0 means the model's
no-load speed), in the register frame, from wall-clock time. A link (see server.Emulator.link)
can replace it with positions from a physics model.
"""

from __future__ import annotations

import logging
import math
import random
import time
from dataclasses import dataclass, field

from animaface.controller.bus.alarms import DYNAMIXEL_ALERT_BIT
from animaface.controller.bus.tables import Register, ServoModel, model as lookup_model

log = logging.getLogger(__name__)

# Dynamixel Protocol 2.0 instruction results (status error byte, low 7 bits)
RESULT_OK = 0
RESULT_FAIL = 1
INSTRUCTION_ERROR = 2
CRC_ERROR = 3
DATA_RANGE_ERROR = 4
DATA_LENGTH_ERROR = 5
DATA_LIMIT_ERROR = 6
ACCESS_ERROR = 7


@dataclass
class Faults:
    """Fault injection state of one servo; the counters count down as replies are produced."""

    drop: int = 0  # swallow this many replies
    corrupt: int = 0  # break the checksum/CRC of this many replies
    delay_s: float = 0.0  # answer this much later than the return delay says (every reply)
    silent: bool = False  # hear and obey instructions, never answer
    late_fraction: float = 0.0  # this share of replies comes up to late_max_s later still (at random)
    late_max_s: float = 0.0
    rng: random.Random = field(default_factory=lambda: random.Random(0), repr=False)

    def take_delay(self) -> float:
        """How much later than its return delay this reply goes out."""
        if self.late_fraction > 0 and self.rng.random() < self.late_fraction:
            return self.delay_s + self.rng.uniform(0.0, self.late_max_s)
        return self.delay_s

    def take_drop(self) -> bool:
        """Whether this reply is to be swallowed (counting it when so)."""
        if self.silent:
            return True
        if self.drop > 0:
            self.drop -= 1
            return True
        return False

    def take_corrupt(self) -> bool:
        """Whether this reply is to be corrupted (counting it when so)."""
        if self.corrupt > 0:
            self.corrupt -= 1
            return True
        return False


class EmulatedServo:
    """A servo's memory and behaviour, independent of the wire protocol that reaches it."""

    def __init__(self, model: ServoModel | str, servo_id: int, *, baud: int | None = None,
                 position: int | None = None, registers: dict[str, int] | None = None) -> None:
        """A servo as it powers up: `baud` in bits per second, `position` in ticks (default: middle),
        `registers` raw values by name (EEPROM ones as if saved, RAM ones as the starting state)."""
        self.model = lookup_model(model) if isinstance(model, str) else model
        self.table = self.model.table
        self._regs = {r.name: r for r in self.table.registers}  # exact names: the hot path skips normalising
        self._present = self.table["present_position"]
        self._velocity = self.table["present_velocity"]
        self._moving = self.table["moving"]
        self.clock = time.monotonic  # motion's time source, seconds (a test may set its own)
        self.faults = Faults()
        self.reboot_until = 0.0  # monotonic time before which the servo is rebooting (deaf)
        self.registered: tuple[int, bytes] | None = None  # REG_WRITE waiting for ACTION
        self.linked_position: float | None = None  # set by a link; overrides the motion model
        self.position_reads = 0  # READs that covered Present Position (a test's hand waits on them)
        self.mem = self.table.memory_defaults()
        self.set_register("id", servo_id)
        if baud is not None:
            self.set_register("baud_rate", self.model.baud_register_value(baud))
        for name, value in (registers or {}).items():
            self.set_register(name, value)
        self.flash = bytes(self.mem)  # EEPROM image that survives reboot
        start = self.model.center_tick if position is None else position
        self._pos = float(start)
        self._t = self.clock()
        self._power_on()
        for name, value in (registers or {}).items():  # RAM items too, as the state at start
            if self.table[name].area == "RAM":
                self.set_register(name, value)

    # --- identity -------------------------------------------------------------------------------
    @property
    def id(self) -> int:
        return self.get_register("id")

    @property
    def baud(self) -> int:
        """Bits per second this servo listens at (from its Baud Rate register)."""
        return self.model.baud_rates.get(self.get_register("baud_rate"), -1)

    @property
    def return_delay_s(self) -> float:
        return self.get_register("return_delay_time") * self.model.return_delay_unit_us * 1e-6

    @property
    def dynamixel(self) -> bool:
        return self.model.family == "dynamixel"

    def listening(self, now: float) -> bool:
        """False while rebooting."""
        return now >= self.reboot_until

    # --- raw register access (no protocol rules; for the control API and tests) ------------------
    def get_register(self, name: str) -> int:
        r = self._regs.get(name) or self.table[name]
        return self.table.decode(r, self.mem[r.address:r.end])

    def set_register(self, name: str, value: int) -> None:
        """Poke a register, bypassing access rules (test set-up, fault injection)."""
        self._poke(name, value)
        if name == "present_position":
            self._pos = float(value)

    def _poke(self, name: str, value: int) -> None:
        r = self._regs.get(name) or self.table[name]
        self.mem[r.address:r.end] = self.table.encode(r, value)

    # --- power, reboot, alarms -----------------------------------------------------------------
    def _power_on(self) -> None:
        """RAM back to defaults, EEPROM from flash; the shaft stays where it is."""
        mem = self.table.memory_defaults()
        for r in self.table.registers:
            if r.area == "EEPROM":
                mem[r.address:r.end] = self.flash[r.address:r.end]
        self.mem = mem
        self.registered = None
        pos = round(self._pos)
        self.set_register("present_position", pos)
        self.set_register("goal_position", pos)
        voltage = "present_input_voltage" if self.dynamixel else "present_voltage"
        self.set_register(voltage, self.model.nominal_voltage_dv)

    def reboot(self, duration_s: float = 0.0) -> None:
        """Restart: deaf for `duration_s`, then power-on state (alarms cleared, torque off)."""
        self.reboot_until = self.clock() + duration_s
        self._power_on()

    def raise_alarm(self, bits: int) -> None:
        """Set hardware error bits, as a real fault would; torque drops where the servo's policy says."""
        if self.dynamixel:
            self.set_register("hardware_error_status", self.get_register("hardware_error_status") | bits)
            if bits & self.get_register("shutdown"):
                self.set_register("torque_enable", 0)
        else:
            self.set_register("status", self.get_register("status") | bits)
            if bits & self.get_register("unloading_condition"):
                self.set_register("torque_enable", 0)

    def clear_alarm(self) -> None:
        """The fault condition went away. Feetech status bits follow the condition; a Dynamixel's
        Hardware Error Status stays latched (and torque locked off) until REBOOT or power cycle."""
        if not self.dynamixel:
            self.set_register("status", 0)

    @property
    def alarm_bits(self) -> int:
        return self.get_register("hardware_error_status" if self.dynamixel else "status")

    def status_error(self) -> int:
        """Error byte of a status packet before any instruction result is added."""
        if self.dynamixel:
            return DYNAMIXEL_ALERT_BIT if self.alarm_bits else 0
        return self.alarm_bits & 0x7F

    def answers(self, instruction_kind: str) -> bool:
        """Whether Status Return Level lets this servo answer `ping`, `read` or `other`."""
        if self.dynamixel:
            level = self.get_register("status_return_level")
            return {"ping": True, "read": level >= 1}.get(instruction_kind, level >= 2)
        level = self.get_register("response_status_level")
        return instruction_kind in ("ping", "read") or level >= 1

    # --- protocol-level reads and writes --------------------------------------------------------
    def read(self, address: int, length: int) -> tuple[int, bytes]:
        """(result, bytes) of a READ; result is a Dynamixel error number (0 on Feetech)."""
        self.advance()
        if address < 0 or length < 0 or address + length > self.table.size:
            return (ACCESS_ERROR if self.dynamixel else RESULT_OK), bytes(length)
        if address < self._present.address + self._present.size and self._present.address < address + length:
            self.position_reads += 1
        return RESULT_OK, bytes(self.mem[address:address + length])

    def check_write(self, address: int, data: bytes) -> int:
        """The Dynamixel result a WRITE of `data` at `address` would get (0 when accepted)."""
        if not self.dynamixel:
            return RESULT_OK
        regs = self.table.overlapping(address, len(data))
        if not regs or address + len(data) > self.table.size:
            return ACCESS_ERROR
        torque = self.get_register("torque_enable")
        for r in regs:
            if r.address < address or r.end > address + len(data):
                return DATA_LENGTH_ERROR
            if r.access == "R":
                return ACCESS_ERROR
            if r.area == "EEPROM" and torque:
                return ACCESS_ERROR
            value = self.table.decode(r, data[r.address - address:r.end - address])
            if not r.in_range(value):
                return DATA_RANGE_ERROR
            if r.name == "goal_position" and self.get_register("operating_mode") == 3:
                if not self.get_register("min_position_limit") <= value <= self.get_register("max_position_limit"):
                    return DATA_LIMIT_ERROR
            if r.name == "torque_enable" and value and self.alarm_bits & self.get_register("shutdown"):
                return RESULT_FAIL  # after a shutdown only a reboot re-enables torque
        return RESULT_OK

    def write(self, address: int, data: bytes) -> int:
        """Apply a WRITE as the servo would; returns the Dynamixel result (0 on Feetech)."""
        result = self.check_write(address, data)
        if result != RESULT_OK:
            return result
        self.advance()
        regs = self.table.overlapping(address, len(data))
        old = {r.name: self.get_register(r.name) for r in regs}
        locked = (not self.dynamixel) and self.get_register(self.model.lock_register or "lock") != 0
        flash = bytearray(self.flash)
        for r in regs:
            lo, hi = max(r.address, address), min(r.end, address + len(data))
            if r.access == "R":
                continue  # Feetech ignores writes to read-only bytes
            self.mem[lo:hi] = data[lo - address:hi - address]
            if r.area == "EEPROM" and not locked:
                flash[lo:hi] = data[lo - address:hi - address]
        self.flash = bytes(flash)
        for r in regs:
            self._after_write(r, old[r.name])
        return RESULT_OK

    def _after_write(self, r: Register, old: int) -> None:
        """Side effects of a register changing."""
        new = self.get_register(r.name)
        if r.name == "torque_enable" and new and not old:
            self.set_register("goal_position", round(self._pos))  # no jump when torque comes on
        elif r.name == "homing_offset" and new != old:
            shift = (new - old) if self.dynamixel else -(new - old)
            self._pos += shift
            self._poke("present_position", round(self._pos))
        elif r.name == "baud_rate" and new != old:
            log.info("servo %d now at %s baud", self.id, self.model.baud_rates.get(new, "?"))

    # --- motion ---------------------------------------------------------------------------------
    def speed_ticks_per_s(self) -> float:
        reg = "profile_velocity" if self.dynamixel else "goal_velocity"
        v = abs(self.get_register(reg)) or self.model.max_velocity
        if self.dynamixel:
            v = min(v, self.get_register("velocity_limit") or v)
        return v * self.model.velocity_unit_dps / self.model.deg_per_tick

    def goal_ticks(self) -> float:
        goal = float(self.get_register("goal_position"))
        if not self.dynamixel:
            lo, hi = self.get_register("min_position_limit"), self.get_register("max_position_limit")
            if lo or hi:
                goal = min(max(goal, lo), hi)
        return goal

    def advance(self, now: float | None = None) -> None:
        """Move Present Position toward Goal Position for the time since the last call.

        Called lazily, before every read or write of this servo: constant-speed motion toward a
        goal that only changes on a write comes out the same however often it is called.
        """
        now = self.clock() if now is None else now
        dt = now - self._t
        if dt <= 0 and self.linked_position is None:
            return  # already advanced to (or past) this moment
        self._t = max(now, self._t)
        torque = self.get_register("torque_enable")
        vel = 0.0
        if self.linked_position is not None:
            prev, self._pos = self._pos, self.linked_position
            vel = (self._pos - prev) / dt if dt > 0 else 0.0
        elif torque:
            goal = self.goal_ticks()
            speed = self.speed_ticks_per_s()
            delta = goal - self._pos
            if abs(delta) <= speed * dt:
                self._pos = goal
            else:
                self._pos += math.copysign(speed * dt, delta)
                vel = math.copysign(speed, delta)  # still on its way: moving at full speed now
        self._publish(vel, torque)

    def _publish(self, vel_ticks_per_s: float, torque: int) -> None:
        pos = round(self._pos)
        if not self._present.in_range(pos):
            pos = max(-(1 << 15) + 1, min(pos, (1 << 15) - 1))
        self.mem[self._present.address:self._present.end] = self.table.encode(self._present, pos)
        raw_v = round(vel_ticks_per_s * self.model.deg_per_tick / self.model.velocity_unit_dps)
        if self._velocity.in_range(raw_v):
            self.mem[self._velocity.address:self._velocity.end] = self.table.encode(self._velocity, raw_v)
        self.mem[self._moving.address] = 1 if torque and abs(self.goal_ticks() - self._pos) > 1.0 else 0
        if self.dynamixel:
            self._poke("realtime_tick", int(self.clock() * 1000) % 32768)
            self._poke("position_trajectory", pos)

    @property
    def position(self) -> float:
        """Present position in register ticks (unrounded)."""
        return self._pos
