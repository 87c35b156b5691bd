"""Timed frames on the PWM bridge (firmware/, docs/firmware.md "Timed frames"): goals tagged with a
play time on the board's own clock, buffered by the board and applied by the motion step that makes
that time's pulses, so the host's and the USB's jitter never reach the servos.

    frames = TimedFrames(bus)                 # an open DynamixelBus whose servos are PWM-BRIDGE channels
    frames.sync()                             # map this host's clock onto the board's
    at = frames.next_period_start(frames.board_us() + 60_000)   # a pulse start 60 ms or more ahead
    frames.send(at, {"jaw": 12.0, "lip": -3.0})

The board clock is µs, 32 bits, wrapping every 71.6 min; this class keeps it unwrapped (an int that
only grows) and sends it modulo 2^32. Its pulses start on period starts (`next_period_start`); a
frame shows from the first pulse that starts at or after its play time, if it reaches the board
before the motion step ahead of that pulse (12 ms before it on the Mega, 8.4 ms on the Uno/Nano);
a later one is applied at once and counted late.

The frame registers are PWM-BRIDGE's (controller/bus/tables.py). The two exchanges are the
driver's own, with its lock, retries and reply matching: the board block in one READ
(`read_block`: the clock and the period start of one moment) and the tagged SYNC WRITE
(`sync_write_block`: a play time and a goal per channel). `animaface play` uses this class on a
head of PWM-BRIDGE channels (controller/player.py).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TypeGuard

from animaface.controller.bus.base import Bus
from animaface.controller.bus.dynamixel import DynamixelBus
from animaface.controller.bus.tables import PWM_BRIDGE
from animaface.controller.bus.tables import model as lookup_model
from animaface.controller.errors import BusError

log = logging.getLogger(__name__)

_TABLE = PWM_BRIDGE.table
TIMED_GOAL, FRAME_SIZE = _TABLE.span(("timed_play_time", "timed_goal_position"))  # a channel's play time and goal
_GOAL = _TABLE["timed_goal_position"]
BOARD_CLOCK = _TABLE["board_clock_us"].address  # clock, period start, period µs, capacity, queued, late, dropped
BOARD_BLOCK = _TABLE.size - BOARD_CLOCK  # read in one exchange: one moment of the board
WRAP = 1 << 32
COUNTER_WRAP = 1 << 16  # frames_late, frames_dropped
ENTRIES_PER_PACKET = 10  # 9 bytes each: what the ATmega328P's 104-byte packets carry (the Mega: 27)
RATE_SPAN_S = 1.0  # syncs at least this far apart give the boards' clock rate against the host's


@dataclass(frozen=True)
class ClockSample:
    """One read of the board clock: when on the host (the middle of the exchange), what on the board
    (unwrapped µs), and the exchange's round trip (the sample's uncertainty is half of it)."""

    host_s: float
    board_us: int
    round_trip_s: float


@dataclass(frozen=True)
class FrameStatus:
    """The board's frame buffer: how many frames it holds and can hold, and its counters since power-on
    (they wrap at 65 536)."""

    queued: int
    capacity: int
    late: int
    dropped: int

    def since(self, before: FrameStatus) -> FrameStatus:
        """This status with the late and dropped frames counted since `before` (the counters wrap)."""
        return FrameStatus(self.queued, self.capacity, (self.late - before.late) % COUNTER_WRAP,
                           (self.dropped - before.dropped) % COUNTER_WRAP)


def _board(data: bytes, name: str) -> int:
    """One board register out of the board block (as the table lays it out)."""
    return _TABLE.decode_at(BOARD_CLOCK, data, name)


def on_bridge(bus: Bus) -> TypeGuard[DynamixelBus]:
    """Whether `bus` is a Dynamixel bus whose every servo is a PWM-BRIDGE channel: what timed frames need."""
    return (isinstance(bus, DynamixelBus) and bool(bus.servo_names)
            and all(lookup_model(bus.profile.servo(n).model) is PWM_BRIDGE for n in bus.servo_names))


class TimedFrames:
    """Clock sync and tagged frames for the PWM bridge behind an open DynamixelBus."""

    def __init__(self, bus: DynamixelBus, samples: int = 8) -> None:
        others = [n for n in bus.servo_names if lookup_model(bus.profile.servo(n).model) is not PWM_BRIDGE]
        if others:
            raise BusError(f"servos {', '.join(others)} are not PWM-BRIDGE channels; timed frames are the "
                           "PWM bridge's (firmware/): give them model: PWM-BRIDGE or leave them out")
        if not bus.servo_names:
            raise BusError("the bus has no servos; timed frames need one PWM-BRIDGE channel to talk to")
        self.bus = bus
        self.samples = max(1, samples)
        self.period_us = 0
        self.capacity = 0
        self._asked = bus.servo_names[0]  # any channel answers for the board
        self._first: ClockSample | None = None
        self._last: ClockSample | None = None
        self._period_origin_us = 0  # a pulse start, unwrapped board µs

    # --- the clock --------------------------------------------------------------------------------
    def _board_block(self) -> tuple[float, float, bytes]:
        t0 = time.monotonic()
        data = self.bus.read_block(self._asked, BOARD_CLOCK, BOARD_BLOCK)
        return t0, time.monotonic(), data

    def sync(self, samples: int | None = None) -> ClockSample:
        """Read the board clock `samples` times (default: the constructor's) and keep the read with
        the shortest round trip (the least USB and scheduling delay in it): the host↔board map from
        then on. Call it again now and then (every few seconds; fewer samples cost a show less time):
        from two syncs a second or more apart the map also follows the board's clock rate (a ceramic
        resonator is off by up to 0.5 %)."""
        tries = self.samples if samples is None else max(1, samples)
        best: tuple[float, float, bytes] | None = None
        for _ in range(tries):
            t0, t1, data = self._board_block()
            clock, start = _board(data, "board_clock_us"), _board(data, "period_start_us")
            period = _board(data, "pwm_period_us")
            if not period or not (clock - start) % WRAP < period:
                continue  # no period (not the timed-frame firmware), or one began between the two reads
            if best is None or t1 - t0 < best[1] - best[0]:
                best = (t0, t1, data)
        if best is None:
            raise BusError(f"{self.bus.port_name}: the board clock did not read consistently in {tries} "
                           "tries; check that the board runs the timed-frame firmware (make -C firmware)")
        t0, t1, data = best
        clock, start = _board(data, "board_clock_us"), _board(data, "period_start_us")
        self.period_us, self.capacity = _board(data, "pwm_period_us"), _board(data, "frame_capacity")
        host = (t0 + t1) / 2
        if self._last is None:
            board = clock
        else:
            guess = self.board_us(host)
            board = guess + ((clock - guess + WRAP // 2) % WRAP - WRAP // 2)
        sample = ClockSample(host, board, t1 - t0)
        self._period_origin_us = board - (clock - start) % WRAP
        if self._first is None:
            self._first = sample
        self._last = sample
        log.debug("board clock %d µs at host %.6f s (round trip %.2f ms, %d µs a host second)", board, host,
                  1e3 * sample.round_trip_s, round(self.rate()))
        return sample

    def rate(self) -> float:
        """Board µs per host second, from the first and the latest sync (1e6 until they are a second apart)."""
        if self._first is None or self._last is None or self._last.host_s - self._first.host_s < RATE_SPAN_S:
            return 1e6
        return (self._last.board_us - self._first.board_us) / (self._last.host_s - self._first.host_s)

    def _synced(self) -> ClockSample:
        if self._last is None:
            raise BusError("the board clock is not synced yet; call TimedFrames.sync() first")
        return self._last

    def board_us(self, host_s: float | None = None) -> int:
        """The board clock (unwrapped µs) at host monotonic time `host_s` (default: now)."""
        last = self._synced()
        at = time.monotonic() if host_s is None else host_s
        return last.board_us + round((at - last.host_s) * self.rate())

    def host_s(self, board_us: int) -> float:
        """The host monotonic time at board time `board_us` (unwrapped)."""
        last = self._synced()
        return last.host_s + (board_us - last.board_us) / self.rate()

    def next_period_start(self, at_us: int) -> int:
        """The first pulse start at or after board time `at_us`: a play time there shows exactly then."""
        self._synced()
        periods = -((self._period_origin_us - at_us) // self.period_us)  # ceiling division
        return self._period_origin_us + periods * self.period_us

    def phase_us(self, at_us: int) -> int:
        """Where board time `at_us` lies in its PWM period: µs since the pulse start before it."""
        self._synced()
        return (at_us - self._period_origin_us) % self.period_us

    # --- frames ----------------------------------------------------------------------------------
    def send(self, play_us: int, targets_deg: Mapping[str, float]) -> None:
        """One frame: these goals (degrees, clamped as `sync_write_goal` clamps them; a NaN leaves its
        channel out, holding its goal) to be shown from the first pulse at or after board time
        `play_us`. Broadcast, so not answered: `status()` tells what the board did with it."""
        play = (play_us % WRAP).to_bytes(4, "little")
        data: dict[str, bytes] = {}
        for name, deg in targets_deg.items():
            ticks = self.bus.goal_ticks(name, deg) if deg is not None and math.isfinite(deg) else None
            if ticks is not None:
                data[name] = play + _TABLE.encode(_GOAL, ticks)
        names = list(data)
        for k in range(0, len(names), ENTRIES_PER_PACKET):  # one play time: one frame on the board
            self.bus.sync_write_block(TIMED_GOAL, FRAME_SIZE, {n: data[n] for n in names[k:k + ENTRIES_PER_PACKET]})

    def status(self) -> FrameStatus:
        """The board's frame buffer and its late and dropped counters."""
        _, _, data = self._board_block()
        return FrameStatus(queued=_board(data, "frames_queued"), capacity=_board(data, "frame_capacity"),
                           late=_board(data, "frames_late"), dropped=_board(data, "frames_dropped"))

    def clear(self) -> None:
        """Empty the board's frame buffer (a stopped show's frames would play on otherwise)."""
        self.bus.write(self._asked, "frames_queued", 0)
