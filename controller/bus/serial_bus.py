"""The serial-bus driver every vendor SDK shares (Dynamixel and Feetech): the base class.

Names → IDs, degrees → ticks inside the calibrated range, transactions on a `Link` (replies
matched to their requests, drains after timeouts), SYNC READ and SYNC WRITE, retries within the
cycle budget, fault tracking and recovery, torque-loss detection, port loss and reconnection,
safe shutdown, scanning. A vendor subclass declares what differs: its SDK and packet layout
(a `Wire`), its state block, how it prepares a servo and reads its alarms.
"""

from __future__ import annotations

import logging
import math
import termios
import threading
import time
from collections.abc import Iterable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from types import ModuleType, TracebackType
from typing import Any, ClassVar, Self

import serial

from animaface.controller.profile import HeadProfile, Servo
from animaface.controller.bus import alarms
from animaface.controller.bus.base import BusReport, Found, Probe, ServoState
from animaface.controller.bus.link import Link, Reply, Wire
from animaface.controller.bus.tables import Register, ServoModel
from animaface.controller.bus.tables import model as lookup_model
from animaface.controller.bus.units import AngleMap, velocity_to_dps, wire_time_s
from animaface.controller.errors import BusError
from animaface.controller.stopping import signals_held

log = logging.getLogger(__name__)

PORT_ERRORS: tuple[type[BaseException], ...] = (serial.SerialException, OSError, termios.error)
"""What pyserial raises when the adapter disappears."""

MAX_RETURN_DELAY_MS = 254 * 2e-3  # the largest Return Delay Time (254 × 2 µs), both vendors
BROADCAST_ID = 0xFE  # both protocols
INST_PING, INST_READ, INST_WRITE = 0x01, 0x02, 0x03  # both protocols
INST_SYNC_READ, INST_SYNC_WRITE = 0x82, 0x83
CONFIRM_TRIES = 3  # reads of a value that must be confirmed: two must agree within this many
SCAN_LAST_QUIET_MS = 20.0  # after a baud's last PING, how long the line must be quiet (USB latency timer 16 ms)


PROBE_OVERDUE_S = 1.0
"""A faulted servo is probed at least this often, even when the probe's wait does not fit in a cycle
(an adapter's long latency timer): it costs one late cycle a second, and the servo comes back."""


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
    torque_checked_at: float = -math.inf
    load_full_scale: float = 1000.0
    settings: tuple[int, bytes] | None = None  # while connecting: (address, bytes) of its settings, confirmed

    @property
    def id(self) -> int:
        return self.servo.id

    @property
    def name(self) -> str:
        return self.servo.name


