"""Dynamixel X-series (Protocol 2.0) bus on dynamixel_sdk.

What the driver adds to the SDK, and why:

* Byte stuffing on transmit. dynamixel-sdk 4.1.0's `txPacket` calls `addStuffing` and ignores
  its result; when stuffing is needed `addStuffing` builds a new list, so FF FF FD in a value
  goes out unstuffed and a servo sees a packet header inside the packet. `_Packets` stuffs in
  place, so the SDK's own `txPacket` sends a correct packet (and keeps doing so if a later SDK
  fixes the bug and uses the return value).
* Timeouts from baud rate and packet length. The SDK waits `bytes · 10/baud + 2·16 + 2 ms` (a
  fixed 16 ms USB latency) while spinning a CPU; the driver waits wire time + return delays +
  an allowance (2 · USB latency timer + 1 ms, at most the profile's `timeout_ms`) in select().
* Replies matched to their requests, reads that survive a missing servo: the driver builds the
  packets, lets the SDK frame, send and receive them, and matches status packets itself (see
  `controller.bus.link`); SYNC READ answers are collected by ID, so every servo that answered is
  used. `GroupSyncRead.rxPacket` stops at the first servo that does not answer, and the SDK's
  `txRxPacket` takes any packet with the right ID, a late one included.
* No hang, no stuck state: the pyserial port gets a write timeout; any serial error becomes a
  BusError naming the port, with `is_using` released; later calls try to reopen the port.
"""

from __future__ import annotations

import logging
import math
import time
from typing import Any

import dynamixel_sdk as dxl

from animaface.controller.profile import HeadProfile
from animaface.controller.bus import alarms
from animaface.controller.bus.sdk import sdk_port
from animaface.controller.bus.serial_bus import BROADCAST_ID, INST_READ, SerialBus, _Channel
from animaface.controller.bus.tables import Register, ServoModel, model_by_number
from animaface.controller.bus.units import dps_to_velocity
from animaface.controller.errors import BusError

log = logging.getLogger(__name__)

DYNAMIXEL_SCAN_BAUDS = (57_600, 1_000_000, 115_200, 2_000_000, 3_000_000, 4_000_000, 9_600)


# ------------------------------------------------------------------------------------------------
# dynamixel_sdk adaptations


def stuffed(packet: list[int]) -> list[int]:
    """A Protocol 2.0 packet list (header, ID, LEN, INST, params, 2 CRC placeholders) with its
    INST/params stuffed (FD after every FF FF FD) and LEN updated."""
    length = packet[5] | (packet[6] << 8)
    body = packet[7:7 + length - 2]
    out: list[int] = []
    for i, b in enumerate(body):
        out.append(b)
        if b == 0xFD and i >= 2 and body[i - 1] == 0xFF and body[i - 2] == 0xFF:
            out.append(0xFD)
    new_length = len(out) + 2
    return packet[:5] + [new_length & 0xFF, new_length >> 8] + out + [0, 0]


class _Packets(dxl.Protocol2PacketHandler):  # type: ignore[misc]
    """Protocol2PacketHandler whose addStuffing works in place (see the module docstring)."""

    def addStuffing(self, packet: list[int]) -> list[int]:  # noqa: N802 (SDK name)
        packet[:] = stuffed(packet)
        return packet


_Port = sdk_port(dxl.PortHandler)


class DynamixelWire:
    """Protocol 2.0 packets on dynamixel_sdk: [FF FF FD 00, ID, LEN(2), INST, params, CRC(2)]."""

    ok, timeout, corrupt = dxl.COMM_SUCCESS, dxl.COMM_RX_TIMEOUT, dxl.COMM_RX_CORRUPT

    def __init__(self) -> None:
        self.ph = _Packets()

    @staticmethod
    def request(sid: int, instruction: int, params: list[int]) -> list[int]:
        length = len(params) + 3
        return [0, 0, 0, 0, sid, length & 0xFF, length >> 8, instruction, *params, 0, 0]

    @staticmethod
    def field(value: int) -> list[int]:
        return [value & 0xFF, value >> 8]

    def receive(self, port: Any, joint: bool = False) -> tuple[list[int], int]:
        return self.ph.rxPacket(port, joint)  # type: ignore[no-any-return]

    @staticmethod
    def parse(pkt: list[int]) -> tuple[int, int, bytes]:
        n = (pkt[dxl.PKT_LENGTH_L] | pkt[dxl.PKT_LENGTH_H] << 8) - 4
        return pkt[dxl.PKT_ID], pkt[dxl.PKT_ERROR], bytes(pkt[9:9 + n])


# ------------------------------------------------------------------------------------------------

