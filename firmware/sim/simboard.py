"""The simulated bridge board from Python: `simboard` (harness.c) started and stopped, and its scope
log read back — pin pulses, PCA9685 outputs, and the host's bytes as the packets they make.

Shared by tests/test_firmware_sim.py, bench_board.py and play_through.py. Every time here is in AVR
cycles (16 a µs), which the simulation makes deterministic whatever the machine's load.
"""

from __future__ import annotations

import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dynamixel_sdk.protocol2_packet_handler import Protocol2PacketHandler

from animaface.controller.bus.dynamixel import DynamixelBus
from animaface.controller.bus.tables import model as lookup_model
from animaface.controller.bus.units import AngleMap
from animaface.controller.errors import BusError
from animaface.controller.profile import HeadProfile, Servo

CPU_HZ = 16_000_000
CYC_US = CPU_HZ // 1_000_000
ELF = {"atmega2560": "bridge_mega.elf", "atmega328p": "bridge_uno.elf"}
HEADER = b"\xff\xff\xfd\x00"
INST_WRITE = 0x03
INST_SYNC_WRITE = 0x83
GOAL_POSITION = (116, 4)  # address, size (the X series', the bridge's)
TORQUE_ENABLE = 64


@dataclass(frozen=True)
class Packet:
    """One instruction packet the board received whole, with a good CRC, unstuffed."""

    cycle: int  # its last byte reached the UART
    id: int
    instruction: int
    params: bytes
    start: int  # its first byte did
    size: int  # bytes on the wire, stuffing included


class SimBoard:
    """One simulated board: the harness process, its pty (a symlink), its log and its EEPROM file.
    Starting waits until the AVR has run (the harness logs simulated time every 10 ms)."""

    def __init__(self, build: Path, mcu: str, folder: Path, *extra: str, start: bool = True) -> None:
        if mcu not in ELF:
            raise ValueError(f"mcu {mcu!r}: the boards are {', '.join(ELF)}")
        self.folder = folder
        self.link = folder / "tty"
        self.logfile = folder / "board.log"
        self.eeprom = folder / "eeprom.bin"
        self.output = folder / "board.out"
        self.mcu = mcu
        self.args = [str(build / "simboard"), "--mcu", mcu, "--elf", str(build / ELF[mcu]), "--eeprom",
                     str(self.eeprom), "--log", str(self.logfile), "--link", str(self.link), *extra]
        self.proc: subprocess.Popen[str] | None = None
        if start:
            self.start()

    def start(self) -> None:
        with open(self.output, "a") as out:  # a file: a full pipe would stall the simulation
            self.proc = subprocess.Popen(self.args, stdout=out, stderr=subprocess.STDOUT, text=True)
        deadline = time.monotonic() + 30
        while not self.link.exists() or not self.logfile.exists() or "S " not in self.logfile.read_text():
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.proc.kill()
                self.proc.wait()
                raise RuntimeError(f"simboard did not start: {self.output.read_text()}")
            time.sleep(0.02)

    def stop(self) -> None:
        """Power off: the harness flushes its log and saves the EEPROM on SIGTERM."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.proc = None

    def power_cycle(self) -> None:
        self.stop()
        self.start()

    def __enter__(self) -> SimBoard:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.stop()

    # --- what the scope saw ---------------------------------------------------------------------
    def lines(self) -> list[list[str]]:
        """The log's whole lines: the harness may be writing the last one."""
        text = self.logfile.read_text()
        return [ln.split() for ln in text[:text.rfind("\n") + 1].splitlines() if ln.strip()]

    def now(self) -> int:
        """The latest cycle the log shows (pin edges and host bytes alike)."""
        return max((int(f[1]) for f in self.lines()), default=0)

    def pulses(self, channel: int) -> list[tuple[int, float]]:
        """(rise cycle, width µs) of every complete pulse on a timer pin."""
        return pulses(self.lines(), channel)

    def pca(self, channel: int) -> list[tuple[int, float]]:
        """(cycle, width µs) of every change of a PCA9685 output."""
        return [(int(f[1]), int(f[3]) / 1000.0) for f in self.lines() if f[0] == "P" and int(f[2]) == channel]

    def packets(self) -> list[Packet]:
        """Every instruction packet the host sent, in order."""
        return packets(self.lines())

    def received(self, match: Callable[[Packet], bool], after: int = 0, timeout_s: float = 30.0) -> int:
        """Cycle at which the latest packet `match` accepts (and later than cycle `after`) reached the board,
        once its log shows one: the host's port, the harness and the log each may lag on a busy machine,
        so a test waits for what it sent rather than taking the last byte it finds."""
        found: list[int] = []

        def seen() -> bool:
            found[:] = [p.cycle for p in self.packets() if p.cycle > after and match(p)]
            return bool(found)

        self.wait_for(seen, timeout_s)
        return found[-1]

    def wait_for(self, what: Callable[[], bool], timeout_s: float = 20.0) -> None:
        deadline = time.monotonic() + timeout_s
        while not what():
            if time.monotonic() > deadline:
                raise AssertionError("the simulated board did not get there in time")
            time.sleep(0.05)

    def wait_until(self, cycle: int, timeout_s: float = 20.0) -> None:
        """Until the simulation has passed `cycle` (its log shows a later event)."""
        self.wait_for(lambda: self.now() > cycle, timeout_s)


