"""What protocols hand the wire: replies with their waits, and a pseudo-terminal to put them on."""

from __future__ import annotations

import array
import fcntl
import logging
import os
import termios
import tty
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

from animaface.controller.errors import AnimafaceError

if TYPE_CHECKING:
    from animaface.sim.emulator.servo import EmulatedServo

log = logging.getLogger(__name__)

_TCGETS2 = 0x802C542A  # Linux: struct termios2 with c_ispeed/c_ospeed (custom baud rates)
_SPEEDS = {getattr(termios, f"B{b}"): b for b in (
    9600, 19200, 38400, 57600, 115200, 230400, 460800, 500000, 576000, 921600, 1000000, 1152000,
    1500000, 2000000, 2500000, 3000000, 3500000, 4000000) if hasattr(termios, f"B{b}")}


@dataclass(frozen=True)
class Reply:
    """Bytes one servo puts on the wire, with the waits before them."""

    data: bytes
    return_delay_s: float
    extra_delay_s: float = 0.0  # a fault: this reply comes late without holding up the others


class Instruction(Protocol):
    """One received instruction packet: whom it is for, what it asks, its bytes as received."""

    id: int
    instruction: int
    params: bytes
    raw: bytes


class StreamParser:
    """Turns a byte stream into instruction packets, resynchronising on garbage. A protocol says how
    a packet starts (`header`) and how to cut one from the buffer (`cut`)."""

    header: bytes = b""

    def __init__(self) -> None:
        self.buf = bytearray()

    def feed(self, data: bytes) -> Iterator[Instruction]:
        self.buf += data
        while True:
            start = self.buf.find(self.header)
            if start < 0:  # keep a possible start of a header for the next bytes
                keep = next((k for k in range(len(self.header) - 1, 0, -1) if self.buf.endswith(self.header[:k])), 0)
                del self.buf[:len(self.buf) - keep]
                return
            del self.buf[:start]
            got = self.cut()
            if got is None:
                return  # a packet still coming
            if got is not False:
                yield got

    def cut(self) -> Instruction | None | bool:
        """The packet at the start of `buf` (removed from it), None if it is not all in yet, or False
        when the bytes were not one (the protocol dropped what it had to, to look again)."""
        raise NotImplementedError


class ServoProtocol:
    """What both emulated protocols share: their parser, and a servo's answer with its faults
    (dropped, corrupted, late) applied."""

    name = ""
    parser: StreamParser

    def feed(self, data: bytes) -> Iterator[Instruction]:
        return self.parser.feed(data)

    @staticmethod
    def answer(servo: "EmulatedServo", packet: bytes) -> list[Reply]:
        """The servo's status packet as it goes on the wire (or not at all), with its waits."""
        if servo.faults.take_drop():
            return []
        if servo.faults.take_corrupt():
            packet = packet[:-1] + bytes([packet[-1] ^ 0xFF])
        return [Reply(packet, servo.return_delay_s, servo.faults.take_delay())]


class PtyPair:
    """A raw pseudo-terminal: the client (vendor SDK over pyserial) opens `path`, we serve the master.

    We keep our own handle on the slave side so the pair survives clients closing and reopening
    it (pyserial reopens on every baud change), and so we can read the baud rate the client set,
    which decides which emulated servos hear it. `link` optionally names a stable symlink.
    """

    def __init__(self, link: str | Path | None = None) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.master)
        tty.setraw(self.slave)
        os.set_blocking(self.master, False)
        self.device = os.ttyname(self.slave)
        self.link = Path(link) if link is not None else None
        if self.link is not None:
            try:
                if self.link.is_symlink() and os.readlink(self.link).startswith("/dev/pts/"):
                    self.link.unlink()  # an emulator's link left behind (killed with SIGKILL)
                self.link.symlink_to(self.device)
            except OSError as err:
                self.close()
                what = "exists and is not an emulator's link" if self.link.exists() or self.link.is_symlink() else err.strerror
                raise AnimafaceError(f"{self.link}: {what}; give --link a path of its own (it is made and removed "
                                     "by the emulator)") from None

    @property
    def path(self) -> str:
        """What a client opens: the symlink when there is one, else the /dev/pts device."""
        return str(self.link) if self.link is not None else self.device

    def line_baud(self) -> int:
        """The baud rate the client configured on its side (0 when unknown)."""
        try:
            buf = array.array("I", [0] * 11)
            fcntl.ioctl(self.slave, _TCGETS2, buf, True)
            speed = buf[10]
            if speed:
                return int(speed)
        except OSError:
            pass
        try:
            return _SPEEDS.get(termios.tcgetattr(self.slave)[5], 0)
        except termios.error:
            return 0

    def close(self) -> None:
        """Close both ends; clients then read EIO, as from an unplugged adapter."""
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass
        if self.link is not None:
            try:
                if os.readlink(self.link) == self.device:  # still ours: another emulator may have taken it
                    self.link.unlink()
            except OSError:
                pass
