"""The serial-bus logic every vendor-SDK driver shares (Dynamixel and Feetech).

Names → IDs, degrees → ticks inside the calibrated range, fault tracking and recovery, port
loss and reconnection, safe shutdown, the context manager. A subclass talks its protocol
through the hooks at the end of `SerialBus`.
"""

from __future__ import annotations

import logging
import math
import select
import termios
import threading
import time
from collections.abc import Iterable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Self

import serial

from animaface.calibration.profile import HeadProfile, Servo
from animaface.controller.bus.base import ServoState
from animaface.controller.bus.tables import ControlTable, Register, ServoModel
from animaface.controller.bus.tables import model as lookup_model
from animaface.controller.bus.units import AngleMap, wire_time_s
from animaface.controller.errors import BusError

log = logging.getLogger(__name__)

PORT_ERRORS: tuple[type[BaseException], ...] = (serial.SerialException, OSError, termios.error)
"""What pyserial raises when the adapter disappears."""

MAX_RETURN_DELAY_MS = 254 * 2e-3  # the largest Return Delay Time (254 × 2 µs), both vendors


@dataclass(frozen=True)
class Found:
    """A servo that answered a scan."""

    protocol: str  # "2.0", "sts" or "scs"
    baud: int
    id: int
    model_number: int
    model: str | None  # None when the model number is not one we have a table for


@dataclass(frozen=True)
class Probe:
    """What PINGs of one ID at one baud rate got back (see the drivers' `probe`).

    `garbled` counts answers that failed their CRC/checksum: on a bus where nothing else is wrong,
    that is two servos with the same ID answering at once.
    """

    answered: int  # clean answers
    garbled: int
    model_number: int | None = None  # from a clean answer


@dataclass
class _Channel:
    """Per-servo state the driver keeps: identity, conversions, limits, last goal, health."""

    servo: Servo
    model: ServoModel
    angles: AngleMap
    tick_lo: int
    tick_hi: int
    last_goal: int | None = None
    last_state: ServoState | None = None
    faulted: bool = False
    alarm_bits: int = 0
    alarm_read_at: float = -math.inf
    load_full_scale: float = 1000.0

    @property
    def id(self) -> int:
        return self.servo.id

    @property
    def name(self) -> str:
        return self.servo.name


