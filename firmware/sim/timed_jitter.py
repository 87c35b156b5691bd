"""Pulse timing with and without timed frames, side by side, on the simulated board: the same goals,
sent at the same jittered host times, as timed frames to one channel and as plain goals to another;
then, from the board's log, when each channel's pulses changed against the play time meant for them.

Shared by tests/test_firmware_sim.py, tests/test_play_bridge.py (`shown`: what `animaface play`
sent, read back from the log alone) and bench_board.py (`--timed-frames`). All times come from the
board's log in simulated cycles, mapped to the board clock by the clock reads of `TimedFrames.sync`
(a READ's answer holds the clock, the log when it was asked and answered), so the figures are the
firmware's whatever the machine's load; the host's clock only decides when packets go out.
"""

from __future__ import annotations

import random
import time
from dataclasses import dataclass
from typing import Protocol, TypeVar

from simboard import CYC_US, INST_SYNC_WRITE, SimBoard, decode, packets, pulses

from animaface.controller.bus.dynamixel import DynamixelBus
from animaface.controller.bus.timed_frames import BOARD_CLOCK, BOARD_BLOCK, FRAME_SIZE, TIMED_GOAL, TimedFrames

INST_READ = 0x02
STATUS = 0x55
STEP_AT_US = 8_000  # the motion step runs 8 ms into each period, on both boards (avr/pwm_*.c)
STEP_CUT_US = 20_000 - STEP_AT_US  # so a frame must reach the Mega 12 ms before its play time
UNO_STEP_CUT_US = 16_384 - STEP_AT_US  # and the Uno/Nano 8.384 ms before
EDGE_CYCLES = 5  # simavr moves a pin at the end of the instruction under way (a CALL takes 5)
TIMED_WRITE = bytes([TIMED_GOAL & 0xFF, TIMED_GOAL >> 8, FRAME_SIZE, 0])  # a SYNC WRITE of timed frames starts so


@dataclass(frozen=True)
class Sent:
    """One frame of the run: its play time (board µs, unwrapped), goal, and when the host sent it."""

    play_us: int
    goal_deg: float
    host_s: float


@dataclass(frozen=True)
class Change:
    """When a channel's pulses took a frame's goal, on the board clock: the packet's arrival and the
    first pulse that changed (µs, unwrapped like the play time), and that pulse's width."""

    play_us: int
    arrived_us: int
    changed_us: int | None
    width_us: float | None

    @property
    def error_us(self) -> int | None:
        return None if self.changed_us is None else self.changed_us - self.play_us


@dataclass(frozen=True)
class Shown:
    """A timed frame the board received for one channel, read from its log, and the pulse that rose at
    its play time: board µs (unwrapped as `clock_origin` has the clock), the goal in ticks."""

    play_us: int
    arrived_us: int
    goal: int
    rise_us: int | None  # the first pulse that rose at or after the play time (within a period)
    width_us: float | None

    @property
    def error_us(self) -> int | None:
        return None if self.rise_us is None else self.rise_us - self.play_us


class _Arrival(Protocol):
    @property
    def play_us(self) -> int: ...

    @property
    def arrived_us(self) -> int: ...


A = TypeVar("A", bound=_Arrival)


def synced_frames(bus: DynamixelBus) -> TimedFrames:
    """Torque on, and timed frames on `bus` with the board's clock synced: where every run here starts."""
    bus.set_torque(True)
    frames = TimedFrames(bus)
    frames.sync()
    return frames