def pulses(lines: list[list[str]], channel: int) -> list[tuple[int, float]]:
    """(rise cycle, width µs) of every complete pulse on a timer pin, from a log's lines."""
    out: list[tuple[int, float]] = []
    rise: int | None = None
    for f in lines:
        if f[0] == "E" and int(f[2]) == channel:
            cycle, level = int(f[1]), int(f[3])
            if level == 1:
                rise = cycle
            elif rise is not None:
                out.append((rise, (cycle - rise) / CYC_US))
                rise = None
    return out


def packets(lines: list[list[str]]) -> list[Packet]:
    """Every instruction packet the host sent, from a log's lines (see `decode`)."""
    return decode([(int(f[1]), int(f[2])) for f in lines if f[0] == "R"])


def decode(stream: list[tuple[int, int]]) -> list[Packet]:
    """Protocol 2.0 packets in a byte stream of (cycle, byte): found by their header, kept when their
    CRC (dynamixel_sdk's own) is right, byte stuffing removed; anything else is skipped."""
    ph = Protocol2PacketHandler()
    data = bytes(b for _, b in stream)
    out: list[Packet] = []
    i = data.find(HEADER)
    while 0 <= i and i + 7 <= len(data):
        end = i + 7 + (data[i + 5] | data[i + 6] << 8)
        raw = list(data[i:end])
        if end <= len(data) and end - i >= 10 and ph.updateCRC(0, raw, len(raw) - 2) == raw[-2] | raw[-1] << 8:
            plain = ph.removeStuffing(raw)
            n = plain[5] | plain[6] << 8
            out.append(Packet(stream[end - 1][0], plain[4], plain[7], bytes(plain[8:8 + n - 3]),  # n: inst, params, CRC
                              stream[i][0], end - i))
            i = data.find(HEADER, end)
        else:
            i = data.find(HEADER, i + 1)
    return out


def sync_writes(pkts: list[Packet], address: int, size: int) -> list[tuple[int, dict[int, int]]]:
    """(cycle, {id: value}) of every SYNC WRITE of `size`-byte values at `address` (little endian)."""
    out = []
    for p in pkts:
        if p.instruction != INST_SYNC_WRITE or len(p.params) < 4:
            continue
        if (p.params[0] | p.params[1] << 8, p.params[2] | p.params[3] << 8) != (address, size):
            continue
        body = p.params[4:]
        values = {body[k]: int.from_bytes(body[k + 1:k + 1 + size], "little", signed=True)
                  for k in range(0, len(body) - size, size + 1)}
        out.append((p.cycle, values))
    return out


def animaface_command() -> list[str]:
    """The `animaface` console script of this Python's environment (what a user types)."""
    here = Path(sys.executable).parent / "animaface"
    found = str(here) if here.exists() else shutil.which("animaface")
    if found is None:
        raise RuntimeError("no animaface command in this environment; pip install -e . first")
    return [found]


def connected(profile: HeadProfile, port: str | None = None, tries: int = 3, **options: Any) -> DynamixelBus:
    """A connected DynamixelBus (`options` go to it). On a heavily loaded machine the simulation can sit
    on answers past even generous waits while it starts, so connect() is given `tries` chances; a
    board that does not answer at all still fails."""
    for attempt in range(tries):
        bus = DynamixelBus(profile, port=port, **options)
        try:
            bus.connect()
            return bus
        except BusError:
            bus.close()
            if attempt == tries - 1:
                raise
            time.sleep(0.2)
    raise AssertionError("unreachable")


def goals_are(goals: dict[int, int]) -> Callable[[Packet], bool]:
    """Matches a SYNC WRITE of goal positions that carries these {id: ticks} (and maybe others)."""
    def match(p: Packet) -> bool:
        got = sync_writes([p], *GOAL_POSITION)
        return bool(got) and all(got[0][1].get(i) == t for i, t in goals.items())
    return match


def writes(sid: int, address: int, value: int, size: int = 1) -> Callable[[Packet], bool]:
    """Matches a WRITE of `value` at `address` to servo `sid`."""
    data = value.to_bytes(size, "little", signed=value < 0)
    return lambda p: p.instruction == INST_WRITE and p.id == sid and p.params == bytes([address & 0xFF, address >> 8]) + data


def goal_ticks(servo: Servo, deg: float) -> int:
    """The Goal Position DynamixelBus sends a bridge channel for `deg`: clamped to the servo's limits,
    then to the ticks inside them."""
    amap = AngleMap.for_servo(servo, lookup_model("PWM-BRIDGE"))
    lo, hi = amap.tick_range(servo.min_deg, servo.max_deg)
    return min(max(amap.to_ticks(min(max(deg, servo.min_deg), servo.max_deg)), lo), hi)
