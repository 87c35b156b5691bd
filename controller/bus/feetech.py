"""Feetech STS/SCS bus on scservo_sdk (feetech-servo-sdk).

The SDK's byte order is a module global: `PacketHandler(protocol_end)` sets it for every user of
`scservo_sdk` in the process (0: STS, little-endian; 1: SCS, big-endian), and its word helpers
(`SCS_MAKEWORD`, `SCS_LOBYTE`, `ping`'s model number, `GroupSyncRead.getData`) read it at call
time. This driver never uses those helpers: it moves bytes through the SDK and encodes and decodes
them itself from the control tables (byte order and sign-magnitude bits per model), so an STS bus
and an SCS bus can live in one process. What it refuses is one bus with both kinds of servo.

Other SDK behaviour the driver corrects, as for Dynamixel: replies are matched to their requests
and the line drained after a timeout (`controller.bus.link`; the SDK's `clearPort` only flushes
output, so stale answers would stay in the input buffer); timeouts are sized from baud rate and
packet length; writes cannot block; serial errors become BusError. EEPROM writes are wrapped in
Lock = 0 … Lock = 1, so they persist and stay protected, and read back.
"""

from __future__ import annotations

import logging
from typing import Any

import scservo_sdk as scs

from animaface.controller.profile import HeadProfile
from animaface.controller.bus import alarms
from animaface.controller.bus.sdk import sdk_port
from animaface.controller.bus.serial_bus import SerialBus, _Channel
from animaface.controller.bus.tables import Register, ServoModel, models_of
from animaface.controller.bus.units import dps_to_velocity
from animaface.controller.errors import BusError

log = logging.getLogger(__name__)

FEETECH_SCAN_BAUDS = (1_000_000, 500_000, 115_200, 250_000, 57_600, 38_400)
ENDIAN = {"sts": 0, "scs": 1}  # scservo_sdk's protocol_end

_Port = sdk_port(scs.PortHandler)


class FeetechWire:
    """FT-SCS packets on scservo_sdk: [FF FF, ID, LEN, INST, params, checksum]."""

    ok, timeout, corrupt = scs.COMM_SUCCESS, scs.COMM_RX_TIMEOUT, scs.COMM_RX_CORRUPT

    def __init__(self, protocol_end: int = 0) -> None:
        # Sets scservo_sdk's module-global byte order; nothing in this driver depends on it.
        self.ph = scs.PacketHandler(protocol_end)

    @staticmethod
    def request(sid: int, instruction: int, params: list[int]) -> list[int]:
        return [0xFF, 0xFF, sid, len(params) + 2, instruction, *params, 0]

    @staticmethod
    def field(value: int) -> list[int]:
        return [value & 0xFF]

    def receive(self, port: Any, joint: bool = False) -> tuple[list[int], int]:
        return self.ph.rxPacket(port)  # type: ignore[no-any-return]

    @staticmethod
    def parse(pkt: list[int]) -> tuple[int, int, bytes]:
        n = pkt[scs.PKT_LENGTH] - 2
        return pkt[scs.PKT_ID], pkt[scs.PKT_ERROR], bytes(pkt[scs.PKT_PARAMETER0:scs.PKT_PARAMETER0 + n])