def play_jittered(bus: DynamixelBus, frames: TimedFrames, timed: str, plain: str | None, n: int = 24,
                  spacing_periods: int = 2, lead_periods: int = 3, jitter_ms: float = 15.0,
                  seed: int = 1, amplitude_deg: float = 6.0, read_in_step_us: int | None = None,
                  sync_every: int = 25) -> list[Sent]:
    """Send `n` goals (alternately +amplitude and 0) to `timed` as timed frames and to `plain` (if any)
    as plain goals, one frame every `spacing_periods` PWM periods, each tagged with a pulse start. The
    host means to send each `jitter_ms`/2 before the motion step (8 ms into the period) `lead_periods`
    before its play time, and waits a further random 0..`jitter_ms` (as a host loop not locked to the
    board's PWM meets the step: its window straddles it). With `read_in_step_us` (how long before a pulse start the
    motion step for it runs), every frame is followed by a SYNC READ of every servo's state sent at a
    random time from 4 ms before that step to 1 ms before the frame's play time: its answers take
    the board's CPU while the step is due. The board's clock is synced again every `sync_every` frames
    (a loaded machine slows the simulation: a stale map sends frames early)."""
    rng = random.Random(seed)
    period = frames.period_us
    base_us = max(0, round(STEP_AT_US - jitter_ms * 500))  # the window centred on the step
    first = frames.next_period_start(frames.board_us() + (lead_periods + 2) * period)
    out: list[Sent] = []
    for k in range(n):
        if k and k % sync_every == 0:
            frames.sync()  # follow the board's clock rate
        play = first + k * spacing_periods * period
        goal = amplitude_deg if k % 2 == 0 else 0.0
        at = frames.host_s(play - lead_periods * period + base_us) + rng.uniform(0.0, jitter_ms / 1e3)
        while (left := at - time.monotonic()) > 0:
            time.sleep(left)
        sent = time.monotonic()
        frames.send(play, {timed: goal})
        if plain is not None:
            bus.sync_write_goal({plain: goal})
        out.append(Sent(play, goal, sent))
        if read_in_step_us is not None:
            at = frames.host_s(play - read_in_step_us - 4_000 + round(rng.uniform(0, read_in_step_us + 3_000)))
            while (left := at - time.monotonic()) > 0:
                time.sleep(left)
            bus.sync_read_state()
    return out


def in_time(changes: list[A], ahead_us: int) -> list[A]:
    """The frames that reached the board `ahead_us` before their play time, and whose previous frame
    did too: only then is the pin's change at the play time this frame's (a late previous frame is
    applied late, at once, and may leave the pin where this frame puts it)."""
    ok = [0 <= c.arrived_us <= c.play_us - ahead_us for c in changes]
    return [c for k, c in enumerate(changes) if ok[k] and (k == 0 or ok[k - 1])]


def settle(board: SimBoard, frames: TimedFrames, sent: list[Sent], channel: int,
           min_changes: int | None = None) -> int:
    """Wait until the board has run three periods past the last play time and its log shows a change
    of `channel` for every frame (`min_changes` of them: frames that a later one supersedes change
    nothing; or a minute has passed); then a last sync, so the log holds a clock read from after them
    all; the clock's origin in cycles (`clock_origin`)."""
    while frames.board_us() < sent[-1].play_us + 3 * frames.period_us:
        time.sleep(0.05)
    frames.sync()
    deadline = time.monotonic() + 60
    want = len(sent) if min_changes is None else min_changes
    flushed = sum(1 for f in board.lines() if f[0] == "S") + 3  # the harness's log 30 ms of simulation on
    while ((len(pulse_changes(board, channel)) < want or sum(1 for f in board.lines() if f[0] == "S") < flushed)
           and time.monotonic() < deadline):
        time.sleep(0.05)
    return clock_origin(board.lines(), frames.period_us, [r for r, _ in board.pulses(channel)])


def clock_origin(lines: list[list[str]], period_us: int, rises: list[int]) -> int:
    """The cycle at which the board clock read 0 (unwrapped, as TimedFrames keeps it from its first
    sync): from every clock READ in the log, the clock value its answer carries and the cycles between
    the request's last byte and the answer's first (when the board read it); then put exactly on the
    pulses' rises, which the firmware says fall on period starts — and the reads must agree within
    their own window."""
    reads = [p for p in packets(lines) if p.instruction == INST_READ and
             p.params == bytes([BOARD_CLOCK & 0xFF, BOARD_CLOCK >> 8, BOARD_BLOCK, 0])]
    answers = [p for p in decode([(int(f[1]), int(f[2])) for f in lines if f[0] == "T"])
               if p.instruction == STATUS and len(p.params) == 1 + BOARD_BLOCK]
    lo, hi, base = -(1 << 62), 1 << 62, None
    for req in reads:
        ans = next((a for a in answers if a.start > req.cycle), None)
        if ans is None:
            continue
        clock = int.from_bytes(ans.params[1:5], "little")
        if base is None:
            base = clock
        unwrapped = base + ((clock - base + (1 << 31)) % (1 << 32) - (1 << 31))
        lo, hi = max(lo, req.cycle - unwrapped * CYC_US), min(hi, ans.start - unwrapped * CYC_US)
    if base is None or lo > hi:
        raise AssertionError(f"the board's clock reads do not agree with one origin ({len(reads)} reads)")
    step = period_us * CYC_US
    exact = rises[0] - round((rises[0] - (lo + hi) / 2) / step) * step
    if not lo - 8 <= exact <= hi + 8:
        raise AssertionError(f"the pulses do not rise on the board's period starts: origin {exact} outside "
                             f"the clock reads' {lo}..{hi}")
    return exact


