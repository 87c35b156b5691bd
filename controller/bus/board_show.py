"""A standalone show for the PWM bridge: a baked plan's servo commands in the board's own flash
format (firmware/core/show.h), as an Intel HEX file that avrdude writes beside the firmware
(`-D`: no chip erase). The board then plays the show on its trigger input with no computer
attached; its cue output starts the show's sound on a player of its own (docs/firmware.md,
"Standalone shows").

The goals are the ones `play` would send: each command clamped to the servo's calibrated range and
turned into ticks by its angle map. The board checks each against the channel's limits again.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from dynamixel_sdk.protocol2_packet_handler import Protocol2PacketHandler
from intelhex import IntelHex

from animaface.controller.bake import Plan
from animaface.controller.bus.tables import PWM_BRIDGE
from animaface.controller.bus.units import AngleMap
from animaface.controller.errors import AnimafaceError
from animaface.controller.files import output_file

MAGIC = b"AFS1"
HEADER = struct.Struct("<4sBBHIII")  # magic, columns, flags, 0, period µs, rows, sound at µs
LOOP = 1


@dataclass(frozen=True)
class Board:
    """Where a board keeps a show (firmware/avr/common.c has the same figures) and its pins."""

    name: str
    mcu: str
    show_address: int
    show_bytes: int
    channels: int
    trigger_pin: str
    cue_pin: str


BOARDS = {
    "mega": Board("mega", "atmega2560", 0x20000, 0x3E000 - 0x20000, 12, "D22", "D23"),
    "uno": Board("uno", "atmega328p", 0x4800, 0x7E00 - 0x4800, 18, "D2", "D3"),
}


@dataclass(frozen=True)
class ShowImage:
    """A show as the board stores it, and what it holds."""

    data: bytes
    board: Board
    servos: tuple[str, ...]
    rows: int
    period_s: float
    sound_at_s: float
    loop: bool

    @property
    def seconds(self) -> float:
        return self.rows * self.period_s


def show_image(plan: Plan, board: Board, loop: bool = False) -> ShowImage:
    """The plan's commands as the board's show: one row of Goal Position ticks per control cycle."""
    head = plan.head
    not_bridge = [s.name for s in head.servos if s.model != PWM_BRIDGE.name]
    if not_bridge:
        raise AnimafaceError(f"head {head.name!r}: {', '.join(not_bridge)} not PWM-BRIDGE channels; a standalone "
                             "show is for a head on the PWM bridge (docs/firmware.md)")
    if len(head.servos) > board.channels:
        raise AnimafaceError(f"head {head.name!r} has {len(head.servos)} servos; the {board.name} board has "
                             f"{board.channels} channels")
    period_us = round(plan.period_s * 1e6)
    rows, columns = plan.commands.shape
    ticks = np.empty((rows, columns), dtype="<u2")
    for k, servo in enumerate(head.servos):
        angles = AngleMap.for_servo(servo, PWM_BRIDGE)
        lo, hi = angles.tick_range(servo.min_deg, servo.max_deg)
        deg = np.clip(plan.commands[:, k].astype(np.float64), servo.min_deg, servo.max_deg)
        raw = angles.center + angles.homing_offset + angles.direction * deg / angles.deg_per_tick
        ticks[:, k] = np.clip(np.rint(raw), lo, hi)
    sound_at_us = max(0, round(-plan.t0_s * 1e6))  # row 0 is at t0_s (the lead), the sound at 0
    body = (HEADER.pack(MAGIC, columns, LOOP if loop else 0, 0, period_us, rows, sound_at_us)
            + bytes(s.id for s in head.servos) + ticks.tobytes())
    data = body + struct.pack("<H", Protocol2PacketHandler().updateCRC(0, body, len(body)))  # Protocol 2.0's CRC-16
    if len(data) > board.show_bytes:
        most = (board.show_bytes - HEADER.size - columns - 2) // (2 * columns) * plan.period_s
        raise AnimafaceError(f"the show is {rows * plan.period_s:.1f} s of {columns} servos ({len(data)} bytes); the "
                             f"{board.name} board holds {board.show_bytes} bytes of show, {math.floor(most)} s of "
                             f"{columns} servos: shorten it, or use a Mega")
    return ShowImage(data, board, head.servo_names, rows, plan.period_s, sound_at_us / 1e6, loop)


def write_show_hex(image: ShowImage, path: str | Path, inputs: tuple[Path, ...] = ()) -> Path:
    """The image as Intel HEX at the board's show address (what `avrdude -D -U flash:w:FILE:i` takes),
    written whole or not at all."""
    hexfile = IntelHex()
    hexfile.frombytes(image.data, offset=image.board.show_address)
    with output_file(path, inputs=inputs) as tmp:
        hexfile.write_hex_file(str(tmp))
    return Path(path)
