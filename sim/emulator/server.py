"""The emulator: servos on a pseudo-terminal, answering like real ones, with a fault-injection API.

Timing follows the wire: an instruction of n bytes at B baud ends n·10/B after the client wrote
it; each servo answers after its Return Delay Time; the answers of a multi-servo read follow one
another, each written to the pty the moment its last byte would have left the servo. Only servos
whose Baud Rate register matches the baud the client set on the pty hear anything, so a scan
over baud rates finds servos where they really are.

Fault injection (all by servo ID): drop the next N replies, corrupt the next N checksums, answer
late, go silent, disappear and come back, raise alarm bits, reboot. A link callback can replace
the motion model (e.g. with the MuJoCo face): it gets goal positions, returns present positions.
"""

from __future__ import annotations

import dataclasses
import heapq
import itertools
import logging
import os
import random
import select
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from types import TracebackType
from typing import Literal, Self

from animaface.controller.bus import alarms as alarm_bits
from animaface.controller.bus.tables import model as lookup_model
from animaface.controller.bus.units import wire_time_s
from animaface.sim.emulator.dynamixel import DynamixelProtocol
from animaface.sim.emulator.feetech import FeetechProtocol
from animaface.sim.emulator.servo import EmulatedServo, Faults
from animaface.sim.emulator.wire import PtyPair, Reply

log = logging.getLogger(__name__)

Protocol = Literal["dynamixel", "feetech"]
LINK_MIN_STEP_S = 0.001  # an instruction arriving sooner than this after the last link step does not step it
LINK_MAX_STEP_S = 0.05
"""The most motion one link step catches up. A serving thread starved for longer (a busy machine) lets
the linked motion lose the rest (`link_lost_s`) instead of simulating it all before the next answer:
catching up a whole stall, the answers came later still, until the client took its servos for
unplugged (a MuJoCo face took up to 0.26 s on a loaded test machine)."""
LinkFn = Callable[[Mapping[int, int], float], Mapping[int, float] | None]
"""A link: (goal ticks of every torque-on servo by ID, seconds since the last call) →
present ticks by ID (servos left out keep the emulator's own motion)."""