class SerialBus:
    """What a vendor-SDK bus does regardless of protocol: names → IDs, degrees → ticks, safety
    clamping, fault tracking and recovery, port loss, context manager. Subclasses talk the protocol."""

    family: tuple[str, ...] = ()
    status_overhead = 0  # bytes of a status packet besides its parameters
    kind = ""

    def __init__(self, profile: HeadProfile, *, port: str | None = None, baud: int | None = None,
                 latency_timer_ms: float = 1.0, retries: int = 1, probe_interval_s: float = 0.1,
                 cycle_budget_s: float | None = None, shutdown_settle_s: float = 0.5,
                 reconnect_interval_s: float = 0.5, prepare: bool = True) -> None:
        if profile.bus.kind != self.kind:
            raise BusError(f"head {profile.name!r} has a {profile.bus.kind} bus; use the {profile.bus.kind} driver "
                           f"(this one drives {self.kind})")
        self.profile = profile
        self.port_name = port or profile.bus.port or ""
        if not self.port_name:
            raise BusError(f"head {profile.name!r}: no serial port; set bus.port in the profile or pass --port")
        self.baud = baud or profile.bus.baud
        self.retries = max(0, retries)
        self.probe_interval_s = probe_interval_s
        self.cycle_budget_s = cycle_budget_s if cycle_budget_s is not None else 0.7 * profile.control_period_s
        self.shutdown_settle_s = shutdown_settle_s
        self.reconnect_interval_s = reconnect_interval_s
        self.prepare = prepare  # False: connect() only reads (monitor); True: also Return Delay 0, speed limit…
        self.allowance_ms = min(profile.bus.timeout_ms, 2.0 * latency_timer_ms + 1.0)
        self._channels: dict[str, _Channel] = {}
        for s in profile.servos:
            m = lookup_model(s.model)
            if m.family not in self.family:
                raise BusError(f"servo {s.name!r} is a {m.name}, which the {self.kind} driver cannot drive")
            angles = AngleMap.for_servo(s, m)
            lo, hi = angles.tick_range(s.min_deg, s.max_deg)
            self._channels[s.name] = _Channel(s, m, angles, lo, hi)
        self._by_id = {c.id: c for c in self._channels.values()}
        self._lock = threading.RLock()
        self._connected = False
        self._port_lost_at: float | None = None
        self._last_reconnect_try = -math.inf
        self._torque: set[str] = set()
        self._probe_cursor = 0
        self._last_probe = -math.inf
        self._return_delay_ms = 0.0
        self.stats = {"cycles": 0, "retries": 0, "timeouts": 0, "corrupt": 0, "recovered": 0}

    # --- the Bus seam ---------------------------------------------------------------------------
    @property
    def servo_names(self) -> tuple[str, ...]:
        return tuple(self._channels)

    @property
    def faulted(self) -> tuple[str, ...]:
        """Servos that stopped answering (probed every `probe_interval_s`, picked up when they answer)."""
        return tuple(n for n, c in self._channels.items() if c.faulted)

    def connect(self) -> None:
        """Open the port, check every servo answers with the profile's model, prepare the servos."""
        with self._lock:
            self._close_port()
            self._port_lost_at = None
            self._open_port()
            self._return_delay_ms = MAX_RETURN_DELAY_MS  # until the servos' own settings are read
            self._set_port_allowance()
            try:
                self._check_servos()
                for c in self._channels.values():
                    self._prepare(c)
                self._return_delay_ms = max((self._read_raw(c, "return_delay_time") * c.model.return_delay_unit_us
                                             for c in self._channels.values()), default=0.0) / 1000.0
                self._set_port_allowance()
                for c in self._channels.values():
                    c.last_goal = self._read_raw(c, "present_position")
            except BaseException:
                self._close_port()
                raise
            self._connected = True
            log.info("%s bus on %s at %d baud: %s", self.kind, self.port_name, self.baud, ", ".join(self._channels))

    def close(self) -> None:
        """Release the port (call safe_shutdown first if the servos were driven)."""
        with self._lock:
            self._connected = False
            self._close_port()

    def ping(self, name: str) -> bool:
        """True when the named servo answers a PING."""
        c = self._channel(name)
        with self._lock:
            self._ensure_port()
            for _ in range(1 + self.retries):
                with self._io():
                    if self._ping_id(c.id) is not None:
                        return True
            return False

    def read(self, name: str, register: str) -> int:
        """Read one register by name, raw units (signed where the register is)."""
        c = self._channel(name)
        with self._lock:
            self._ensure_port()
            return self._read_raw(c, register)

    def write(self, name: str, register: str, value: int) -> None:
        """Write one register by name, raw units; EEPROM writes follow the servo family's rules."""
        c = self._channel(name)
        reg = self._register(c, register)
        if reg.access == "R":
            raise BusError(f"servo {c.name!r}: {reg.name} is read-only")
        if not reg.in_range(int(value)):
            raise BusError(f"servo {c.name!r}: {value} is out of range for {reg.name} "
                           f"({reg.lo if reg.lo is not None else '…'}..{reg.hi if reg.hi is not None else '…'})")
        with self._lock:
            self._ensure_port()
            self._write_register(c, reg, int(value))
            if reg.name == "torque_enable":
                (self._torque.add if value else self._torque.discard)(c.name)

    def sync_write_goal(self, targets_deg: Mapping[str, float]) -> None:
        """All goals of this cycle in one SYNC WRITE; clamped to [min_deg, max_deg], NaN holds the last goal."""
        goals: dict[int, int] = {}
        for name, deg in targets_deg.items():
            c = self._channel(name)
            ticks = self._goal_ticks(c, deg)
            if ticks is not None:
                goals[c.id] = ticks
        if not goals:
            return
        with self._lock:
            self._ensure_port()
            with self._io():
                self._send_goals(goals)
            for sid, ticks in goals.items():
                self._by_id[sid].last_goal = ticks

    def sync_read_state(self) -> dict[str, ServoState]:
        """Present state of every servo: one SYNC READ of the healthy ones, one retry for those that
        did not answer (within the cycle budget), then a probe of one faulted servo now and then."""
        with self._lock:
            self._ensure_port()
            t0 = time.monotonic()
            self.stats["cycles"] += 1
            healthy = [c for c in self._channels.values() if not c.faulted]
            got: dict[int, tuple[bytes, int]] = {}
            deadline = t0 + self.cycle_budget_s
            with self._io():
                if healthy:
                    got.update(self._read_states(healthy))
                for _ in range(self.retries):
                    missing = [c for c in healthy if c.id not in got]
                    if not missing or time.monotonic() + self._read_s(missing) > deadline:
                        break
                    self.stats["retries"] += len(missing)
                    got.update(self._read_states(missing, fast=False))
                for c in healthy:
                    if c.id not in got:
                        c.faulted = True
                        log.warning("servo %r (ID %d) stopped answering on %s; driving the others",
                                    c.name, c.id, self.port_name)
                self._probe(got, deadline)
                states = {c.name: self._state(c, got.get(c.id)) for c in self._channels.values()}
            return states

    def set_torque(self, enabled: bool, names: tuple[str, ...] | None = None) -> None:
        """Enable or release torque; on enable the hold-goal becomes the present position."""
        chans = [self._channel(n) for n in (names if names is not None else self.servo_names)]
        failed: list[str] = []
        with self._lock:
            self._ensure_port()
            for c in chans:
                try:
                    self._write_register(c, self._register(c, "torque_enable"), 1 if enabled else 0)
                except BusError as err:
                    log.warning("%s", err)
                    failed.append(c.name)
                    continue
                if enabled:
                    self._torque.add(c.name)
                    try:
                        c.last_goal = self._read_raw(c, "present_position")
                    except BusError:
                        pass
                else:
                    self._torque.discard(c.name)
        if failed:
            raise BusError(f"{self.port_name}: could not {'enable' if enabled else 'release'} torque on "
                           f"{', '.join(failed)}; check power and wiring of those servos")

    def safe_shutdown(self) -> None:
        """Neutral, wait (bounded) until there, torque off. Never raises: a gone servo is only logged."""
        with self._lock:
            if not self._connected:
                return
            try:
                self.sync_write_goal({c.name: c.servo.neutral_deg for c in self._channels.values()})
                deadline = time.monotonic() + self.shutdown_settle_s
                while self._torque and time.monotonic() < deadline:
                    states = self.sync_read_state()
                    if all(s.faulted or n not in self._torque
                           or abs(s.position_deg - self._channels[n].servo.neutral_deg) < 1.5
                           for n, s in states.items()):
                        break
                    time.sleep(0.01)
            except BusError as err:
                log.warning("safe shutdown: could not move to neutral: %s", err)
            for c in self._channels.values():
                try:
                    self._write_register(c, self._register(c, "torque_enable"), 0)
                    self._torque.discard(c.name)
                except BusError as err:
                    log.warning("safe shutdown: %s", err)

    def __enter__(self) -> Self:
        self.connect()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        try:
            if self._torque:
                self.safe_shutdown()
        finally:
            self.close()

    # --- extras -------------------------------------------------------------------------------
    def reconnect(self) -> None:
        """Reopen the port now (after a USB adapter came back)."""
        with self._lock:
            self._close_port()
            self._open_port()
            self._port_lost_at = None
            self._set_port_allowance()

    # --- shared helpers -----------------------------------------------------------------------
    def _channel(self, name: str) -> _Channel:
        try:
            return self._channels[name]
        except KeyError:
            raise BusError(f"no servo named {name!r} on this bus; it has {', '.join(self._channels)}") from None

    @staticmethod
    def _register(c: _Channel, register: str) -> Register:
        try:
            return c.model.table[register]
        except KeyError as err:
            raise BusError(f"servo {c.name!r} ({c.model.name}): {err.args[0]}") from None

    def _goal_ticks(self, c: _Channel, deg: float) -> int | None:
        """Degrees → ticks inside the calibrated range; NaN keeps the last goal."""
        if deg is None or math.isnan(deg):
            return c.last_goal
        deg = min(max(float(deg), c.servo.min_deg), c.servo.max_deg)
        return min(max(c.angles.to_ticks(deg), c.tick_lo), c.tick_hi)

    def _state(self, c: _Channel, reply: tuple[bytes, int] | None) -> ServoState:
        if reply is None:
            prev = c.last_state
            c.last_state = ServoState(c.name, prev.position_deg if prev else float("nan"),
                                      0.0, prev.load if prev else 0.0,
                                      prev.voltage_v if prev else float("nan"),
                                      prev.temperature_c if prev else float("nan"),
                                      prev.alarms if prev else (), faulted=True)
            return c.last_state
        data, error = reply
        c.last_state = self._decode_state(c, data, error)
        return c.last_state

    def _read_s(self, chans: list[_Channel]) -> float:
        """Worst-case seconds of reading these servos' state (what a retry or probe may cost)."""
        _, length = self._block(chans[0])
        n = len(chans)
        if n > 1 and self._can_group(chans[0]):
            return self._wait_ms(14 + n, n * (self.status_overhead + length), n) / 1000.0
        return n * self._wait_ms(14, self.status_overhead + length, 1) / 1000.0

    def _can_group(self, c: _Channel) -> bool:
        """Whether several of these servos can be read in one SYNC READ."""
        return True

    def _probe(self, got: dict[int, tuple[bytes, int]], deadline: float) -> None:
        """Every `probe_interval_s`, ask the faulted servos (one plain SYNC READ for all, so a bus-wide
        hiccup heals at once) whether they are back, when the cycle has time left."""
        down = [c for c in self._channels.values() if c.faulted]
        now = time.monotonic()
        if not down or now - self._last_probe < self.probe_interval_s:
            return
        if self._probe_cursor % 4 == 3:  # now and then one at a time, in case a group read upsets one
            down = [down[(self._probe_cursor // 4) % len(down)]]
        if now + self._read_s(down) > deadline:
            down = down[:1]
            if now + self._read_s(down) > deadline:
                return
        self._last_probe = now
        self._probe_cursor += 1
        back = self._read_states(down, fast=False)
        for c in down:
            if c.id in back:
                c.faulted = False
                got[c.id] = back[c.id]
                self.stats["recovered"] += 1
                log.info("servo %r (ID %d) answers again", c.name, c.id)

    def _ensure_port(self) -> None:
        if self._port_lost_at is None:
            return
        now = time.monotonic()
        if now - self._last_reconnect_try < self.reconnect_interval_s:
            raise BusError(f"{self.port_name}: port is gone; reconnect the USB adapter (retrying every "
                           f"{self.reconnect_interval_s:g} s)")
        self._last_reconnect_try = now
        self.reconnect()  # raises BusError while the port is still gone
        log.info("%s: port is back", self.port_name)

    @contextmanager
    def _io(self) -> Iterator[None]:
        """Turn serial failures into one BusError naming the port; never leave the SDK 'busy'."""
        try:
            yield
        except PORT_ERRORS as err:
            self._port_lost_at = time.monotonic()
            self._last_reconnect_try = self._port_lost_at
            self._close_port()
            raise BusError(f"{self.port_name}: port lost ({err}); check the USB cable and adapter; "
                           "the bus reconnects when it is back") from None
        finally:
            port = getattr(self, "port", None)
            if port is not None:
                port.is_using = False

    def _wait_ms(self, tx_bytes: int, rx_bytes: int, replies: int) -> float:
        """How long to wait for answers: wire time both ways, return delays, USB allowance."""
        return (wire_time_s(tx_bytes + rx_bytes, self.baud) * 1e3 + replies * self._return_delay_ms
                + self.allowance_ms)

    def _read_raw(self, c: _Channel, register: str) -> int:
        reg = self._register(c, register)
        data = self._read_bytes(c, reg.address, reg.size)
        return c.model.table.decode(reg, data)

    def _read_bytes(self, c: _Channel, address: int, length: int) -> bytes:
        for _ in range(1 + self.retries):
            with self._io():
                reply = self._read_id(c.id, address, length)
                if reply is not None:
                    self._note_alarms(c, reply[1])
            if reply is not None:
                return reply[0]
        raise BusError(f"servo {c.name!r} (ID {c.id}) on {self.port_name}: no answer to a read; "
                       "check its cable and power, or run `animaface bus scan`")

    def _check_servos(self) -> None:
        missing: list[str] = []
        wrong: list[str] = []
        for c in self._channels.values():
            number = None
            for _ in range(1 + self.retries):
                with self._io():
                    number = self._ping_id(c.id)
                if number is not None:
                    break
            if number is None:
                missing.append(f"{c.name} (ID {c.id})")
            elif number != c.model.model_number:
                wrong.append(f"{c.name} (ID {c.id}) reads model number {number}, not {c.model.model_number} "
                             f"({c.model.name})")
        if missing:
            raise BusError(f"{self.port_name} at {self.baud} baud: no answer from {', '.join(missing)}; check "
                           "power and wiring, or find them with `animaface bus scan --port "
                           f"{self.port_name}`")
        if wrong:
            self._model_mismatch(wrong)

    def _model_mismatch(self, wrong: list[str]) -> None:
        raise BusError(f"{self.port_name}: {'; '.join(wrong)}; fix the model in the head profile")

    def wire_time_bound_s(self) -> float:
        """The least bus time one control cycle can take: the goals' SYNC WRITE, the state SYNC READ
        and its answers, byte after byte at the baud rate, plus the servos' return delays."""
        c = next(iter(self._channels.values()))
        _, length = self._block(c)
        tx, rx, replies = self._cycle_bytes(len(self._channels), c.model.table["goal_position"].size, length)
        return wire_time_s(tx + rx, self.baud) + replies * self._return_delay_ms / 1e3

    # --- protocol hooks -----------------------------------------------------------------------
    # port handling, the same for both SDKs: only the port class and the words differ
    port_class: type = object  # the SDK PortHandler subclass (`_Port`) of the driver
    adapter = "the USB adapter"  # named in the error when the port cannot be opened
    baud_hint = ""  # the bauds the SDK can set, for the error when it cannot set ours
    allowance_packet_bytes = 0  # a status header's bytes, added to every wait

    def _open_port(self) -> None:
        port = self.port_class(self.port_name, self.allowance_ms)
        try:
            if not port.setBaudRate(self.baud):
                raise BusError(f"{self.port_name}: {self.baud} baud is not one the {self.kind} SDK can set; "
                               f"use {self.baud_hint}")
        except PORT_ERRORS as err:
            raise BusError(f"{self.port_name}: cannot open ({err}); check {self.adapter} is plugged in and the "
                           "path (ls /dev/serial/by-id/)") from None
        self.port = port

    def _close_port(self) -> None:
        if self.port is not None and self.port.is_open:
            try:
                self.port.closePort()
            except PORT_ERRORS:
                pass
        self.port = None

    def _set_port_allowance(self) -> None:
        if self.port is not None:
            self.port.allowance_ms = (self.allowance_ms + self._return_delay_ms
                                      + wire_time_s(self.allowance_packet_bytes, self.baud) * 1e3)

    def _need_port(self) -> Any:
        if self.port is None:
            raise BusError(f"{self.port_name}: bus is not connected; call connect() first")
        return self.port

    def _ping_id(self, sid: int) -> int | None:
        raise NotImplementedError

    def _read_id(self, sid: int, address: int, length: int) -> tuple[bytes, int] | None:
        raise NotImplementedError

    def _write_register(self, c: _Channel, reg: Register, value: int) -> None:
        raise NotImplementedError

    def _send_goals(self, goals: dict[int, int]) -> None:
        raise NotImplementedError

    def _read_states(self, chans: list[_Channel], fast: bool = True) -> dict[int, tuple[bytes, int]]:
        raise NotImplementedError

    def _block(self, c: _Channel) -> tuple[int, int]:
        raise NotImplementedError

    def _cycle_bytes(self, n: int, goal_size: int, state_size: int) -> tuple[int, int, int]:
        """(bytes sent, bytes received, status packets) of one cycle with n servos."""
        raise NotImplementedError

    def _decode_state(self, c: _Channel, data: bytes, error: int) -> ServoState:
        raise NotImplementedError

    def _note_alarms(self, c: _Channel, error: int) -> None:
        raise NotImplementedError

    def _prepare(self, c: _Channel) -> None:
        raise NotImplementedError


def state_block(table: ControlTable, names: Iterable[str]) -> tuple[int, int]:
    """(start address, length) of the contiguous block that holds the named registers."""
    regs = [table[n] for n in names]
    start = min(r.address for r in regs)
    return start, max(r.end for r in regs) - start


def decode_in_block(table: ControlTable, block_start: int, data: bytes, name: str) -> int:
    """One register's value out of a block read starting at `block_start`."""
    r = table[name]
    return table.decode(r, data[r.address - block_start:r.end - block_start])


def wait_read(port: Any, length: int) -> bytes:
    """An SDK readPort that blocks (up to the packet timeout, 1 ms at a time) instead of spinning.

    The SDKs poll a non-blocking port in a tight loop until their packet timeout; that burns a
    core and, in one process with the emulator, starves the emulator's thread of the GIL. Waiting
    in select() for input costs no latency: it returns as soon as a byte arrives.
    """
    data = port.ser.read(length)
    if data or length <= 0:
        return bytes(data)
    remaining_s = (port.packet_timeout - port.getTimeSinceStart()) / 1000.0
    if remaining_s > 0:
        select.select([port.ser.fileno()], [], [], min(remaining_s, 0.001))
        data = port.ser.read(length)
    return bytes(data)


@contextmanager
def temporary_port(handler: Any, port: str, verb: str) -> Iterator[Any]:
    """A port opened for one scan or probe: serial failures become one BusError, and it is closed after."""
    try:
        yield handler
    except PORT_ERRORS as err:
        raise BusError(f"{port}: cannot {verb} ({err}); check the adapter and the path") from None
    finally:
        if handler.is_open:
            handler.closePort()
