"""Feetech FT-SCS protocol (STS and SCS servos) as a servo speaks it.

Packet: FF FF | ID | LEN | INST (or ERROR in a status) | PARAM… | CHECKSUM, with LEN = number of
parameters + 2 and CHECKSUM = ~(ID + LEN + INST + ΣPARAM) & 0xFF. There is no stuffing. A packet
with a bad checksum is ignored (no answer), as the servos do. Status packets carry the servo's
alarm bits in the error byte. SCS servos' firmware has no SYNC READ: they stay silent to it.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass

from animaface.sim.emulator.servo import EmulatedServo
from animaface.sim.emulator.wire import Reply, ServoProtocol, StreamParser

log = logging.getLogger(__name__)

BROADCAST_ID = 0xFE
PING, READ, WRITE, REG_WRITE, ACTION = 0x01, 0x02, 0x03, 0x04, 0x05
SYNC_READ, SYNC_WRITE = 0x82, 0x83


def checksum(body: bytes) -> int:
    """~(sum of ID, LEN, INST/ERROR and parameters) & 0xFF."""
    return ~sum(body) & 0xFF


def packet(servo_id: int, instruction: int, params: bytes = b"") -> bytes:
    """A complete FT-SCS packet (instruction or, with the error byte as `instruction`, status)."""
    body = bytes([servo_id, len(params) + 2, instruction]) + params
    return b"\xff\xff" + body + bytes([checksum(body)])


@dataclass(frozen=True)
class Instruction:
    id: int
    instruction: int
    params: bytes
    raw: bytes


class Parser(StreamParser):
    """FT-SCS instruction packets out of a byte stream; bad checksums and garbage are skipped."""

    header = b"\xff\xff"

    def cut(self) -> Instruction | None | bool:
        while len(self.buf) >= 3 and self.buf[2] == 0xFF:  # extra FF before the ID
            del self.buf[:1]
        if len(self.buf) < 4:
            return None
        length = self.buf[3]
        if length < 2:
            del self.buf[:2]
            return False
        total = length + 4
        if len(self.buf) < total:
            return None
        raw = bytes(self.buf[:total])
        if checksum(raw[2:-1]) != raw[-1]:
            log.debug("bad checksum, ignored: %s", raw.hex(" "))
            del self.buf[:2]
            return False
        del self.buf[:total]
        return Instruction(raw[2], raw[4], raw[5:-1], raw)


class FeetechProtocol(ServoProtocol):
    """Executes FT-SCS instructions against a set of servos and composes their answers."""

    name = "feetech"

    def __init__(self) -> None:
        self.parser = Parser()

    def _reply(self, s: EmulatedServo, params: bytes = b"") -> list[Reply]:
        return self.answer(s, packet(s.id, s.status_error(), params))

    def handle(self, pkt: Instruction, servos: Mapping[int, EmulatedServo]) -> list[Reply]:
        inst, p = pkt.instruction, pkt.params
        if pkt.id == BROADCAST_ID:
            return self._broadcast(inst, p, servos)
        s = servos.get(pkt.id)
        if s is None:
            return []
        if inst == PING:
            return self._reply(s)
        if inst == READ and len(p) == 2:
            _, data = s.read(p[0], p[1])
            return self._reply(s, data)
        answer = s.answers("other")  # decided before the instruction changes the response level
        if inst in (WRITE, REG_WRITE) and len(p) >= 2:
            if inst == WRITE:
                s.write(p[0], bytes(p[1:]))
            else:
                s.registered = (p[0], bytes(p[1:]))
            return self._reply(s) if answer else []
        if inst == ACTION:
            self._action(s)
            return self._reply(s) if answer else []
        return []

    @staticmethod
    def _action(s: EmulatedServo) -> None:
        if s.registered is not None:
            address, data = s.registered
            s.registered = None
            s.write(address, data)

    def _broadcast(self, inst: int, p: bytes, servos: Mapping[int, EmulatedServo]) -> list[Reply]:
        if inst == WRITE and len(p) >= 2:
            for s in servos.values():
                s.write(p[0], bytes(p[1:]))
        elif inst == ACTION:
            for s in servos.values():
                self._action(s)
        elif inst == SYNC_WRITE and len(p) >= 2:
            address, length = p[0], p[1]
            step = 1 + length
            rest = p[2:]
            for i in range(0, len(rest) - step + 1, step):
                s = servos.get(rest[i])
                if s is not None:
                    s.write(address, bytes(rest[i + 1:i + step]))
        elif inst == SYNC_READ and len(p) >= 2:
            address, length = p[0], p[1]
            out: list[Reply] = []
            for sid in p[2:]:
                s = servos.get(sid)
                if s is None or not s.model.supports_sync_read:
                    continue
                _, data = s.read(address, length)
                out += self._reply(s, data)
            return out
        return []