def pulse_changes(board: SimBoard, channel: int) -> list[tuple[int, float]]:
    """(rise cycle, width µs) of every pulse on a timer pin whose width differs from the pulse before."""
    got = board.pulses(channel)
    return [(r, w) for (_, v), (r, w) in zip(got, got[1:]) if abs(w - v) >= 1.0]


def changes(board: SimBoard, sent: list[Sent], channel: int, timed: bool, origin: int,
            period_us: int) -> list[Change]:
    """For each frame sent to `channel`: its packet's arrival (a timed frame found by its play time, a
    plain goal by its order) and the first pulse change after it, on the board clock. A plain goal
    shows within a period and a motion step of its arrival or not at all (the next goal came in the
    same period and replaced it): None then."""
    lines = board.lines()
    sid = channel + 1
    writes = [p for p in packets(lines) if p.instruction == 0x83 and len(p.params) > 4]
    plain = [p.cycle for p in writes if p.params[:4] == bytes([116, 0, 4, 0]) and sid in entries(p.params)]
    timed_at: dict[int, int] = {}
    for p in writes:
        if p.params[:4] == TIMED_WRITE and sid in entries(p.params):
            timed_at.setdefault(int.from_bytes(entries(p.params)[sid][:4], "little"), p.cycle)
    moved = pulse_changes(board, channel)
    out: list[Change] = []
    after = 0
    for k, s in enumerate(sent):
        arrived = timed_at.get(s.play_us % (1 << 32)) if timed else (plain[k] if k < len(plain) else None)
        if arrived is None:
            out.append(Change(s.play_us, -1, None, None))
            continue
        until = arrived + (period_us + 7_000) * CYC_US if not timed else 1 << 62
        nxt = next(((r, w) for r, w in moved if max(arrived, after) < r <= until), None)
        if nxt is not None:
            after = nxt[0]
        out.append(Change(s.play_us, (arrived - origin) // CYC_US,
                          None if nxt is None else round((nxt[0] - origin) / CYC_US), None if nxt is None else nxt[1]))
    return out


def shown(lines: list[list[str]], channel: int, origin: int, period_us: int) -> list[Shown]:
    """Every timed frame in a board's log for `channel` (ID channel + 1), in play-time order — for a
    play time sent more than once, the last packet's goal and arrival — with the first pulse that
    rose at or after its play time, within a period. Play times are taken as unwrapped: the board
    ran less than 71 minutes."""
    sid = channel + 1
    got: dict[int, tuple[int, int]] = {}
    for p in packets(lines):
        timed = p.instruction == INST_SYNC_WRITE and p.params[:4] == TIMED_WRITE
        data = entries(p.params).get(sid) if timed else None
        if data is not None:
            got[int.from_bytes(data[:4], "little")] = ((p.cycle - origin) // CYC_US,
                                                       int.from_bytes(data[4:], "little", signed=True))
    rises = pulses(lines, channel)
    out: list[Shown] = []
    for play, (arrived, goal) in sorted(got.items()):
        at = origin + play * CYC_US
        first = next(((r, w) for r, w in rises if at - EDGE_CYCLES <= r < at + period_us * CYC_US), None)
        rise = None if first is None else round((first[0] - origin) / CYC_US)
        out.append(Shown(play, arrived, goal, rise, None if first is None else first[1]))
    return out


def entries(params: bytes) -> dict[int, bytes]:
    """A SYNC WRITE's data by ID."""
    size = params[2] | params[3] << 8
    return {params[k]: params[k + 1:k + 1 + size] for k in range(4, len(params) - size, size + 1)}