class Emulator:
    """Emulated servos of one protocol on one pseudo-terminal."""

    def __init__(self, protocol: Protocol, servos: Iterable[EmulatedServo] = (), *,
                 faults: Mapping[int, Faults] | None = None, link_path: str | Path | None = None,
                 reboot_s: float = 0.05, log_size: int = 256) -> None:
        """`faults` sets servos' fault injection from the start (by ID); `link_path` adds a stable
        symlink to the pty; `reboot_s` is how long a REBOOT keeps a servo deaf; `log_size` bounds
        `rx_log` (instruction packets as received) and `tx_log` (answers as sent)."""
        if protocol not in ("dynamixel", "feetech"):
            raise ValueError(f"protocol {protocol!r}: use dynamixel or feetech")
        self.protocol_name: Protocol = protocol
        self._proto: DynamixelProtocol | FeetechProtocol = (
            DynamixelProtocol(reboot_s) if protocol == "dynamixel" else FeetechProtocol())
        self._servos: dict[int, EmulatedServo] = {}
        self._lock = threading.RLock()
        for s in servos:
            self.add_servo(s)
        for sid, f in (faults or {}).items():
            self.servo(sid).faults = dataclasses.replace(f)
        self._link_path = link_path
        self._pty: PtyPair | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._queue: list[tuple[float, int, bytes]] = []
        self._seq = itertools.count()
        self._link: LinkFn | None = None
        self._link_period = 0.01
        self._link_next = 0.0
        self._link_last = 0.0
        self.rx_log: deque[bytes] = deque(maxlen=log_size)
        self.tx_log: deque[bytes] = deque(maxlen=log_size)
        self.line_baud = 0
        self.link_lost_s = 0.0  # linked motion not simulated: the serving thread fell LINK_MAX_STEP_S behind

    @classmethod
    def with_servos(cls, protocol: Protocol, ids: Iterable[int], model: str, baud: int = 1_000_000,
                    **kwargs: object) -> Emulator:
        """`len(ids)` servos of one model at one baud rate (Return Delay Time as the model ships)."""
        m = lookup_model(model)
        fam_ok = (m.family == "dynamixel") == (protocol == "dynamixel")
        if not fam_ok:
            raise ValueError(f"{m.name} does not speak the {protocol} protocol")
        return cls(protocol, [EmulatedServo(m, i, baud=baud) for i in ids], **kwargs)  # type: ignore[arg-type]

    @property
    def pending_replies(self) -> int:
        """Answers scheduled but not yet written to the line (late ones included)."""
        return len(self._queue)

    # --- lifecycle ------------------------------------------------------------------------------
    @property
    def port(self) -> str:
        """The device path a client opens (valid once started)."""
        if self._pty is None:
            raise RuntimeError("emulator not started")
        return self._pty.path

    def open(self) -> str:
        """Create the pseudo-terminal (without serving yet); returns its path."""
        if self._pty is None:
            self._pty = PtyPair(self._link_path)
            self._stop.clear()
        return self._pty.path

    def start(self) -> Self:
        """Serve in a background thread."""
        self.open()
        if self._thread is None:
            self._thread = threading.Thread(target=self._serve, name="servo-emulator", daemon=True)
            self._thread.start()
        return self

    def serve_forever(self) -> None:
        """Serve in this thread until stop() (from another thread) or KeyboardInterrupt."""
        self.open()
        try:
            self._serve()
        finally:
            self._close_pty()

    def stop(self) -> None:
        """Stop serving and close the pty: clients see their port vanish."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self._close_pty()

    def _close_pty(self) -> None:
        if self._pty is not None:
            self._pty.close()
            self._pty = None

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()

    # --- servos and faults ----------------------------------------------------------------------
    def servo(self, servo_id: int) -> EmulatedServo:
        with self._lock:
            try:
                return self._servos[servo_id]
            except KeyError:
                raise KeyError(f"no emulated servo with ID {servo_id}; present: {sorted(self._servos)}") from None

    @property
    def ids(self) -> list[int]:
        with self._lock:
            return sorted(self._servos)

    def add_servo(self, servo: EmulatedServo) -> None:
        """Plug a servo in (or back in)."""
        with self._lock:
            if servo.id in self._servos:
                raise ValueError(f"ID {servo.id} is already on the bus")
            servo.advance()
            self._servos[servo.id] = servo

    def remove_servo(self, servo_id: int) -> EmulatedServo:
        """Unplug a servo; returns it so it can be added back later."""
        with self._lock:
            return self._servos.pop(servo_id)

    def drop_replies(self, servo_id: int, n: int = 1) -> None:
        """Swallow the servo's next `n` replies (the instructions still take effect)."""
        with self._lock:
            self.servo(servo_id).faults.drop += n

    def corrupt_replies(self, servo_id: int, n: int = 1) -> None:
        """Break the checksum (CRC) of the servo's next `n` replies."""
        with self._lock:
            self.servo(servo_id).faults.corrupt += n

    def set_delay(self, servo_id: int, seconds: float) -> None:
        """Make every reply of the servo come `seconds` late (0 to stop)."""
        with self._lock:
            self.servo(servo_id).faults.delay_s = seconds

    def set_late(self, servo_id: int, fraction: float, max_s: float, seed: int = 0) -> None:
        """Make a `fraction` of the servo's replies come up to `max_s` late (uniformly at random,
        repeatable by `seed`): late replies land in the driver's next waits."""
        with self._lock:
            f = self.servo(servo_id).faults
            f.late_fraction, f.late_max_s, f.rng = fraction, max_s, random.Random(seed)

    def set_silent(self, servo_id: int, silent: bool = True) -> None:
        """The servo keeps obeying but never answers."""
        with self._lock:
            self.servo(servo_id).faults.silent = silent

    def raise_alarm(self, servo_id: int, *names: str) -> None:
        """Set hardware-error bits by alarm name (see controller.bus.alarms)."""
        with self._lock:
            s = self.servo(servo_id)
            table = alarm_bits.DYNAMIXEL_HARDWARE_ALARMS if s.dynamixel else alarm_bits.FEETECH_ALARMS
            s.raise_alarm(alarm_bits.encode(list(names), table))

    def clear_alarm(self, servo_id: int) -> None:
        """The alarm's cause is gone (Feetech clears; Dynamixel stays latched until reboot)."""
        with self._lock:
            self.servo(servo_id).clear_alarm()

    def power_cycle(self, servo_id: int) -> None:
        """Power the servo off and on: RAM defaults, EEPROM from flash (unsaved Feetech writes lost)."""
        with self._lock:
            s = self._servos.pop(servo_id)
            s.reboot(0.0)
            self._servos[s.id] = s

    def link(self, fn: LinkFn | None, rate_hz: float = 100.0) -> None:
        """Replace the motion model by `fn`, called `rate_hz` times a second from the serving thread."""
        with self._lock:
            self._link = fn
            self._link_period = 1.0 / rate_hz
            self._link_next = self._link_last = time.monotonic()
            if fn is None:
                for s in self._servos.values():
                    s.linked_position = None

    def clear_log(self) -> None:
        self.rx_log.clear()
        self.tx_log.clear()

    # --- serving --------------------------------------------------------------------------------
    def _serve(self) -> None:
        assert self._pty is not None
        fd = self._pty.master
        log.info("%s emulator serving %s on %s", self.protocol_name, self.ids, self._pty.path)
        while not self._stop.is_set():
            now = time.monotonic()
            wait = 0.05
            if self._queue:
                wait = min(wait, self._queue[0][0] - now)
            if self._link is not None:
                wait = min(wait, self._link_next - now)
            try:
                ready, _, _ = select.select([fd], [], [], max(0.0, wait))
            except (OSError, ValueError):
                break
            if ready:
                try:
                    data = os.read(fd, 4096)
                except BlockingIOError:
                    data = b""
                except OSError:
                    break
                if data:
                    self._tick_link(fresh=True)  # what the instruction reads is where the motion is now
                    self._receive(data, time.monotonic())
            self._flush(fd)
            self._tick_link()

    def _receive(self, data: bytes, t_read: float) -> None:
        assert self._pty is not None
        baud = self._pty.line_baud() or 1_000_000
        self.line_baud = baud
        with self._lock:
            for pkt in self._proto.feed(data):
                self.rx_log.append(pkt.raw)
                t_end = t_read + wire_time_s(len(pkt.raw), baud)
                hearing = {sid: s for sid, s in self._servos.items()
                           if s.baud == baud and s.listening(t_end)}
                before = {id(s): sid for sid, s in hearing.items()}
                replies = self._proto.handle(pkt, hearing)  # type: ignore[arg-type]
                self._schedule(replies, t_end, baud)
                self._rekey(before)

    def _rekey(self, before: Mapping[int, int]) -> None:
        """A write to the ID register moves the servo to its new ID."""
        moved = [(sid, s) for sid, s in self._servos.items() if id(s) in before and s.id != sid]
        for sid, _ in moved:
            del self._servos[sid]
        for _, s in moved:
            if s.id in self._servos:
                log.warning("ID %d now used twice on the bus; the newcomer is ignored", s.id)
                continue
            self._servos[s.id] = s

    def _schedule(self, replies: list[Reply], t_end: float, baud: int) -> None:
        t = t_end
        for r in replies:
            start = t + r.return_delay_s
            done = start + wire_time_s(len(r.data), baud)
            if r.extra_delay_s > 0:
                heapq.heappush(self._queue, (done + r.extra_delay_s, next(self._seq), r.data))
            else:
                heapq.heappush(self._queue, (done, next(self._seq), r.data))
                t = done

    def _flush(self, fd: int) -> None:
        now = time.monotonic()
        while self._queue and self._queue[0][0] <= now:
            data = self._queue[0][2]
            self.tx_log.append(data)  # before the write: the client may act on it at once
            try:
                os.write(fd, data)
            except BlockingIOError:
                log.warning("client is not reading; reply dropped")
            except OSError:
                return
            finally:
                heapq.heappop(self._queue)  # after the write: `pending_replies` 0 means all are on the line

    def _tick_link(self, fresh: bool = False) -> None:
        """Advance the link at its rate, or (`fresh`) now, before an instruction is handled, so a read
        sees the motion as it is when the instruction arrives, not up to one link period stale.

        The link is called outside the emulator's lock: a link may take locks of its own (the
        calibration bench's), whose holders may be waiting for this one (to plug or unplug a servo).
        """
        fn = self._link
        if fn is None:
            return
        now = time.monotonic()
        if now < (self._link_last + LINK_MIN_STEP_S if fresh else self._link_next):
            return
        with self._lock:
            dt = now - self._link_last
            if dt > LINK_MAX_STEP_S:
                self.link_lost_s += dt - LINK_MAX_STEP_S
                dt = LINK_MAX_STEP_S
            self._link_last = now
            self._link_next = now + self._link_period
            goals = {sid: s.get_register("goal_position") for sid, s in self._servos.items()
                     if s.get_register("torque_enable")}
        try:
            present = fn(goals, dt) or {}
        except Exception:  # a broken link must not take the bus down
            log.exception("emulator link failed; unlinking")
            self.link(None)
            return
        with self._lock:
            for sid, s in self._servos.items():
                s.linked_position = float(present[sid]) if sid in present else None
                s.advance(now)
