"""Dynamixel Protocol 2.0 as a servo speaks it: framing, CRC-16, byte stuffing, instructions.

Packet: FF FF FD 00 | ID | LEN_L LEN_H | INST | PARAM… | CRC_L CRC_H, where LEN counts INST,
the (stuffed) parameters and the CRC, and the CRC-16 (polynomial 0x8005, initial 0, not
reflected) covers everything from the header to the last parameter *after* stuffing. Stuffing:
wherever FF FF FD appears in INST/PARAM, an extra FD follows it, so that a receiver can always
find packet starts. The parser here is strict: an unstuffed FF FF FD inside a packet means the
packet was cut short and a new one starts there, as the protocol intends.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass

from animaface.sim.emulator.servo import (
    CRC_ERROR,
    DATA_LENGTH_ERROR,
    INSTRUCTION_ERROR,
    RESULT_OK,
    EmulatedServo,
)
from animaface.sim.emulator.wire import Reply, ServoProtocol, StreamParser

log = logging.getLogger(__name__)

HEADER = b"\xff\xff\xfd\x00"
BROADCAST_ID = 0xFE
MAX_PACKET = 1024

PING, READ, WRITE, REG_WRITE, ACTION, FACTORY_RESET, REBOOT, CLEAR = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06, 0x08, 0x10
STATUS = 0x55
SYNC_READ, SYNC_WRITE, FAST_SYNC_READ = 0x82, 0x83, 0x8A
BULK_READ, BULK_WRITE, FAST_BULK_READ = 0x92, 0x93, 0x9A


def _crc_table() -> tuple[int, ...]:
    table = []
    for i in range(256):
        crc = i << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return tuple(table)


_CRC_TABLE = _crc_table()


def crc16(data: bytes | bytearray, crc: int = 0) -> int:
    """Dynamixel Protocol 2.0 CRC-16 of `data` (continuing from `crc`)."""
    for b in data:
        crc = ((crc << 8) ^ _CRC_TABLE[((crc >> 8) ^ b) & 0xFF]) & 0xFFFF
    return crc


def stuff(body: bytes) -> bytes:
    """Insert FD after every FF FF FD in an instruction+parameter body."""
    out = bytearray()
    for i, b in enumerate(body):
        out.append(b)
        if b == 0xFD and i >= 2 and body[i - 1] == 0xFF and body[i - 2] == 0xFF:
            out.append(0xFD)
    return bytes(out)


def unstuff(body: bytes) -> bytes:
    """Remove the FD that stuffing added after each FF FF FD."""
    out = bytearray()
    i, n = 0, len(body)
    while i < n:
        out.append(body[i])
        if body[i] == 0xFD and i >= 2 and body[i - 1] == 0xFF and body[i - 2] == 0xFF \
                and i + 1 < n and body[i + 1] == 0xFD:
            i += 2  # keep one FD, drop the stuffed one
            continue
        i += 1
    return bytes(out)


def unstuffed_header_at(body: bytes, complete: bool) -> int:
    """Index of an FF FF FD in a packet body that stuffing would have followed by FD, or -1.

    With `complete` False the body may still grow, so a pattern at its very end is not judged.
    """
    i = body.find(b"\xff\xff\xfd")
    while i >= 0:
        after = i + 3
        if after < len(body):
            if body[after] != 0xFD:
                return i
            i = body.find(b"\xff\xff\xfd", after + 1)
            continue
        return i if complete else -1
    return -1


def packet(servo_id: int, instruction: int, params: bytes = b"", *, stuffed: bool = True) -> bytes:
    """A complete Protocol 2.0 packet."""
    body = bytes([instruction]) + params
    if stuffed:
        body = stuff(body)
    length = len(body) + 2
    head = HEADER + bytes([servo_id, length & 0xFF, length >> 8]) + body
    crc = crc16(head)
    return head + bytes([crc & 0xFF, crc >> 8])


def status(servo_id: int, error: int, params: bytes = b"") -> bytes:
    """A status packet (instruction 0x55), stuffed."""
    return packet(servo_id, STATUS, bytes([error]) + params)


@dataclass(frozen=True)
class Instruction:
    """One received instruction packet, unstuffed."""

    id: int
    instruction: int
    params: bytes
    raw: bytes
    crc_ok: bool = True


class Parser(StreamParser):
    """Protocol 2.0 instruction packets out of a byte stream (unstuffed, CRC checked)."""

    header = HEADER

    def cut(self) -> Instruction | None | bool:
        if len(self.buf) < 7:
            return None
        length = self.buf[5] | (self.buf[6] << 8)
        if length < 3 or length > MAX_PACKET:
            del self.buf[:1]
            return False
        total = 7 + length
        have = min(total - 2, len(self.buf))
        inner = unstuffed_header_at(bytes(self.buf[7:have]), complete=have == total - 2)
        if inner >= 0:
            log.debug("dropping a packet cut by an unstuffed header: %s", self.buf[:7 + inner].hex(" "))
            del self.buf[:7 + inner]
            return False
        if len(self.buf) < total:
            return None
        raw = bytes(self.buf[:total])
        del self.buf[:total]
        crc_ok = crc16(raw[:-2]) == (raw[-2] | (raw[-1] << 8))
        body = unstuff(raw[7:-2])
        return Instruction(raw[4], body[0], body[1:], raw, crc_ok)


class DynamixelProtocol(ServoProtocol):
    """Executes Protocol 2.0 instructions against a set of servos and composes their answers."""

    name = "dynamixel"

    def __init__(self, reboot_s: float = 0.05) -> None:
        self.reboot_s = reboot_s
        self.parser = Parser()

    # --- helpers -------------------------------------------------------------------------------
    def _reply(self, servo: EmulatedServo, result: int, params: bytes = b"") -> list[Reply]:
        return self.answer(servo, status(servo.id, servo.status_error() | result, params))

    def handle(self, pkt: Instruction, servos: Mapping[int, EmulatedServo]) -> list[Reply]:
        """Execute one instruction; the replies come back in the order they go on the wire."""
        unicast = servos.get(pkt.id)
        if not pkt.crc_ok:
            return self._reply(unicast, CRC_ERROR) if unicast is not None else []
        inst, p = pkt.instruction, pkt.params
        if pkt.id == BROADCAST_ID:
            return self._broadcast(inst, p, servos)
        if unicast is None:
            return []
        s = unicast
        if inst == PING:
            return self._reply(s, RESULT_OK, _ping_params(s))
        if inst == READ:
            if len(p) != 4:
                return self._reply(s, DATA_LENGTH_ERROR) if s.answers("read") else []
            result, data = s.read(p[0] | p[1] << 8, p[2] | p[3] << 8)
            return self._reply(s, result, data if result == RESULT_OK else b"") if s.answers("read") else []
        answer = s.answers("other")  # decided before the instruction changes Status Return Level
        if inst in (WRITE, REG_WRITE):
            if len(p) < 3:
                return self._reply(s, DATA_LENGTH_ERROR) if answer else []
            address, data = p[0] | p[1] << 8, bytes(p[2:])
            if inst == WRITE:
                result = s.write(address, data)
            else:
                result = s.check_write(address, data)
                if result == RESULT_OK:
                    s.registered = (address, data)
                    s.set_register("registered_instruction", 1)
            return self._reply(s, result) if answer else []
        if inst == ACTION:
            result = self._action(s)
            return self._reply(s, result) if answer else []
        if inst == REBOOT:
            replies = self._reply(s, RESULT_OK) if answer else []
            s.reboot(self.reboot_s)
            return replies
        return self._reply(s, INSTRUCTION_ERROR) if answer else []

    @staticmethod
    def _action(s: EmulatedServo) -> int:
        if s.registered is None:
            return INSTRUCTION_ERROR
        address, data = s.registered
        s.registered = None
        result = s.write(address, data)
        s.set_register("registered_instruction", 0)
        return result

    def _broadcast(self, inst: int, p: bytes, servos: Mapping[int, EmulatedServo]) -> list[Reply]:
        if inst == PING:
            out: list[Reply] = []
            for sid in sorted(servos):
                out += self._reply(servos[sid], RESULT_OK, _ping_params(servos[sid]))
            return out
        if inst == WRITE and len(p) >= 3:
            for s in servos.values():
                s.write(p[0] | p[1] << 8, bytes(p[2:]))
            return []
        if inst == ACTION:
            for s in servos.values():
                if s.registered is not None:
                    self._action(s)
            return []
        if inst == REBOOT:
            for s in servos.values():
                s.reboot(self.reboot_s)
            return []
        if inst in (SYNC_READ, FAST_SYNC_READ, SYNC_WRITE) and len(p) >= 4:
            address, length = p[0] | p[1] << 8, p[2] | p[3] << 8
            rest = p[4:]
            if inst == SYNC_WRITE:
                step = 1 + length
                for i in range(0, len(rest) - step + 1, step):
                    s = servos.get(rest[i])
                    if s is not None:
                        s.write(address, bytes(rest[i + 1:i + step]))
                return []
            requests = [(sid, address, length) for sid in rest]
            return self._reads(requests, servos, fast=inst == FAST_SYNC_READ)
        if inst in (BULK_READ, FAST_BULK_READ):
            requests = [(p[i], p[i + 1] | p[i + 2] << 8, p[i + 3] | p[i + 4] << 8) for i in range(0, len(p) - 4, 5)]
            return self._reads(requests, servos, fast=inst == FAST_BULK_READ)
        if inst == BULK_WRITE:
            i = 0
            while i + 5 <= len(p):
                sid, address, length = p[i], p[i + 1] | p[i + 2] << 8, p[i + 3] | p[i + 4] << 8
                s = servos.get(sid)
                if s is not None:
                    s.write(address, bytes(p[i + 5:i + 5 + length]))
                i += 5 + length
            return []
        return []

    def _reads(self, requests: list[tuple[int, int, int]], servos: Mapping[int, EmulatedServo],
               fast: bool) -> list[Reply]:
        """SYNC/BULK READ: each listed servo answers in the listed order; FAST: one joint packet."""
        if not fast:
            out: list[Reply] = []
            for sid, address, length in requests:
                s = servos.get(sid)
                if s is None:
                    continue
                result, data = s.read(address, length)
                out += self._reply(s, result, data if result == RESULT_OK else b"")
            return out
        return self._fast_reads(requests, servos)

    @staticmethod
    def _fast_reads(requests: list[tuple[int, int, int]], servos: Mapping[int, EmulatedServo]) -> list[Reply]:
        """FAST SYNC/BULK READ: the servos build one status packet (ID FE) together, each appending
        ERR, ID, data and the running CRC; a servo that does not answer leaves it cut short."""
        if not requests:
            return []
        length = 1 + sum(n + 4 for _, _, n in requests)
        head = bytearray(HEADER + bytes([BROADCAST_ID, length & 0xFF, length >> 8, STATUS]))
        delay = 0.0
        extra = 0.0
        complete = True
        for k, (sid, address, n) in enumerate(requests):
            s = servos.get(sid)
            if s is None or not s.model.supports_fast_sync_read or s.faults.take_drop():
                complete = False  # absent, old firmware (does not know the instruction), or lost
                break
            result, data = s.read(address, n)
            if k == 0:
                delay = s.return_delay_s
            extra = max(extra, s.faults.take_delay())
            head += bytes([s.status_error() | result, sid]) + (data if result == RESULT_OK else bytes(n))
            crc = crc16(head)
            if s.faults.take_corrupt():
                crc ^= 0xFFFF
            head += bytes([crc & 0xFF, crc >> 8])
        if len(head) == 8:
            return []
        if not complete:
            log.debug("fast read cut short after %d bytes", len(head))
        return [Reply(bytes(head), delay, extra)]


def _ping_params(s: EmulatedServo) -> bytes:
    number = s.get_register("model_number")
    return bytes([number & 0xFF, number >> 8, s.get_register("firmware_version")])
