"""Dynamixel X-series (Protocol 2.0) bus on dynamixel_sdk.

What the driver adds to the SDK, and why:

* Byte stuffing on transmit. dynamixel-sdk 4.1.0's `txPacket` calls `addStuffing` and ignores
  its result; when stuffing is needed `addStuffing` builds a new list, so FF FF FD in a value
  goes out unstuffed and a servo sees a packet header inside the packet. `_Packets` stuffs in
  place, so the SDK's own `txPacket` sends a correct packet (and keeps doing so if a later SDK
  fixes the bug and uses the return value).
* Timeouts from baud rate and packet length. The SDK waits `bytes · 10/baud + 2·16 + 2 ms` (a
  fixed 16 ms USB latency) while spinning a CPU; `_Port` waits wire time + return delays +
  an allowance (2 · USB latency timer + 1 ms, at most the profile's `timeout_ms`).
* Reads that survive a missing servo. `GroupSyncRead.rxPacket` stops at the first servo that
  does not answer, and `readRx` throws away other servos' packets while it looks for one ID; the
  driver sends SYNC READ (or FAST SYNC READ) with the SDK and collects status packets by ID, so
  every servo that answered is used, the others are retried once and then marked faulted.
* No hang, no stuck state: the pyserial port gets a write timeout; any serial error becomes a
  BusError naming the port, with `is_using` released; later calls try to reopen the port.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Iterable
from typing import Any

import dynamixel_sdk as dxl

from animaface.calibration.profile import HeadProfile
from animaface.controller.bus import alarms
from animaface.controller.bus.base import ServoState
from animaface.controller.bus.tables import Register, model_by_number
from animaface.controller.bus.units import dps_to_velocity, velocity_to_dps, wire_time_s
from animaface.controller.bus.serial_bus import (
    MAX_RETURN_DELAY_MS,
    Found,
    Probe,
    SerialBus,
    _Channel,
    decode_in_block,
    state_block,
    temporary_port,
    wait_read,
)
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


def transact(ph: Any, port: Any, sid: int, instruction: int, params: list[int], expect: int,
             timeout_ms: float) -> tuple[bytes, int] | int:
    """One instruction and its status packet, through the SDK's txPacket/rxPacket.

    Unlike the SDK's txRxPacket, which takes the first status packet with the right ID, this keeps
    listening until a packet has the right ID *and* the expected number of parameters, so a late
    answer to an earlier instruction cannot pass for this one. Returns (params, error) or the
    SDK's COMM_* failure code.
    """
    length = len(params) + 3
    pkt = [0, 0, 0, 0, sid, length & 0xFF, length >> 8, instruction] + list(params) + [0, 0]
    try:
        result = ph.txPacket(port, pkt)
        if result != dxl.COMM_SUCCESS:
            return int(result)
        port.setPacketTimeoutMillis(timeout_ms)
        while True:
            rx, result = ph.rxPacket(port, False)
            if result == dxl.COMM_SUCCESS:
                if rx[dxl.PKT_ID] == sid and (rx[dxl.PKT_LENGTH_L] | rx[dxl.PKT_LENGTH_H] << 8) - 4 == expect:
                    return bytes(rx[9:9 + expect]), int(rx[dxl.PKT_ERROR])
                continue  # stale or someone else's
            if result == dxl.COMM_RX_TIMEOUT or port.isPacketTimeout():
                return int(result)
    finally:
        port.is_using = False


class _Packets(dxl.Protocol2PacketHandler):  # type: ignore[misc]
    """Protocol2PacketHandler whose addStuffing works in place (see the module docstring)."""

    def addStuffing(self, packet: list[int]) -> list[int]:  # noqa: N802 (SDK name)
        packet[:] = stuffed(packet)
        return packet


class _Port(dxl.PortHandler):  # type: ignore[misc]
    """PortHandler with our timeout sizing and a write timeout (so a write can never block)."""

    def __init__(self, port_name: str, allowance_ms: float) -> None:
        super().__init__(port_name)
        self.allowance_ms = allowance_ms

    def setPacketTimeout(self, packet_length: int) -> None:  # noqa: N802 (SDK name)
        self.packet_start_time = self.getCurrentTime()
        self.packet_timeout = self.tx_time_per_byte * packet_length + self.allowance_ms

    def setupPort(self, cflag_baud: int) -> bool:  # noqa: N802 (SDK name)
        ok = super().setupPort(cflag_baud)
        self.ser.write_timeout = 0.1
        return bool(ok)

    def readPort(self, length: int) -> bytes:  # noqa: N802 (SDK name)
        return wait_read(self, length)


# ------------------------------------------------------------------------------------------------

STATE_REGISTERS = ("present_velocity", "present_position", "present_input_voltage", "present_temperature")
HW_ERROR_REFRESH_S = 0.25  # re-read Hardware Error Status at most this often while the Alert bit is set


class DynamixelBus(SerialBus):
    """Dynamixel X-series servos (XL330-M288, XL430-W250, XM430-W350) over Protocol 2.0."""

    family = ("dynamixel",)
    status_overhead = 11
    kind = "dynamixel"
    port_class = _Port
    adapter = "the U2D2"
    baud_hint = "57600, 1000000, 2000000, 3000000 or 4000000"
    allowance_packet_bytes = 16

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
        self.port: _Port | None = None
        self.ph = _Packets()

    def reboot(self, name: str, wait_s: float = 0.5) -> None:
        """REBOOT one servo (what clears a Hardware Error after a shutdown); torque is off afterwards.

        Waits up to `wait_s` for it to answer again, then restores Profile Velocity (a RAM setting).
        """
        c = self._channel(name)
        with self._lock:
            self._ensure_port()
            with self._io():
                reply = self._txrx(c.id, dxl.INST_REBOOT, [], 0)
            if reply is None:
                raise BusError(f"servo {c.name!r} (ID {c.id}): no answer to REBOOT; check its cable and power")
            self._torque.discard(c.name)
            c.alarm_bits, c.alarm_read_at = 0, -math.inf
            deadline = time.monotonic() + wait_s
            while True:
                with self._io():
                    back = self._ping_id(c.id) is not None
                if back or time.monotonic() > deadline:
                    break
                time.sleep(0.01)
            if not back:
                raise BusError(f"servo {c.name!r} (ID {c.id}) did not come back within {wait_s:g} s of REBOOT")
            if self.prepare:
                self._prepare(c)
            c.faulted = False


    # --- single transactions --------------------------------------------------------------------
    def _txrx(self, sid: int, instruction: int, params: list[int], expect: int) -> tuple[bytes, int] | None:
        """One instruction, its status (params, error) or None; waits as long as the wire needs."""
        port = self._need_port()
        reply = transact(self.ph, port, sid, instruction, params, expect,
                         self._wait_ms(10 + len(params), 11 + expect, 1) + wire_time_s(16, self.baud) * 1e3)
        if isinstance(reply, int):
            self._comm(reply)
            return None
        return reply

    def _ping_id(self, sid: int) -> int | None:
        reply = self._txrx(sid, dxl.INST_PING, [], 3)
        return None if reply is None else reply[0][0] | reply[0][1] << 8

    def _comm(self, result: int) -> None:
        """Count a failed transaction by kind."""
        if result == dxl.COMM_RX_TIMEOUT:
            self.stats["timeouts"] += 1
        elif result == dxl.COMM_RX_CORRUPT:
            self.stats["corrupt"] += 1

    def _read_id(self, sid: int, address: int, length: int) -> tuple[bytes, int] | None:
        return self._txrx(sid, dxl.INST_READ, [address & 0xFF, address >> 8, length & 0xFF, length >> 8], length)

    def _write_register(self, c: _Channel, reg: Register, value: int) -> None:
        params = [reg.address & 0xFF, reg.address >> 8, *c.model.table.encode(reg, value)]
        reply = None
        for _ in range(1 + self.retries):
            with self._io():
                reply = self._txrx(c.id, dxl.INST_WRITE, params, 0)
            if reply is not None:
                break
        if reply is None:
            raise BusError(f"servo {c.name!r} (ID {c.id}) on {self.port_name}: no answer to writing {reg.name}; "
                           "check its cable and power")
        error = reply[1]
        with self._io():
            self._note_alarms(c, error)
        failure = alarms.dynamixel_result(error)
        if failure is None:
            return
        if failure == "access_error" and reg.area == "EEPROM":
            raise BusError(f"servo {c.name!r}: {reg.name} is in EEPROM, which is locked while torque is on; "
                           "release torque first (set_torque(False))")
        raise BusError(f"servo {c.name!r}: writing {value} to {reg.name} failed with {failure}")

    # --- group transactions ---------------------------------------------------------------------
    def _send_goals(self, goals: dict[int, int]) -> None:
        port = self._need_port()
        table = next(iter(self._channels.values())).model.table
        reg = table["goal_position"]  # 116, 4 bytes, on every X model
        group = dxl.GroupSyncWrite(port, self.ph, reg.address, reg.size)
        for sid, ticks in goals.items():
            group.addParam(sid, list(table.encode(reg, ticks)))
        result = group.txPacket()
        if result != dxl.COMM_SUCCESS:
            raise BusError(f"{self.port_name}: SYNC WRITE of goals failed ({self.ph.getTxRxResult(result)})")

    def _cycle_bytes(self, n: int, goal_size: int, state_size: int) -> tuple[int, int, int]:
        sync_write = 14 + n * (1 + goal_size)  # header 4, ID, LEN 2, INST, address 2, size 2, CRC 2
        sync_read = 14 + n
        if self.fast_sync_read:
            return sync_write + sync_read, 8 + n * (state_size + 4), 1  # one joint status packet
        return sync_write + sync_read, n * (self.status_overhead + state_size), n

    def _block(self, c: _Channel) -> tuple[int, int]:
        return state_block(c.model.table, (c.model.load_register,) + STATE_REGISTERS)

    def _read_states(self, chans: list[_Channel], fast: bool = True) -> dict[int, tuple[bytes, int]]:
        """State blocks of these servos: one READ for one servo, else one (FAST) SYNC READ per block layout."""
        groups: dict[tuple[int, int], list[_Channel]] = {}
        for c in chans:
            groups.setdefault(self._block(c), []).append(c)
        got: dict[int, tuple[bytes, int]] = {}
        for (start, length), members in groups.items():
            if len(members) == 1:
                reply = self._read_id(members[0].id, start, length)
                if reply is not None:
                    got[members[0].id] = reply
                continue
            ids = [c.id for c in members]
            if self.fast_sync_read and fast:
                quick = self._fast_sync_read(ids, start, length)
                if quick is not None:
                    self._fast_failures = 0
                    got.update(quick)
                    continue
            plain = self._sync_read(ids, start, length)
            got.update(plain)
            if self.fast_sync_read and fast and len(plain) == len(ids):
                self._fast_failures += 1  # everyone answered SYNC READ but FAST SYNC READ failed
                if self._fast_failures >= 3:
                    self.fast_sync_read = False
                    log.warning("%s: FAST SYNC READ keeps failing while SYNC READ works (old firmware?); "
                                "using SYNC READ", self.port_name)
        for sid, (_, error) in got.items():
            self._note_alarms(self._by_id[sid], error)
        return got

    def _sync_read(self, ids: list[int], start: int, length: int) -> dict[int, tuple[bytes, int]]:
        """SYNC READ sent by the SDK; status packets collected by ID until all came or time ran out."""
        port = self._need_port()
        result = self.ph.syncReadTx(port, start, length, ids, len(ids), False)
        if result != dxl.COMM_SUCCESS:
            raise BusError(f"{self.port_name}: SYNC READ not sent ({self.ph.getTxRxResult(result)})")
        port.setPacketTimeoutMillis(self._wait_ms(14 + len(ids), len(ids) * (self.status_overhead + length),
                                                  len(ids)))
        got: dict[int, tuple[bytes, int]] = {}
        while len(got) < len(ids):
            pkt, result = self.ph.rxPacket(port, False)
            if result == dxl.COMM_SUCCESS:
                sid, n = pkt[dxl.PKT_ID], (pkt[dxl.PKT_LENGTH_L] | pkt[dxl.PKT_LENGTH_H] << 8) - 4
                if sid in ids and sid not in got and n == length:
                    got[sid] = (bytes(pkt[9:9 + length]), pkt[dxl.PKT_ERROR])
                continue
            self._comm(result)
            if result == dxl.COMM_RX_TIMEOUT or port.isPacketTimeout():
                break
        return got

    def _fast_sync_read(self, ids: list[int], start: int, length: int) -> dict[int, tuple[bytes, int]] | None:
        """FAST SYNC READ: one joint status packet; None when it did not arrive whole."""
        port = self._need_port()
        result = self.ph.syncReadTx(port, start, length, ids, len(ids), True)
        if result != dxl.COMM_SUCCESS:
            return None
        port.setPacketTimeoutMillis(self._wait_ms(14 + len(ids), 10 + len(ids) * (length + 4), 1))
        pkt, result = self.ph.rxPacket(port, True)
        if result != dxl.COMM_SUCCESS:
            self._comm(result)
            return None
        got: dict[int, tuple[bytes, int]] = {}
        i = dxl.PKT_PARAMETER0
        for _ in ids:
            error, sid = pkt[i], pkt[i + 1]
            if sid not in ids:
                return None
            end = i + 2 + length
            # each servo's block ends with the CRC of the packet so far: the SDK checks only the last
            if self.ph.updateCRC(0, pkt, end) == (pkt[end] | pkt[end + 1] << 8):
                got[sid] = (bytes(pkt[i + 2:end]), error)
            else:
                self.stats["corrupt"] += 1
            i = end + 2
        return got

    # --- decoding -------------------------------------------------------------------------------
    def _decode_state(self, c: _Channel, data: bytes, error: int) -> ServoState:
        t = c.model.table
        start, _ = self._block(c)
        pos = decode_in_block(t, start, data, "present_position")
        vel = decode_in_block(t, start, data, "present_velocity")
        load = decode_in_block(t, start, data, c.model.load_register)
        volts = decode_in_block(t, start, data, "present_input_voltage") / 10.0
        temp = float(decode_in_block(t, start, data, "present_temperature"))
        return ServoState(c.name, c.angles.to_degrees(pos), velocity_to_dps(vel, c.model, c.servo.direction),
                          c.servo.direction * load / c.load_full_scale, volts, temp,
                          alarms.decode(c.alarm_bits, alarms.DYNAMIXEL_HARDWARE_ALARMS))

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
        reply = self._read_id(c.id, reg.address, reg.size)
        if reply is not None:
            bits = reply[0][0]
            if bits != c.alarm_bits:
                log.warning("servo %r (ID %d) alarm: %s", c.name, c.id,
                            ", ".join(alarms.decode(bits, alarms.DYNAMIXEL_HARDWARE_ALARMS)) or "cleared")
            c.alarm_bits = bits

    # --- connect-time preparation ---------------------------------------------------------------
    def _prepare(self, c: _Channel) -> None:
        """Return Delay 0, position control, speed limit in Profile Velocity, load scale, limits."""
        torque = self._read_raw(c, "torque_enable")
        if self.prepare and self.fix_return_delay and self._read_raw(c, "return_delay_time") != 0:
            if torque:
                log.warning("servo %r: Return Delay Time is not 0 but torque is on; leaving it", c.name)
            else:
                self._write_register(c, self._register(c, "return_delay_time"), 0)
                log.info("servo %r: Return Delay Time set to 0", c.name)
        mode = self._read_raw(c, "operating_mode")
        if mode not in (3, 4) and self.prepare:
            if torque:
                raise BusError(f"servo {c.name!r} is in operating mode {mode}, not position control; release "
                               "torque and set operating_mode to 3")
            self._write_register(c, self._register(c, "operating_mode"), 3)
            mode = 3
        if self.prepare:
            velocity_limit = self._read_raw(c, "velocity_limit")
            speed = min(dps_to_velocity(c.servo.max_speed_dps, c.model), velocity_limit or 32767)
            self._write_register(c, self._register(c, "profile_velocity"), speed)
        full = c.model.load_full_scale
        c.load_full_scale = float(self._read_raw(c, full) if isinstance(full, str) else full) or 1.0
        if mode == 3:
            lo, hi = self._read_raw(c, "min_position_limit"), self._read_raw(c, "max_position_limit")
            new_lo, new_hi = max(c.tick_lo, lo), min(c.tick_hi, hi)
            if new_lo > new_hi:
                raise BusError(f"servo {c.name!r}: calibrated range (ticks {c.tick_lo}..{c.tick_hi}) lies outside "
                               f"its Min/Max Position Limit ({lo}..{hi}); recalibrate or widen the limits")
            c.tick_lo, c.tick_hi = new_lo, new_hi


# ------------------------------------------------------------------------------------------------


def scan(port: str, ids: Iterable[int] = range(0, 253), bauds: Iterable[int] = DYNAMIXEL_SCAN_BAUDS,
         timeout_ms: float = 3.0) -> list[Found]:
    """PING every ID at every baud rate (Protocol 2.0); servos at unexpected IDs or bauds show up.

    `timeout_ms` is the wait beyond wire time for each PING; an absent ID costs about that much.
    """
    found: list[Found] = []
    handler = _Port(port, timeout_ms)
    ph = _Packets()
    id_list = list(ids)
    with temporary_port(handler, port, "scan"):
        for baud in bauds:
            if not handler.setBaudRate(baud):
                log.warning("dynamixel_sdk cannot set %d baud; skipped", baud)
                continue
            # the PING itself, and a servo's default Return Delay Time, before the SDK's reply time
            handler.allowance_ms = timeout_ms + wire_time_s(10, baud) * 1e3 + MAX_RETURN_DELAY_MS
            wait_ms = handler.allowance_ms + wire_time_s(14, baud) * 1e3
            for sid in id_list:
                reply = transact(ph, handler, sid, dxl.INST_PING, [], 3, wait_ms)
                if not isinstance(reply, int):
                    number = reply[0][0] | reply[0][1] << 8
                    m = model_by_number("dynamixel", number)
                    found.append(Found("2.0", baud, sid, number, m.name if m else None))
    return found


def probe(port: str, sid: int, baud: int, timeout_ms: float = 3.0, tries: int = 3) -> Probe:
    """PING one ID at one baud up to `tries` times (stopping at the first clean answer), counting clean
    and garbled answers: scan drops garbled ones, which is what two servos sharing an ID produce."""
    handler = _Port(port, timeout_ms)
    ph = _Packets()
    answered = garbled = 0
    number: int | None = None
    with temporary_port(handler, port, "probe"):
        if not handler.setBaudRate(baud):
            raise BusError(f"{port}: dynamixel_sdk cannot set {baud} baud")
        handler.allowance_ms = timeout_ms + wire_time_s(10, baud) * 1e3 + MAX_RETURN_DELAY_MS
        for _ in range(max(1, tries)):
            if answered:
                break
            pkt = [0, 0, 0, 0, sid, 3, 0, dxl.INST_PING, 0, 0]
            try:
                if ph.txPacket(handler, pkt) != dxl.COMM_SUCCESS:
                    continue
                handler.setPacketTimeoutMillis(handler.allowance_ms + wire_time_s(14, baud) * 1e3)
                while True:
                    rx, result = ph.rxPacket(handler, False)
                    if result == dxl.COMM_SUCCESS and rx[dxl.PKT_ID] == sid and len(rx) >= 12:
                        answered += 1
                        number = rx[9] | rx[10] << 8
                        break
                    if result == dxl.COMM_RX_CORRUPT:
                        garbled += 1
                        break
                    if result == dxl.COMM_RX_TIMEOUT or handler.isPacketTimeout():
                        break
            finally:
                handler.is_using = False
    return Probe(answered, garbled, number)