class FeetechBus(SerialBus):
    """Feetech STS3215 (STS protocol) or SCS0009/SCS15 (SCS protocol) servos — one kind per bus."""

    kind = "feetech"
    family = ("sts", "scs")
    sdk = scs
    port_class = _Port
    adapter = "the URT-1 board"
    baud_hint = "1000000, 500000, 250000, 115200, 57600 or 38400"
    request_overhead = 6  # FF FF, ID, LEN, INST, checksum
    status_overhead = 6  # FF FF, ID, LEN, ERR, checksum
    ping_params = 0
    state_registers = ("present_position", "present_velocity", "present_load", "present_voltage",
                       "present_temperature")
    voltage_register = "present_voltage"
    connect_settings = ("response_status_level", "return_delay_time", "operating_mode", "min_position_limit",
                        "max_position_limit")
    alarm_table = alarms.FEETECH_ALARMS
    scan_bauds = FEETECH_SCAN_BAUDS
    model_address = 3

    def __init__(self, profile: HeadProfile, **kwargs: Any) -> None:
        super().__init__(profile, **kwargs)
        kinds = {c.model.family for c in self._channels.values()}
        if len(kinds) > 1:
            sts = [c.name for c in self._channels.values() if c.model.family == "sts"]
            scs_ = [c.name for c in self._channels.values() if c.model.family == "scs"]
            raise BusError(f"head {profile.name!r} mixes STS servos ({', '.join(sts)}) and SCS servos "
                           f"({', '.join(scs_)}) on one bus: STS is little-endian and SCS big-endian, and "
                           "feetech-servo-sdk keeps one byte order per process; put them on separate buses")
        self.protocol = kinds.pop()
        if profile.bus.protocol is not None and profile.bus.protocol != self.protocol:
            raise BusError(f"head {profile.name!r}: bus.protocol is {profile.bus.protocol!r} but the servos are "
                           f"{self.protocol.upper()} models; set protocol: {self.protocol}")
        self.wire = FeetechWire(ENDIAN[self.protocol])

    @classmethod
    def new_wire(cls) -> FeetechWire:
        return FeetechWire(0)  # byte order irrelevant: the driver decodes model numbers itself

    @classmethod
    def _identify(cls, raw: bytes) -> tuple[int, ServoModel | None]:
        """The Model Number in whichever byte order matches one of ours (it tells STS from SCS)."""
        match = next((m for m in models_of(("sts", "scs")) if int.from_bytes(raw, m.byteorder) == m.model_number),
                     None)
        return (match.model_number if match else int.from_bytes(raw, "little")), match

    def _write_register(self, c: _Channel, reg: Register, value: int) -> None:
        """RAM directly; EEPROM between Lock = 0 and Lock = 1 so the value is saved and protected again."""
        if reg.area != "EEPROM":
            super()._write_register(c, reg, value)
            return
        lock = c.model.table[c.model.lock_register or "lock"]
        super()._write_register(c, lock, 0)
        try:
            super()._write_register(c, reg, value)
        finally:
            super()._write_register(c, lock, 1)

    def _cycle_bytes(self, n: int, goal_size: int, state_size: int) -> tuple[int, int, int]:
        sync_write = 8 + n * (1 + goal_size)  # FF FF, ID, LEN, INST, address, size, checksum
        return sync_write + 8 + n, n * (self.status_overhead + state_size), n

    def _note_alarms(self, c: _Channel, error: int) -> None:
        bits = error & 0x7F
        if bits != c.alarm_bits:
            log.warning("servo %r (ID %d) alarm: %s", c.name, c.id,
                        ", ".join(alarms.decode(bits, alarms.FEETECH_ALARMS)) or "cleared")
        c.alarm_bits = bits

    def _prepare(self, c: _Channel) -> None:
        """Answers on, Return Delay 0, position mode, speed limit in Goal Velocity (unless told only to
        look), and the position limits the goals must also respect."""
        c.load_full_scale = float(c.model.load_full_scale)  # type: ignore[arg-type]  # a number on Feetech
        if self.prepare:
            if self._read_confirmed(c, "response_status_level") == 0:
                raise BusError(f"servo {c.name!r}: Response Status Level is 0 (answers only READ/PING); the "
                               "driver needs 1 to confirm writes: set response_status_level to 1")
            if self._read_confirmed(c, "return_delay_time") != 0:
                self._write_register(c, c.model.table["return_delay_time"], 0)
                log.info("servo %r: Return Delay Time set to 0", c.name)
            if "operating_mode" in c.model.table and self._read_confirmed(c, "operating_mode") != 0:
                if self._read_raw(c, "torque_enable"):
                    raise BusError(f"servo {c.name!r} is not in position mode; release torque and set "
                                   "operating_mode 0")
                self._write_register(c, c.model.table["operating_mode"], 0)
            speed = min(dps_to_velocity(c.servo.max_speed_dps, c.model), c.model.max_velocity)
            self._write_register(c, c.model.table["goal_velocity"], speed)
        lo, hi = self._read_confirmed(c, "min_position_limit"), self._read_confirmed(c, "max_position_limit")
        if lo == 0 and hi == 0:
            raise BusError(f"servo {c.name!r} is in wheel mode (both position limits 0); set its limits")
        self._limit_ticks(c, lo, hi)

    def _model_mismatch(self, wrong: list[str]) -> None:
        log.warning("%s: %s; driving them with the profile's model anyway", self.port_name, "; ".join(wrong))


scan = FeetechBus.scan
probe = FeetechBus.probe