HW_ERROR_REFRESH_S = 0.25  # re-read Hardware Error Status at most this often while the Alert bit is set
INST_REBOOT, INST_FAST_SYNC_READ = dxl.INST_REBOOT, 0x8A


class DynamixelBus(SerialBus):
    """Dynamixel X-series servos (XL330-M288, XL430-W250, XM430-W350) over Protocol 2.0."""

    kind = "dynamixel"
    family = ("dynamixel",)
    sdk = dxl
    port_class = _Port
    adapter = "the U2D2"
    baud_hint = "57600, 1000000, 2000000, 3000000 or 4000000"
    request_overhead = 10  # FF FF FD 00, ID, LEN 2, INST, CRC 2
    status_overhead = 11  # … and ERR
    ping_params = 3  # model number, firmware version
    state_registers = ("present_velocity", "present_position", "present_input_voltage", "present_temperature")
    voltage_register = "present_input_voltage"
    alarm_table = alarms.DYNAMIXEL_HARDWARE_ALARMS
    scan_bauds = DYNAMIXEL_SCAN_BAUDS
    connect_settings = ("return_delay_time", "operating_mode", "velocity_limit", "min_position_limit",
                        "max_position_limit")

    def __init__(self, profile: HeadProfile, *, fast_sync_read: bool | None = None,
                 fix_return_delay: bool = True, **kwargs: Any) -> None:
        super().__init__(profile, **kwargs)
        if profile.bus.protocol not in (None, "2.0"):
            raise BusError(f"head {profile.name!r}: bus.protocol {profile.bus.protocol!r} is not Dynamixel "
                           "Protocol 2.0; set protocol: '2.0'")
        models = {c.model for c in self._channels.values()}
        self.fast_sync_read = (all(m.supports_fast_sync_read for m in models)
                               if fast_sync_read is None else fast_sync_read)
        self.fix_return_delay = fix_return_delay
        self._fast_failures = 0
        self.wire = DynamixelWire()

    @classmethod
    def new_wire(cls) -> DynamixelWire:
        return DynamixelWire()

    def reboot(self, name: str, wait_s: float = 0.5) -> None:
        """REBOOT one servo (what clears a Hardware Error after a shutdown); torque is off afterwards.

        Waits up to `wait_s` for it to answer again, then restores its RAM settings (Profile Velocity).
        """
        c = self._channel(name)
        with self._lock:
            self._ensure_port()
            if self._exchange(c, INST_REBOOT, [], 0) is None:
                raise BusError(f"servo {c.name!r} (ID {c.id}): no answer to REBOOT; check its cable and power")
            self._torque.discard(c.name)
            c.alarm_bits, c.alarm_read_at = 0, -math.inf
            deadline = time.monotonic() + wait_s
            while not (back := self.ping(name)) and time.monotonic() < deadline:
                time.sleep(0.01)
            if not back:
                raise BusError(f"servo {c.name!r} (ID {c.id}) did not come back within {wait_s:g} s of REBOOT")
            if self.prepare:
                self._prepare(c)
            c.faulted = False

    @classmethod
    def _identify(cls, raw: bytes) -> tuple[int, ServoModel | None]:
        number = int.from_bytes(raw, "little")
        return number, model_by_number("dynamixel", number)

    def _write_result(self, c: _Channel, reg: Register, value: int, error: int) -> None:
        failure = alarms.dynamixel_result(error)
        if failure is None:
            return
        if failure == "access_error" and reg.area == "EEPROM":
            raise BusError(f"servo {c.name!r}: {reg.name} is in EEPROM, which is locked while torque is on; "
                           "release torque first (set_torque(False))")
        raise BusError(f"servo {c.name!r}: writing {value} to {reg.name} failed with {failure}")

    # --- group reads ----------------------------------------------------------------------------
    def _cycle_bytes(self, n: int, goal_size: int, state_size: int) -> tuple[int, int, int]:
        sync_write = 14 + n * (1 + goal_size)  # header 4, ID, LEN 2, INST, address 2, size 2, CRC 2
        sync_read = 14 + n
        if self.fast_sync_read:
            return sync_write + sync_read, 8 + n * (state_size + 4), 1  # one joint status packet
        return sync_write + sync_read, n * (self.status_overhead + state_size), n

    def _group_read(self, ids: list[int], start: int, length: int, fast: bool) -> dict[int, tuple[bytes, int]]:
        """FAST SYNC READ when the servos have it (one joint answer), else plain SYNC READ; after three
        FAST failures while SYNC READ works (old firmware) the driver stops trying FAST."""
        if self.fast_sync_read and fast:
            quick = self._fast_sync_read(ids, start, length)
            if quick is not None:
                self._fast_failures = 0
                return quick
        plain = self._sync_read(ids, start, length)
        if self.fast_sync_read and fast and len(plain) == len(ids):
            self._fast_failures += 1  # everyone answered SYNC READ but FAST SYNC READ failed
            if self._fast_failures >= 3:
                self.fast_sync_read = False
                log.warning("%s: FAST SYNC READ keeps failing while SYNC READ works (old firmware?); "
                            "using SYNC READ", self.port_name)
        return plain

    def _fast_sync_read(self, ids: list[int], start: int, length: int) -> dict[int, tuple[bytes, int]] | None:
        """FAST SYNC READ: one joint status packet (ID FE) of [ERR, ID, data, CRC] per servo; None when
        it did not arrive whole."""
        link = self._link()

        def joint_params(size: int) -> int:  # the joint packet's parameters, as Wire.parse counts them
            return len(ids) * (size + 4) - 3

        address, size = link.widen((BROADCAST_ID,), start, length, joint_params)
        pkt = self.wire.request(BROADCAST_ID, INST_FAST_SYNC_READ, self.wire.field(address) + self.wire.field(size)
                                + ids)
        if link.transmit(pkt) != self.wire.ok:
            return None
        window, quiet = self._wait_ms(14 + len(ids), 10 + len(ids) * (size + 4), 1)
        reply = link.collect({BROADCAST_ID: joint_params(size)}, window, joint=True, quiet_ms=quiet).get(BROADCAST_ID)
        if reply is None:
            return None
        raw, got = reply.raw, {}
        cut = start - address
        i = dxl.PKT_ERROR
        for _ in ids:
            error, sid = raw[i], raw[i + 1]
            if sid not in ids:
                return None
            end = i + 2 + size
            # each servo's block ends with the CRC of the packet so far: the SDK checks only the last
            if self.wire.ph.updateCRC(0, raw, end) == (raw[end] | raw[end + 1] << 8):
                got[sid] = (bytes(raw[i + 2 + cut:i + 2 + cut + length]), error)
            else:
                self.stats["corrupt"] += 1
            i = end + 2
        return got

    # --- alarms and preparation -----------------------------------------------------------------
    def _note_alarms(self, c: _Channel, error: int) -> None:
        """The Alert bit says 'read Hardware Error Status'; do so (at most every 0.25 s while it lasts)."""
        if not error & alarms.DYNAMIXEL_ALERT_BIT:
            c.alarm_bits = 0
            return
        now = time.monotonic()
        if now - c.alarm_read_at < HW_ERROR_REFRESH_S:
            return
        c.alarm_read_at = now
        reg = c.model.table["hardware_error_status"]
        reply = self._link().read(c.id, INST_READ, reg.address, reg.size, *self._wait_ms(14, 12, 1))
        if reply is not None:
            bits = reply.params[0]
            if bits != c.alarm_bits:
                log.warning("servo %r (ID %d) alarm: %s", c.name, c.id,
                            ", ".join(alarms.decode(bits, alarms.DYNAMIXEL_HARDWARE_ALARMS)) or "cleared")
            c.alarm_bits = bits

    def _prepare(self, c: _Channel) -> None:
        """Return Delay 0, position control, speed limit in Profile Velocity, load scale, limits."""
        torque = self._read_raw(c, "torque_enable")
        if self.prepare and self.fix_return_delay and self._read_confirmed(c, "return_delay_time") != 0:
            if torque:
                log.warning("servo %r: Return Delay Time is not 0 but torque is on; leaving it", c.name)
            else:
                self._write_register(c, self._register(c, "return_delay_time"), 0)
                log.info("servo %r: Return Delay Time set to 0", c.name)
        mode = self._read_confirmed(c, "operating_mode")
        if mode not in (3, 4) and self.prepare:
            if torque:
                raise BusError(f"servo {c.name!r} is in operating mode {mode}, not position control; release "
                               "torque and set operating_mode to 3")
            self._write_register(c, self._register(c, "operating_mode"), 3)
            mode = 3
        if self.prepare:
            velocity_limit = self._read_confirmed(c, "velocity_limit")
            speed = min(dps_to_velocity(c.servo.max_speed_dps, c.model), velocity_limit or 32767)
            self._write_register(c, self._register(c, "profile_velocity"), speed)
        full = c.model.load_full_scale
        c.load_full_scale = float(self._read_confirmed(c, full) if isinstance(full, str) else full) or 1.0
        if mode == 3:
            self._limit_ticks(c, self._read_confirmed(c, "min_position_limit"),
                              self._read_confirmed(c, "max_position_limit"))


scan = DynamixelBus.scan
probe = DynamixelBus.probe