class SerialBus:
    """What a vendor-SDK bus does regardless of protocol; subclasses declare the protocol."""

    # --- what a vendor declares ---------------------------------------------------------------
    kind: ClassVar[str] = ""
    family: ClassVar[tuple[str, ...]] = ()
    sdk: ClassVar[ModuleType]  # dynamixel_sdk or scservo_sdk
    port_class: ClassVar[type]  # the SDK PortHandler subclass (see `sdk_port`)
    adapter: ClassVar[str] = "the USB adapter"  # named in the error when the port cannot be opened
    baud_hint: ClassVar[str] = ""  # the bauds the SDK can set, for the error when it cannot set ours
    request_overhead: ClassVar[int] = 0  # bytes of an instruction packet besides its parameters
    status_overhead: ClassVar[int] = 0  # bytes of a status packet besides its parameters
    ping_params: ClassVar[int] = 0  # parameters of a PING's status packet
    state_registers: ClassVar[tuple[str, ...]] = ()  # read back every cycle (besides the load register)
    voltage_register: ClassVar[str] = ""
    alarm_table: ClassVar[tuple[alarms.Alarm, ...]] = ()
    scan_bauds: ClassVar[tuple[int, ...]] = ()
    model_address: ClassVar[int] = 0  # of the Model Number register, the same in every table of the family
    connect_settings: ClassVar[tuple[str, ...]] = ()  # what `connect` reads confirmed: one block per servo

    def __init__(self, profile: HeadProfile, *, port: str | None = None, baud: int | None = None,
                 latency_timer_ms: float | None = None, retries: int = 1, probe_interval_s: float = 0.1,
                 cycle_budget_s: float | None = None, shutdown_settle_s: float = 0.5,
                 reconnect_interval_s: float = 0.5, torque_check_interval_s: float = 0.5,
                 prepare: bool = True, allowance_ms: float | None = None) -> None:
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
        self.torque_check_interval_s = torque_check_interval_s
        self.prepare = prepare  # False: connect() only reads (monitor); True: also Return Delay 0, speed limit…
        timer = profile.bus.latency_timer_ms if latency_timer_ms is None else latency_timer_ms
        # the wait beyond wire time for an answer (and the quiet that drains a late one): the adapter's
        # latency timer twice over, within the profile's timeout, unless the caller sizes it itself
        self.allowance_ms = (allowance_ms if allowance_ms is not None
                             else min(profile.bus.timeout_ms, 2.0 * timer + 1.0))
        self._channels: dict[str, _Channel] = {}
        for s in profile.servos:
            m = lookup_model(s.model)
            if m.family not in self.family:
                raise BusError(f"servo {s.name!r} is a {m.name}, which the {self.kind} driver cannot drive")
            angles = AngleMap.for_servo(s, m)
            lo, hi = angles.tick_range(s.min_deg, s.max_deg)
            self._channels[s.name] = _Channel(s, m, angles, lo, hi)
        self._by_id = {c.id: c for c in self._channels.values()}
        self._table_size = max(c.model.table.size for c in self._channels.values()) if self._channels else 256
        self._lock = threading.RLock()
        self._connected = False
        self.port: Any = None
        self.link: Link | None = None
        self._port_lost_at: float | None = None
        self._last_reconnect_try = -math.inf
        self._torque: set[str] = set()
        self._probe_cursor = 0
        self._torque_cursor = 0
        self._last_probe = -math.inf
        self._return_delay_ms = 0.0
        self.stats: dict[str, int] = {"cycles": 0, "retries": 0, "timeouts": 0, "corrupt": 0, "late": 0,
                                      "drains": 0, "widened": 0, "recovered": 0, "torque_lost": 0,
                                      "torque_restored": 0}
        self.torque_lost: dict[str, int] = {}
        self.torque_restored: dict[str, int] = {}

    # --- the Bus seam ---------------------------------------------------------------------------
    @property
    def servo_names(self) -> tuple[str, ...]:
        return tuple(self._channels)

    @property
    def faulted(self) -> tuple[str, ...]:
        """Servos that stopped answering (probed every `probe_interval_s`, picked up when they answer)."""
        return tuple(n for n, c in self._channels.items() if c.faulted)

    @property
    def torque_on(self) -> tuple[str, ...]:
        """Servos the driver has enabled and not seen lose their torque."""
        return tuple(n for n in self._channels if n in self._torque)

    def connect(self) -> None:
        """Open the port, check every servo answers with the profile's model, prepare the servos."""
        with self._lock:
            self._close_port()
            self._port_lost_at = None
            self._open_port()
            self._return_delay_ms = MAX_RETURN_DELAY_MS  # until the servos' own settings are read
            try:
                self._check_servos()
                for c in self._channels.values():
                    c.settings = self._confirmed_settings(c)
                    self._prepare(c)
                self._return_delay_ms = max((self._read_confirmed(c, "return_delay_time") * c.model.return_delay_unit_us
                                             for c in self._channels.values()), default=0.0) / 1000.0
                for c in self._channels.values():
                    c.last_goal = self._read_raw(c, "present_position")
            except BaseException:
                self._close_port()
                raise
            finally:
                for c in self._channels.values():
                    c.settings = None  # read afresh after connect
            self._connected = True
            log.info("%s bus on %s at %d baud: %s", self.kind, self.port_name, self.baud, ", ".join(self._channels))

    def close(self) -> None:
        """Release the port (call safe_shutdown first if the servos were driven)."""
        with self._lock:
            self._connected = False
            self._close_port()

    def ping(self, name: str) -> bool:
        """True when the named servo answers (a read of its model number)."""
        c = self._channel(name)
        with self._lock:
            self._ensure_port()
            try:
                self._read_bytes(c, *self._span(c, "model_number"))
            except BusError:
                return False
            return True

    def read(self, name: str, register: str) -> int:
        """Read one register by name, raw units (signed where the register is)."""
        c = self._channel(name)
        with self._lock:
            self._ensure_port()
            return self._read_raw(c, register)

    def read_confirmed(self, name: str, register: str) -> int:
        """Read a register until two reads agree: for values that are trusted or reported (limits,
        IDs, model numbers), so a line glitch cannot pass for the servo's setting."""
        c = self._channel(name)
        with self._lock:
            self._ensure_port()
            return self._read_confirmed(c, register)

    def write(self, name: str, register: str, value: int) -> None:
        """Write one register by name, raw units; EEPROM writes are read back before they count."""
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

    def write_unanswered(self, name: str, register: str, value: int) -> None:
        """Write a register without waiting for its status packet: for a new ID or baud rate, whose
        answer (if any) comes from the servo's new identity. The caller finds the servo again there."""
        c = self._channel(name)
        reg = self._register(c, register)
        if not reg.in_range(int(value)):
            raise BusError(f"servo {c.name!r}: {value} is out of range for {reg.name}")
        with self._lock:
            self._ensure_port()
            with self._io():
                params = self.wire.field(reg.address) + list(c.model.table.encode(reg, int(value)))
                if self._link().transmit(self.wire.request(c.id, INST_WRITE, params)) != self.wire.ok:
                    raise BusError(f"{self.port_name}: could not send the {reg.name} write to servo {c.name!r}")
                self.port.ser.flush()

    def read_block(self, name: str, address: int, length: int) -> bytes:
        """`length` bytes of the named servo's control table from `address`, in one READ: registers
        that change together (a clock and its period start) then come from one moment. Retried and
        matched to its request like every read; a BusError when no answer comes."""
        c = self._channel(name)
        if length < 1 or address < 0 or address + length > c.model.table.size:
            raise BusError(f"servo {c.name!r} ({c.model.name}): no block of {length} bytes at {address} in its "
                           f"control table ({c.model.table.size} bytes)")
        with self._lock:
            self._ensure_port()
            return self._read_bytes(c, address, length)

    def sync_write_block(self, address: int, size: int, data: Mapping[str, bytes]) -> None:
        """One SYNC WRITE of `size` raw bytes at `address` to each named servo: registers that must
        change together (a timed frame's play time and goal). The block must cover whole writable
        registers; it is a broadcast, so nothing answers it."""
        entries: dict[int, bytes] = {}
        for name, raw in data.items():
            c = self._channel(name)
            regs = c.model.table.overlapping(address, size)
            if (not regs or regs[0].address != address or regs[-1].end != address + size
                    or any(r.access == "R" for r in regs)):
                raise BusError(f"servo {c.name!r} ({c.model.name}): {size} bytes at {address} are not whole "
                               "writable registers")
            if len(raw) != size:
                raise BusError(f"servo {c.name!r}: {len(raw)} bytes given for a {size}-byte block at {address}")
            entries[c.id] = bytes(raw)
        if not entries:
            return
        with self._lock:
            self._ensure_port()
            with self._io():
                self._sync_write(address, size, entries)

    def goal_ticks(self, name: str, deg: float) -> int | None:
        """The Goal Position `sync_write_goal` sends the named servo for `deg`: clamped to its calibrated
        range and position limits (NaN: the last goal sent, None before any)."""
        return self._goal_ticks(self._channel(name), deg)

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
        """Present state of every servo: one SYNC READ of the healthy ones; the ones that did not
        answer are asked again (after the line is drained) while the cycle budget has room, then
        marked faulted; a faulted servo is probed now and then, and one torque-on servo's torque
        is checked every `torque_check_interval_s`."""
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
                        if not self.faulted:
                            self._last_probe = time.monotonic()  # the first probe waits its interval
                        c.faulted = True
                        log.warning("servo %r (ID %d) stopped answering on %s; driving the others",
                                    c.name, c.id, self.port_name)
                self._probe(got, deadline)
                self._check_torque_now_and_then(deadline)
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
                    c.torque_checked_at = time.monotonic()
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
        """Neutral, wait (bounded) until there, torque off. Never raises: a gone servo is only logged;
        a stop signal meanwhile is held until the torque is off."""
        with signals_held(), self._lock:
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

    def report(self) -> BusReport:
        """Counters and torque events so far, for a command's end report."""
        return BusReport(dict(self.stats), dict(self.torque_lost), dict(self.torque_restored), self.faulted)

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

    def wire_time_bound_s(self) -> float:
        """The least bus time one control cycle can take: the goals' SYNC WRITE, the state SYNC READ
        and its answers, byte after byte at the baud rate, plus the servos' return delays."""
        c = next(iter(self._channels.values()))
        _, length = self._block(c)
        tx, rx, replies = self._cycle_bytes(len(self._channels), c.model.table["goal_position"].size, length)
        return wire_time_s(tx + rx, self.baud) + replies * self._return_delay_ms / 1e3

    # --- scanning (no profile: a port, IDs and bauds) ---------------------------------------------
    @classmethod
    def scan(cls, port: str, ids: Iterable[int] = range(0, 253), bauds: Iterable[int] | None = None,
             timeout_ms: float = 3.0) -> list[Found]:
        """PING every ID at every baud rate; servos at unexpected IDs or bauds show up.

        `timeout_ms` is the wait beyond wire time for each PING; an absent ID costs about that much.
        Each ID is asked once per baud, so a PING answer that comes late (during a later ID's wait)
        still says which servo is there: every PING answer heard at a baud counts. Then each found
        servo's Model Number is read.
        """
        found: list[Found] = []
        id_list = list(ids)
        with cls._scanning(port, "scan") as (handler, link):
            for baud in (cls.scan_bauds if bauds is None else bauds):
                if not handler.setBaudRate(baud):
                    log.warning("%s SDK cannot set %d baud; skipped", cls.kind, baud)
                    continue
                wait_ms = cls._scan_wait_ms(timeout_ms, baud)
                link.strays = []
                heard: set[int] = set()
                for sid in id_list:
                    if cls._scan_ping(link, sid, wait_ms, drain=False) is not None:
                        heard.add(sid)
                link.drain(max(wait_ms, SCAN_LAST_QUIET_MS))
                heard |= {sid for sid, n in link.strays if n == cls.ping_params and sid in id_list}
                link.strays = None
                for sid in sorted(heard, key=id_list.index):
                    number, model = cls._scan_model(link, sid, wait_ms)
                    found.append(Found(model.protocol if model else cls.kind, baud, sid, number,
                                       model.name if model else None))
        return found

    @classmethod
    def probe(cls, port: str, sid: int, baud: int, timeout_ms: float = 3.0, tries: int = 3) -> Probe:
        """PING one ID at one baud up to `tries` times (stopping at the first clean answer), counting
        clean and garbled answers: scan drops garbled ones, which is what two servos sharing an ID
        produce. A clean answer is followed by a read of the Model Number (decoded in the byte
        order of the model it matches; little-endian when it matches none)."""
        answered = 0
        number: int | None = None
        with cls._scanning(port, "probe") as (handler, link):
            if not handler.setBaudRate(baud):
                raise BusError(f"{port}: the {cls.kind} SDK cannot set {baud} baud")
            wait_ms = cls._scan_wait_ms(timeout_ms, baud)
            for _ in range(max(1, tries)):
                if cls._scan_ping(link, sid, wait_ms, drain=True) is not None:
                    answered = 1
                    number, _ = cls._scan_model(link, sid, wait_ms)
                    break
            garbled = link.stats["corrupt"]
        return Probe(answered, garbled, number)

    @classmethod
    @contextmanager
    def _scanning(cls, port: str, verb: str) -> Iterator[tuple[Any, Link]]:
        """A port opened for one scan or probe: serial failures become one BusError, and it is closed after."""
        handler = cls.port_class(port)
        link = Link(cls.new_wire(), handler, {})
        try:
            yield handler, link
        except PORT_ERRORS as err:
            raise BusError(f"{port}: cannot {verb} ({err}); check the adapter and the path") from None
        finally:
            if handler.is_open:
                handler.closePort()

    @classmethod
    def _scan_wait_ms(cls, timeout_ms: float, baud: int) -> float:
        """A PING's wire time both ways, a servo's largest Return Delay Time, and `timeout_ms`."""
        return (timeout_ms + wire_time_s(cls.request_overhead + cls.status_overhead + cls.ping_params, baud) * 1e3
                + MAX_RETURN_DELAY_MS)

    @classmethod
    def _scan_ping(cls, link: Link, sid: int, wait_ms: float, drain: bool) -> Reply | None:
        if link.transmit(link.wire.request(sid, INST_PING, [])) != link.wire.ok:
            return None
        return link.collect({sid: cls.ping_params}, wait_ms, drain=drain).get(sid)

    @classmethod
    def _scan_model(cls, link: Link, sid: int, wait_ms: float) -> tuple[int, ServoModel | None]:
        """The model number of a servo that answered a PING (read, a few tries), and our model of it."""
        for _ in range(3):
            reply = link.read(sid, INST_READ, cls.model_address, 2, wait_ms)
            if reply is not None:
                return cls._identify(reply.params)
        return -1, None

    @classmethod
    def _identify(cls, raw: bytes) -> tuple[int, ServoModel | None]:
        """A Model Number register's two bytes → (the number, our model of it or None)."""
        raise NotImplementedError

    @classmethod
    def new_wire(cls) -> Wire:
        """The vendor's packet layout on its SDK."""
        raise NotImplementedError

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

    def _span(self, c: _Channel, register: str) -> tuple[int, int]:
        reg = self._register(c, register)
        return reg.address, reg.size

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
        data, _ = reply
        c.last_state = self._decode_state(c, data)
        return c.last_state

    def _block(self, c: _Channel) -> tuple[int, int]:
        """(start address, length) of the state block read back every cycle."""
        return c.model.table.span((c.model.load_register,) + self.state_registers)

    def _decode_state(self, c: _Channel, data: bytes) -> ServoState:
        t = c.model.table
        start, _ = self._block(c)
        pos = t.decode_at(start, data, "present_position")
        vel = t.decode_at(start, data, "present_velocity")
        load = t.decode_at(start, data, c.model.load_register)
        volts = t.decode_at(start, data, self.voltage_register) / 10.0
        temp = float(t.decode_at(start, data, "present_temperature"))
        return ServoState(c.name, c.angles.to_degrees(pos), velocity_to_dps(vel, c.model, c.servo.direction),
                          c.servo.direction * load / c.load_full_scale, volts, temp,
                          alarms.decode(c.alarm_bits, self.alarm_table))

    def _read_s(self, chans: list[_Channel]) -> float:
        """Worst-case seconds of reading these servos' state now (what a retry or probe may cost):
        the drain a miss left due, then the waits (one per servo where they cannot be grouped)."""
        _, length = self._block(chans[0])
        n = len(chans)
        due = self.link.quiet_left_s() if self.link is not None else 0.0
        if n > 1 and self._can_group(chans[0]):
            wait, _ = self._wait_ms(self.request_overhead + 4 + n, n * (self.status_overhead + length), n)
            return due + wait / 1000.0
        wait, quiet = self._wait_ms(self.request_overhead + 4, self.status_overhead + length, 1)
        return due + (n * wait + (n - 1) * quiet) / 1000.0

    def _can_group(self, c: _Channel) -> bool:
        """Whether several of these servos can be read in one SYNC READ."""
        return c.model.supports_sync_read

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
            if now - self._last_probe <= PROBE_OVERDUE_S:
                down = down[:1]
                if now + self._read_s(down) > deadline:
                    return
            elif not self._can_group(down[0]):
                down = down[:1]
            # (a probe that never fits a cycle — slow waits — still runs once a second: one late cycle,
            # and it asks every faulted servo when one SYNC READ can: the wait is about one servo's, and
            # a bus-wide hiccup heals at once instead of a servo a second)
        self._last_probe = now
        self._probe_cursor += 1
        back = self._read_states(down, fast=False)
        for c in down:
            if c.id in back:
                c.faulted = False
                got[c.id] = back[c.id]
                self.stats["recovered"] += 1
                log.info("servo %r (ID %d) answers again", c.name, c.id)
                if c.name in self._torque:
                    self._check_torque(c)  # a servo that was gone may have lost power

    # --- torque loss --------------------------------------------------------------------------
    def _check_torque_now_and_then(self, deadline: float) -> None:
        """One torque-on servo per cycle whose torque was last checked `torque_check_interval_s` ago."""
        on = [c for c in self._channels.values() if c.name in self._torque and not c.faulted]
        if not on:
            return
        now = time.monotonic()
        c = on[self._torque_cursor % len(on)]
        if now - c.torque_checked_at < self.torque_check_interval_s or now + self._read_s([c]) > deadline:
            return
        self._torque_cursor += 1
        try:
            self._check_torque(c)
        except BusError:
            pass  # no answer: the next SYNC READ marks it faulted

    def _check_torque(self, c: _Channel) -> None:
        """Read Torque Enable back; a servo found limp is reported and, where the profile allows,
        prepared again (its RAM settings went with the power) and given its torque back."""
        c.torque_checked_at = time.monotonic()
        if self._read_raw(c, "torque_enable"):
            return
        self.stats["torque_lost"] += 1
        self.torque_lost[c.name] = self.torque_lost.get(c.name, 0) + 1
        self._torque.discard(c.name)
        if not c.servo.restore_torque:
            log.warning("servo %r (ID %d) lost its torque (power cut or reset?); left limp: the profile does not "
                        "allow restoring it (restore_torque)", c.name, c.id)
            return
        log.warning("servo %r (ID %d) lost its torque (power cut or reset?); restoring it", c.name, c.id)
        self._prepare(c)
        self._write_register(c, self._register(c, "torque_enable"), 1)
        self._torque.add(c.name)
        c.last_goal = self._read_raw(c, "present_position")
        self.stats["torque_restored"] += 1
        self.torque_restored[c.name] = self.torque_restored.get(c.name, 0) + 1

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
        with self._io():
            for c in self._channels.values():
                if c.name in self._torque:
                    try:
                        self._check_torque(c)  # what came back may have been powered off meanwhile
                    except BusError as err:
                        log.warning("%s", err)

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
            if self.port is not None:
                self.port.is_using = False

    def _wait_ms(self, tx_bytes: int, rx_bytes: int, replies: int) -> tuple[float, float]:
        """(How long to wait for answers, how long the line must then be quiet to count as drained):
        wire time both ways, return delays, USB allowance; the quiet window leaves out the request."""
        quiet = wire_time_s(rx_bytes, self.baud) * 1e3 + replies * self._return_delay_ms + self.allowance_ms
        return quiet + wire_time_s(tx_bytes, self.baud) * 1e3, quiet

    def _link(self) -> Link:
        if self.link is None:
            raise BusError(f"{self.port_name}: bus is not connected; call connect() first")
        return self.link

    # --- transactions -------------------------------------------------------------------------
    def _exchange(self, c: _Channel, instruction: int, params: list[int], expect: int) -> Reply | None:
        """One instruction to one servo, retried; its status packet, or None."""
        window, quiet = self._wait_ms(self.request_overhead + len(params), self.status_overhead + expect, 1)
        for _ in range(1 + self.retries):
            with self._io():
                reply = self._link().exchange(c.id, instruction, params, expect, window, quiet)
            if reply is not None:
                return reply
        return None

    def _read_bytes(self, c: _Channel, address: int, length: int) -> bytes:
        window, quiet = self._wait_ms(self.request_overhead + 4, self.status_overhead + length + 2, 1)
        for _ in range(1 + self.retries):
            with self._io():
                reply = self._link().read(c.id, INST_READ, address, length, window, quiet)
                if reply is not None:
                    self._note_alarms(c, reply.error)
                    return reply.params
        raise BusError(f"servo {c.name!r} (ID {c.id}) on {self.port_name}: no answer to a read; "
                       "check its cable and power, or run `animaface bus scan`")

    def _read_raw(self, c: _Channel, register: str) -> int:
        reg = self._register(c, register)
        return c.model.table.decode(reg, self._read_bytes(c, reg.address, reg.size))

    def _read_confirmed(self, c: _Channel, register: str) -> int:
        reg = self._register(c, register)
        if c.settings is not None and c.settings[0] <= reg.address and reg.end <= c.settings[0] + len(c.settings[1]):
            return c.model.table.decode_at(c.settings[0], c.settings[1], reg.name)
        return c.model.table.decode(reg, self._confirmed_bytes(c, reg.address, reg.size, register))

    def _confirmed_bytes(self, c: _Channel, address: int, length: int, what: str) -> bytes:
        """Bytes read until two reads agree: a value that is trusted or reported is never one glitch."""
        values = [self._read_bytes(c, address, length)]
        for _ in range(CONFIRM_TRIES):
            values.append(self._read_bytes(c, address, length))
            if values[-1] == values[-2]:
                return values[-1]
        table = c.model.table
        if what in table:
            detail = f"{what} reads differently each time ({', '.join(str(table.decode(table[what], v)) for v in values)})"
        else:  # a block: the registers in it that changed between the reads
            changed = [r.name for r in table.overlapping(address, length)
                       if len({v[r.address - address:r.end - address] for v in values}) > 1]
            detail = f"{', '.join(changed) or what} read differently each time"
        raise BusError(f"servo {c.name!r} (ID {c.id}): {detail}; check the cable, termination and power, "
                       "then try again")

    def _confirmed_settings(self, c: _Channel) -> tuple[int, bytes] | None:
        """The registers `connect` reads (`connect_settings`, and the load's full-scale register), in one
        READ confirmed by a second: two exchanges a servo instead of two a register."""
        names = [n for n in self.connect_settings if n in c.model.table]
        if isinstance(c.model.load_full_scale, str):
            names.append(c.model.load_full_scale)
        if not names:
            return None
        start, length = c.model.table.span(names)
        return start, self._confirmed_bytes(c, start, length, "the settings block")

    def _write_register(self, c: _Channel, reg: Register, value: int) -> None:
        """WRITE and its status; an EEPROM value, or one whose status may be a late one, is read back."""
        params = self.wire.field(reg.address) + list(c.model.table.encode(reg, value))
        if c.settings is not None and reg.address < c.settings[0] + len(c.settings[1]) and c.settings[0] < reg.end:
            c.settings = None  # what connect read is no longer what the servo holds
        reply = self._exchange(c, INST_WRITE, params, 0)
        if reply is None:
            raise BusError(f"servo {c.name!r} (ID {c.id}) on {self.port_name}: no answer to writing {reg.name}; "
                           "check its cable and power")
        with self._io():
            self._note_alarms(c, reply.error)
        self._write_result(c, reg, value, reply.error)
        if reg.area == "EEPROM" or reply.ambiguous:
            back = self._read_raw(c, reg.name)
            if back != value:
                raise BusError(f"servo {c.name!r} (ID {c.id}): wrote {value} to {reg.name} but it reads {back}; "
                               "check the servo's power and that nothing else writes to it, then try again")

    def _write_result(self, c: _Channel, reg: Register, value: int, error: int) -> None:
        """Raise for an instruction error in a WRITE's status (the vendor's result codes)."""

    def _send_goals(self, goals: dict[int, int]) -> None:
        """One SYNC WRITE of every goal (no reply: it is a broadcast)."""
        c = next(iter(self._channels.values()))
        reg = c.model.table["goal_position"]
        self._sync_write(reg.address, reg.size, {sid: c.model.table.encode(reg, ticks) for sid, ticks in goals.items()})

    def _sync_write(self, address: int, size: int, entries: Mapping[int, bytes]) -> None:
        """One SYNC WRITE of `size` bytes at `address`, each ID its own bytes (no reply: a broadcast)."""
        params = self.wire.field(address) + self.wire.field(size)
        for sid, raw in entries.items():
            params += [sid, *raw]
        if self._link().transmit(self.wire.request(BROADCAST_ID, INST_SYNC_WRITE, params)) != self.wire.ok:
            raise BusError(f"{self.port_name}: SYNC WRITE at address {address} could not be sent; check the USB cable")

    def _read_states(self, chans: list[_Channel], fast: bool = True) -> dict[int, tuple[bytes, int]]:
        """State blocks of these servos: one READ for one servo, else one SYNC READ per block layout
        (servo by servo where the model has no SYNC READ)."""
        groups: dict[tuple[int, int], list[_Channel]] = {}
        for c in chans:
            groups.setdefault(self._block(c), []).append(c)
        got: dict[int, tuple[bytes, int]] = {}
        for (start, length), members in groups.items():
            if len(members) == 1 or not self._can_group(members[0]):
                window, quiet = self._wait_ms(self.request_overhead + 4, self.status_overhead + length + 2, 1)
                for c in members:
                    reply = self._link().read(c.id, INST_READ, start, length, window, quiet)
                    if reply is not None:
                        got[c.id] = (reply.params, reply.error)
                continue
            got.update(self._group_read([c.id for c in members], start, length, fast))
        for sid, (_, error) in got.items():
            self._note_alarms(self._by_id[sid], error)
        return got

    def _group_read(self, ids: list[int], start: int, length: int, fast: bool) -> dict[int, tuple[bytes, int]]:
        """SYNC READ of one block from several servos (a vendor may have a faster way)."""
        return self._sync_read(ids, start, length)

    def _sync_read(self, ids: list[int], start: int, length: int) -> dict[int, tuple[bytes, int]]:
        """SYNC READ, widened past owed replies; status packets collected by ID until all came (a
        backed-up servo is left out, as if it had not answered)."""
        link = self._link()
        ids = [sid for sid in ids if not link.backed_up(sid)]
        if not ids:
            return {}
        address, size = link.widen(ids, start, length)
        pkt = self.wire.request(BROADCAST_ID, INST_SYNC_READ, self.wire.field(address) + self.wire.field(size) + ids)
        if link.transmit(pkt) != self.wire.ok:
            raise BusError(f"{self.port_name}: SYNC READ could not be sent")
        window, quiet = self._wait_ms(self.request_overhead + 4 + len(ids),
                                      len(ids) * (self.status_overhead + size), len(ids))
        cut = start - address
        return {sid: (r.params[cut:cut + length], r.error)
                for sid, r in link.collect({sid: size for sid in ids}, window, quiet_ms=quiet).items()}

    def _check_servos(self) -> None:
        missing: list[str] = []
        wrong: list[str] = []
        for c in self._channels.values():
            try:
                number = self._read_confirmed(c, "model_number")
            except BusError:
                missing.append(f"{c.name} (ID {c.id})")
                continue
            if number != c.model.model_number:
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

    def _limit_ticks(self, c: _Channel, lo: int, hi: int) -> None:
        """Narrow the goals' tick range to the servo's own position limits (read confirmed)."""
        new_lo, new_hi = max(c.tick_lo, lo), min(c.tick_hi, hi)
        if new_lo > new_hi:
            raise BusError(f"servo {c.name!r}: calibrated range (ticks {c.tick_lo}..{c.tick_hi}) lies outside its "
                           f"position limits ({lo}..{hi}); recalibrate or widen the limits")
        c.tick_lo, c.tick_hi = new_lo, new_hi

    # --- port handling -----------------------------------------------------------------------
    def _open_port(self) -> None:
        port = self.port_class(self.port_name)
        try:
            if not port.setBaudRate(self.baud):
                raise BusError(f"{self.port_name}: {self.baud} baud is not one the {self.kind} SDK can set; "
                               f"use {self.baud_hint}")
        except PORT_ERRORS as err:
            raise BusError(f"{self.port_name}: cannot open ({err}); check {self.adapter} is plugged in and the "
                           "path (ls /dev/serial/by-id/)") from None
        self.port = port
        self.link = Link(self.wire, port, self.stats, self._table_size)

    def _close_port(self) -> None:
        if self.port is not None and self.port.is_open:
            try:
                self.port.closePort()
            except PORT_ERRORS:
                pass
        self.port = None
        self.link = None

    # --- what a vendor implements --------------------------------------------------------------
    wire: Wire

    def _cycle_bytes(self, n: int, goal_size: int, state_size: int) -> tuple[int, int, int]:
        """(bytes sent, bytes received, status packets) of one cycle with n servos."""
        raise NotImplementedError

    def _note_alarms(self, c: _Channel, error: int) -> None:
        raise NotImplementedError

    def _prepare(self, c: _Channel) -> None:
        raise NotImplementedError


