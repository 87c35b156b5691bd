"""Feetech STS/SCS bus on scservo_sdk (feetech-servo-sdk).

The SDK's byte order is a module global: `PacketHandler(protocol_end)` sets it for every user of
`scservo_sdk` in the process (0: STS, little-endian; 1: SCS, big-endian), and its word helpers
(`SCS_MAKEWORD`, `SCS_LOBYTE`, `ping`'s model number, `GroupSyncRead.getData`) read it at call
time. This driver never uses those helpers: it moves bytes through the SDK and encodes and decodes
them itself from the control tables (byte order and sign-magnitude bits per model), so an STS bus
and an SCS bus can live in one process. What it refuses is one bus with both kinds of servo.

Other SDK behaviour the driver corrects, as for Dynamixel: `clearPort` only flushes output (stale
answers stay in the input buffer), so `_Port` also drops pending input before each instruction;
timeouts are sized from baud rate and packet length; writes cannot block; serial errors become
BusError. EEPROM writes are wrapped in Lock = 0 … Lock = 1, so they persist and stay protected.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from typing import Any

import scservo_sdk as scs

from animaface.calibration.profile import HeadProfile
from animaface.controller.bus import alarms
from animaface.controller.bus.base import ServoState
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
from animaface.controller.bus.tables import Register, models_of
from animaface.controller.bus.units import dps_to_velocity, velocity_to_dps, wire_time_s
from animaface.controller.errors import BusError

log = logging.getLogger(__name__)

FEETECH_SCAN_BAUDS = (1_000_000, 500_000, 115_200, 250_000, 57_600, 38_400)
STATE_REGISTERS = ("present_position", "present_velocity", "present_load", "present_voltage", "present_temperature")
ENDIAN = {"sts": 0, "scs": 1}  # scservo_sdk's protocol_end


class _Port(scs.PortHandler):  # type: ignore[misc]
    """PortHandler with sized timeouts, a write timeout, and a clearPort that drops stale input."""

    def __init__(self, port_name: str, allowance_ms: float) -> None:
        super().__init__(port_name)
        self.allowance_ms = allowance_ms

    def setPacketTimeout(self, packet_length: int) -> None:  # noqa: N802 (SDK name)
        self.packet_start_time = self.getCurrentTime()
        self.packet_timeout = self.tx_time_per_byte * packet_length + self.allowance_ms

    def clearPort(self) -> None:  # noqa: N802 (SDK name)
        self.ser.reset_input_buffer()
        self.ser.flush()

    def setupPort(self, cflag_baud: int) -> bool:  # noqa: N802 (SDK name)
        ok = super().setupPort(cflag_baud)
        self.ser.write_timeout = 0.1
        return bool(ok)

    def readPort(self, length: int) -> bytes:  # noqa: N802 (SDK name)
        return wait_read(self, length)


def transact(ph: Any, port: Any, sid: int, instruction: int, params: list[int], expect: int,
             timeout_ms: float) -> tuple[bytes, int] | int:
    """One instruction and its status packet through the SDK's txPacket/rxPacket, accepting only a
    packet with the right ID and the expected number of parameters (the SDK's txRxPacket takes any
    packet with the right ID, so a late answer could pass for this one). (params, error) or COMM_*."""
    pkt = [0xFF, 0xFF, sid, len(params) + 2, instruction, *params, 0]
    try:
        result = ph.txPacket(port, pkt)
        if result != scs.COMM_SUCCESS:
            return int(result)
        port.setPacketTimeoutMillis(timeout_ms)
        while True:
            rx, result = ph.rxPacket(port)
            if result == scs.COMM_SUCCESS:
                if rx[scs.PKT_ID] == sid and rx[scs.PKT_LENGTH] - 2 == expect:
                    return bytes(rx[scs.PKT_PARAMETER0:scs.PKT_PARAMETER0 + expect]), int(rx[scs.PKT_ERROR])
                continue  # stale or someone else's
            if result == scs.COMM_RX_TIMEOUT or port.isPacketTimeout():
                return int(result)
    finally:
        port.is_using = False


class FeetechBus(SerialBus):
    """Feetech STS3215 (STS protocol) or SCS0009/SCS15 (SCS protocol) servos — one kind per bus."""

    family = ("sts", "scs")
    status_overhead = 6
    kind = "feetech"
    port_class = _Port
    adapter = "the URT-1 board"
    baud_hint = "1000000, 500000, 250000, 115200, 57600 or 38400"
    allowance_packet_bytes = 12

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
        # Sets scservo_sdk's module-global byte order; nothing in this driver depends on it.
        self.ph = scs.PacketHandler(ENDIAN[self.protocol])
        self.port: _Port | None = None


    def _comm(self, result: int) -> None:
        """Count a failed transaction by kind."""
        if result == scs.COMM_RX_TIMEOUT:
            self.stats["timeouts"] += 1
        elif result == scs.COMM_RX_CORRUPT:
            self.stats["corrupt"] += 1

    # --- single transactions --------------------------------------------------------------------
    def _txrx(self, sid: int, instruction: int, params: list[int], expect: int) -> tuple[bytes, int] | None:
        """One instruction, its status (params, error) or None; waits as long as the wire needs."""
        reply = transact(self.ph, self._need_port(), sid, instruction, params, expect,
                         self._wait_ms(6 + len(params), 6 + expect, 1) + wire_time_s(12, self.baud) * 1e3)
        if isinstance(reply, int):
            self._comm(reply)
            return None
        return reply

    def _ping_id(self, sid: int) -> int | None:
        """PING, then the Model Number decoded in this bus's byte order (not the SDK's global)."""
        if self._txrx(sid, scs.INST_PING, [], 0) is None:
            return None
        reply = self._read_id(sid, 3, 2)
        if reply is None:
            return None
        return int.from_bytes(reply[0], "little" if self.protocol == "sts" else "big")

    def _read_id(self, sid: int, address: int, length: int) -> tuple[bytes, int] | None:
        return self._txrx(sid, scs.INST_READ, [address, length], length)

    def _write_raw(self, c: _Channel, reg: Register, value: int) -> None:
        params = [reg.address, *c.model.table.encode(reg, value)]
        reply = None
        for _ in range(1 + self.retries):
            with self._io():
                reply = self._txrx(c.id, scs.INST_WRITE, params, 0)
            if reply is not None:
                break
        if reply is None:
            raise BusError(f"servo {c.name!r} (ID {c.id}) on {self.port_name}: no answer to writing {reg.name}; "
                           "check its cable and power")
        self._note_alarms(c, reply[1])

    def _write_register(self, c: _Channel, reg: Register, value: int) -> None:
        """RAM directly; EEPROM between Lock = 0 and Lock = 1 so the value is saved and protected again."""
        if reg.area != "EEPROM":
            self._write_raw(c, reg, value)
            return
        lock = c.model.table[c.model.lock_register or "lock"]
        self._write_raw(c, lock, 0)
        try:
            self._write_raw(c, reg, value)
        finally:
            self._write_raw(c, lock, 1)

    # --- group transactions ---------------------------------------------------------------------
    def _send_goals(self, goals: dict[int, int]) -> None:
        port = self._need_port()
        table = next(iter(self._channels.values())).model.table
        reg = table["goal_position"]
        group = scs.GroupSyncWrite(port, self.ph, reg.address, reg.size)
        for sid, ticks in goals.items():
            group.addParam(sid, list(table.encode(reg, ticks)))
        result = group.txPacket()
        if result != scs.COMM_SUCCESS:
            raise BusError(f"{self.port_name}: SYNC WRITE of goals failed ({self.ph.getTxRxResult(result)})")

    def _cycle_bytes(self, n: int, goal_size: int, state_size: int) -> tuple[int, int, int]:
        sync_write = 8 + n * (1 + goal_size)  # FF FF, ID, LEN, INST, address, size, checksum
        return sync_write + 8 + n, n * (self.status_overhead + state_size), n

    def _block(self, c: _Channel) -> tuple[int, int]:
        return state_block(c.model.table, STATE_REGISTERS)

    def _can_group(self, c: _Channel) -> bool:
        return c.model.supports_sync_read

    def _read_states(self, chans: list[_Channel], fast: bool = True) -> dict[int, tuple[bytes, int]]:
        """State blocks: one SYNC READ for STS servos, servo by servo for SCS (no SYNC READ there)."""
        got: dict[int, tuple[bytes, int]] = {}
        groups: dict[tuple[int, int], list[_Channel]] = {}
        for c in chans:
            groups.setdefault(self._block(c), []).append(c)
        for (start, length), members in groups.items():
            if len(members) == 1 or not members[0].model.supports_sync_read:
                for c in members:
                    reply = self._read_id(c.id, start, length)
                    if reply is not None:
                        got[c.id] = reply
            else:
                got.update(self._sync_read([c.id for c in members], start, length))
        for sid, (_, error) in got.items():
            self._note_alarms(self._by_id[sid], error)
        return got

    def _sync_read(self, ids: list[int], start: int, length: int) -> dict[int, tuple[bytes, int]]:
        """SYNC READ sent by the SDK; status packets collected by ID until all came or time ran out."""
        port = self._need_port()
        result = self.ph.syncReadTx(port, start, length, ids, len(ids))
        if result != scs.COMM_SUCCESS:
            raise BusError(f"{self.port_name}: SYNC READ not sent ({self.ph.getTxRxResult(result)})")
        port.setPacketTimeoutMillis(self._wait_ms(8 + len(ids), len(ids) * (self.status_overhead + length),
                                                  len(ids)))
        got: dict[int, tuple[bytes, int]] = {}
        while len(got) < len(ids):
            pkt, result = self.ph.rxPacket(port)
            if result == scs.COMM_SUCCESS:
                sid, n = pkt[scs.PKT_ID], pkt[scs.PKT_LENGTH] - 2
                if sid in ids and sid not in got and n == length:
                    got[sid] = (bytes(pkt[scs.PKT_PARAMETER0:scs.PKT_PARAMETER0 + length]), pkt[scs.PKT_ERROR])
                continue
            self._comm(result)
            if result == scs.COMM_RX_TIMEOUT or port.isPacketTimeout():
                break
        return got

    # --- decoding -------------------------------------------------------------------------------
    def _decode_state(self, c: _Channel, data: bytes, error: int) -> ServoState:
        t = c.model.table
        start, _ = self._block(c)
        pos = decode_in_block(t, start, data, "present_position")
        vel = decode_in_block(t, start, data, "present_velocity")
        load = decode_in_block(t, start, data, "present_load")
        volts = decode_in_block(t, start, data, "present_voltage") / 10.0
        temp = float(decode_in_block(t, start, data, "present_temperature"))
        return ServoState(c.name, c.angles.to_degrees(pos), velocity_to_dps(vel, c.model, c.servo.direction),
                          c.servo.direction * load / c.load_full_scale, volts, temp,
                          alarms.decode(c.alarm_bits, alarms.FEETECH_ALARMS))

    def _note_alarms(self, c: _Channel, error: int) -> None:
        bits = error & 0x7F
        if bits != c.alarm_bits:
            log.warning("servo %r (ID %d) alarm: %s", c.name, c.id,
                        ", ".join(alarms.decode(bits, alarms.FEETECH_ALARMS)) or "cleared")
        c.alarm_bits = bits

    # --- connect-time preparation ---------------------------------------------------------------
    def _prepare(self, c: _Channel) -> None:
        """Answers on, Return Delay 0, position mode, speed limit in Goal Velocity (unless told only to
        look), and the position limits the goals must also respect."""
        c.load_full_scale = float(c.model.load_full_scale)  # type: ignore[arg-type]  # a number on Feetech
        if self.prepare:
            if self._read_raw(c, "response_status_level") == 0:
                raise BusError(f"servo {c.name!r}: Response Status Level is 0 (answers only READ/PING); the "
                               "driver needs 1 to confirm writes: set response_status_level to 1")
            if self._read_raw(c, "return_delay_time") != 0:
                self._write_register(c, c.model.table["return_delay_time"], 0)
                log.info("servo %r: Return Delay Time set to 0", c.name)
            if "operating_mode" in c.model.table and self._read_raw(c, "operating_mode") != 0:
                if self._read_raw(c, "torque_enable"):
                    raise BusError(f"servo {c.name!r} is not in position mode; release torque and set "
                                   "operating_mode 0")
                self._write_register(c, c.model.table["operating_mode"], 0)
            speed = min(dps_to_velocity(c.servo.max_speed_dps, c.model), c.model.max_velocity)
            self._write_register(c, c.model.table["goal_velocity"], speed)
        lo, hi = self._read_raw(c, "min_position_limit"), self._read_raw(c, "max_position_limit")
        if lo == 0 and hi == 0:
            raise BusError(f"servo {c.name!r} is in wheel mode (both position limits 0); set its limits")
        new_lo, new_hi = max(c.tick_lo, lo), min(c.tick_hi, hi)
        if new_lo > new_hi:
            raise BusError(f"servo {c.name!r}: calibrated range (ticks {c.tick_lo}..{c.tick_hi}) lies outside its "
                           f"position limits ({lo}..{hi}); recalibrate or widen the limits")
        c.tick_lo, c.tick_hi = new_lo, new_hi

    def _model_mismatch(self, wrong: list[str]) -> None:
        log.warning("%s: %s; driving them with the profile's model anyway", self.port_name, "; ".join(wrong))


def scan(port: str, ids: Iterable[int] = range(0, 253), bauds: Iterable[int] = FEETECH_SCAN_BAUDS,
         timeout_ms: float = 3.0) -> list[Found]:
    """PING every ID at every baud rate; the Model Number tells STS from SCS (byte order)."""
    found: list[Found] = []
    handler = _Port(port, timeout_ms)
    ph = scs.PacketHandler(0)  # byte order irrelevant: we decode the model number ourselves
    id_list = list(ids)
    known = models_of(("sts", "scs"))
    with temporary_port(handler, port, "scan"):
        for baud in bauds:
            if not handler.setBaudRate(baud):
                log.warning("feetech-servo-sdk cannot set %d baud; skipped", baud)
                continue
            handler.allowance_ms = timeout_ms + wire_time_s(8, baud) * 1e3 + MAX_RETURN_DELAY_MS
            wait_ms = handler.allowance_ms + wire_time_s(14, baud) * 1e3
            for sid in id_list:
                if isinstance(transact(ph, handler, sid, scs.INST_PING, [], 0, wait_ms), int):
                    continue
                reply = transact(ph, handler, sid, scs.INST_READ, [3, 2], 2, wait_ms)
                raw = b"\0\0" if isinstance(reply, int) else reply[0]
                match = next((m for m in known if int.from_bytes(raw, m.byteorder) == m.model_number), None)
                if match is not None:
                    found.append(Found(match.family, baud, sid, match.model_number, match.name))
                else:
                    found.append(Found("feetech", baud, sid, int.from_bytes(raw, "little"), None))
    return found


def probe(port: str, sid: int, baud: int, timeout_ms: float = 3.0, tries: int = 3) -> Probe:
    """PING one ID at one baud up to `tries` times (stopping at the first clean answer), counting clean
    and garbled (bad checksum) answers; a clean answer is followed by a read of the Model Number
    (little-endian here: the caller knows which byte order its model uses)."""
    handler = _Port(port, timeout_ms)
    ph = scs.PacketHandler(0)
    answered = garbled = 0
    number: int | None = None
    with temporary_port(handler, port, "probe"):
        if not handler.setBaudRate(baud):
            raise BusError(f"{port}: feetech-servo-sdk cannot set {baud} baud")
        handler.allowance_ms = timeout_ms + wire_time_s(8, baud) * 1e3 + MAX_RETURN_DELAY_MS
        wait_ms = handler.allowance_ms + wire_time_s(14, baud) * 1e3
        for _ in range(max(1, tries)):
            if answered:
                break
            pkt = [0xFF, 0xFF, sid, 2, scs.INST_PING, 0]
            try:
                if ph.txPacket(handler, pkt) != scs.COMM_SUCCESS:
                    continue
                handler.setPacketTimeoutMillis(wait_ms)
                while True:
                    rx, result = ph.rxPacket(handler)
                    if result == scs.COMM_SUCCESS and rx[scs.PKT_ID] == sid:
                        answered += 1
                        break
                    if result == scs.COMM_RX_CORRUPT:
                        garbled += 1
                        break
                    if result == scs.COMM_RX_TIMEOUT or handler.isPacketTimeout():
                        break
            finally:
                handler.is_using = False
        if answered:
            reply = transact(ph, handler, sid, scs.INST_READ, [3, 2], 2, wait_ms)
            if not isinstance(reply, int):
                number = int.from_bytes(reply[0], "little")
    return Probe(answered, garbled, number)
