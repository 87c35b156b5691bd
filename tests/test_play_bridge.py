"""`animaface play` on the shipped `pwm_mega` head through the PWM bridge's firmware in simavr: the goals
go as timed frames on the board's clock, and the board's scope log shows each one's pulses change on
the pulse start it was tagged with; `--no-timed-frames` sends plain goals; a stop empties the board's
frame buffer before the neutral pose. The sound goes through real PortAudio to ALSA's null device
(tests/alsa.py); the CLI runs as a user runs it. Times are the board's (its log in simulated cycles);
the test waits on the board's log, never on the wall clock.
"""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import soundfile as sf

from animaface.controller.bake import bake, load_plan, save_plan
from animaface.controller.profile import HeadProfile, parse_profile
from animaface.controller.sample import demo_sample
from animaface.controller.show import Cue, single_cue_show
from animaface.controller.track import Track
from animaface.controller.trackio import write_track
from alsa import alsa_config
from test_firmware_sim import build, connected, mega, patient, shipped_pwm_mega  # noqa: F401 (fixtures)

import simboard  # noqa: E402  (firmware/sim, put on the path by test_firmware_sim)
import timed_jitter  # noqa: E402
from simboard import CYC_US, SimBoard  # noqa: E402

pytestmark = pytest.mark.realtime  # the board's pulse timing judged against the wall clock: `make test` runs these one at a time

SHOW_S = 4.0  # of the demo's babble: the jaw opens and shuts many times
FRAMES_QUEUED = 167  # PWM-BRIDGE's frames_queued: a write of 0 empties the board's buffer
GOALS_LINE = re.compile(r"goals: timed frames on the PWM bridge's clock, sent (\d+) ms ahead; "
                        r"the board counted (\d+) late, (\d+) dropped")


@pytest.fixture(scope="module")
def show(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, HeadProfile]:
    """A take of the demo's babble and its sound, baked for the shipped pwm_mega head (with waits a loaded
    machine keeps): the plan file and the head."""
    d = tmp_path_factory.mktemp("bridge_show")
    sound, rate, track = demo_sample()
    keep = track.times <= SHOW_S
    write_track(Track(track.times[keep], track.names, track.values[keep]), d / "take.csv")
    sf.write(d / "take.wav", sound[: int(SHOW_S * rate)], rate)
    data = shipped_pwm_mega("/dev/null").model_dump(mode="json", exclude_none=True)  # --port names the board
    data["bus"]["latency_timer_ms"] = 100.0  # the driver waits 2 × this + 1 ms for an answer (the board's, starved)
    head = parse_profile(data, "pwm_mega")
    plan = bake(single_cue_show(Cue(track=str(d / "take.csv"), audio=str(d / "take.wav")), None), head)
    return save_plan(plan, d / "show.plan"), head


@pytest.fixture(scope="module")
def sound_env(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    return alsa_config(tmp_path_factory.mktemp("alsa"))


def _ready(board: SimBoard, head: HeadProfile) -> None:
    """The channels' watchdog at 60 s: a play starved on a busy machine must not look gone to the board."""
    bus = patient(connected(head, str(board.link)))
    bus.close()


def _play_args(plan: Path, board: SimBoard, report: Path, *extra: str, verbose: bool = False) -> list[str]:
    return [sys.executable, "-m", "animaface.sim", *(["-v"] if verbose else []), "play", str(plan), "--port",
            str(board.link), "--report", str(report), *extra]


def _clock_syncs(log: str) -> list[tuple[float, int, float]]:
    """(host monotonic s, board µs, board µs a host second) of each clock sync the play logged at -v
    (TimedFrames' debug line): the map its frames were tagged by, from each sync to the next."""
    found = re.findall(r"board clock (\d+) µs at host ([\d.]+) s \(round trip [\d.]+ ms, (\d+) µs a host second\)", log)
    return [(float(h), int(b), float(r)) for b, h, r in found]


def _frame(p: simboard.Packet) -> bool:
    """Whether a packet the board received is a SYNC WRITE of timed frames."""
    return p.instruction == simboard.INST_SYNC_WRITE and p.params[:4] == timed_jitter.TIMED_WRITE


def _timed_packets(lines: list[list[str]], origin: int) -> list[tuple[int, int]]:
    """(arrival, play time) in board µs of every SYNC WRITE of timed frames in the log."""
    out = []
    for p in simboard.packets(lines):
        if _frame(p):
            out.append(((p.cycle - origin) // CYC_US, int.from_bytes(p.params[5:9], "little")))
    return out


def _width_us(ticks: int) -> float:
    """The pulse for Goal Position `ticks` on a channel at the board's default calibration (1500 µs at
    2048, 1000 µs per 90°), as pwm_mega's channels are."""
    return 1500 + (ticks - 2048) * 1000 / 1024


class _FramesSoFar:
    """The SYNC WRITEs of timed frames the board has received so far, read from its log as it grows (a
    whole parse of a log that grows by thousands of lines a second is too slow to poll): how many, and
    the jaw's (ID 1, sent first) goal in the latest."""

    MARK = bytes([simboard.INST_SYNC_WRITE]) + timed_jitter.TIMED_WRITE + b"\x01"

    def __init__(self, board: SimBoard) -> None:
        self.log, self.pos, self.stream = board.logfile, 0, b""

    def __call__(self) -> tuple[int, int | None]:
        with open(self.log, "rb") as f:
            f.seek(self.pos)
            chunk = f.read()
        whole = chunk[:chunk.rfind(b"\n") + 1]
        self.pos += len(whole)
        self.stream += bytes(int(ln.split()[2]) for ln in whole.splitlines() if ln.startswith(b"R "))
        at = [m.end() for m in re.finditer(re.escape(self.MARK), self.stream) if m.end() + 8 <= len(self.stream)]
        return len(at), int.from_bytes(self.stream[at[-1] + 4:at[-1] + 8], "little", signed=True) if at else None


@pytest.mark.slow
def test_play_on_the_bridge_sends_timed_frames_that_show_on_their_pulse_starts(
        mega: SimBoard, show: tuple[Path, HeadProfile], sound_env: dict[str, str], tmp_path: Path) -> None:
    """Without sound (the monotonic clock paces it, exactly), so the test can tell when each cycle was due."""
    plan, head = show
    _ready(mega, head)
    done = subprocess.run(_play_args(plan, mega, tmp_path / "r.json", "--no-audio", verbose=True), env=sound_env,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    report = json.loads((tmp_path / "r.json").read_text())
    goals = report["goals"]
    assert goals["way"] == "timed" and goals["capacity"] == 16, goals
    said = GOALS_LINE.search(done.stderr)
    assert said is not None, done.stderr
    assert [int(x) for x in said.groups()] == [goals["lead_ms"], goals["late"], goals["dropped"]]

    mega.stop()  # the log flushed whole
    lines = mega.lines()
    period = 20_000
    origin = timed_jitter.clock_origin(lines, period, [r for r, _ in simboard.pulses(lines, 0)])
    shown = timed_jitter.shown(lines, 0, origin, period)  # the jaw, channel 0
    assert len(shown) >= 0.9 * report["cycles"], (len(shown), report["cycles"])  # a frame per cycle
    # no plain goal in the show: only the ramp to its first pose before, the neutral pose after
    sent = _timed_packets(lines, origin)
    plain = [(c - origin) // CYC_US for c, _ in simboard.sync_writes(simboard.packets(lines), *simboard.GOAL_POSITION)]
    assert not [t for t in plain if sent[0][0] < t < sent[-1][0]]

    # every frame that came in time shows on the pulse start it was tagged with: the jaw's pulse rising
    # exactly then (simavr moves a pin a few cycles late) has the frame's goal
    in_time = timed_jitter.in_time(shown, timed_jitter.STEP_CUT_US + 1_000)
    assert len(in_time) >= len(shown) / 3, (len(in_time), len(shown))
    before = {round((r - origin) / CYC_US): w for r, w in simboard.pulses(lines, 0)}
    step_us = head.servo("jaw").max_speed_dps * period / 1e6 * 1000 / 90  # the firmware's speed limit a period
    wrong, moved = [], 0
    for s in in_time:
        goal = _width_us(s.goal)
        last = next((before[t] for t in (s.play_us - period, s.play_us - period - 1) if t in before), None)
        reached = s.width_us is not None and abs(s.width_us - goal) <= 1.5
        # (a goal farther than a period's motion: the pulse heads there at the speed limit)
        slewing = (s.width_us is not None and last is not None and abs(goal - last) > step_us - 1
                   and abs(s.width_us - last) >= step_us - 2 and abs(s.width_us - goal) < abs(last - goal))
        if s.error_us != 0 or not (reached or slewing):
            wrong.append((s, last))
        moved += last is not None and abs(goal - last) >= 3
    assert not wrong, wrong
    assert moved >= 20, moved  # where the pulse changed, it changed on the tag, not before or after

    # each frame is the plan's row due then: tagged with the first pulse start at or after the instant
    # the row is due (show time 0 at first_sound_monotonic), mapped to the board's clock by play's sync
    # (the simulated board's clock runs slow on a busy machine: only the map play had says where it is)
    syncs = _clock_syncs(done.stderr)
    assert len(syncs) >= 3, done.stderr  # before the ramp, before the sound, every 2 s after
    baked = load_plan(plan)
    rows: dict[tuple[int, ...], list[int]] = {}
    for k, row in enumerate(baked.commands.astype(float)):
        rows.setdefault(tuple(simboard.goal_ticks(s, d) for s, d in zip(head.servos, row)), []).append(k)
    after_due = []
    for p in simboard.packets(lines):
        if _frame(p):
            data = timed_jitter.entries(p.params)
            k = rows.get(tuple(int.from_bytes(data[s.id][4:], "little", signed=True) for s in head.servos), [])
            due_s = report["first_sound_monotonic"] + float(baked.times[k[0]]) if len(k) == 1 else None
            # (a row of its own, not the mouth at rest; sent well clear of a sync, so by the one before)
            if due_s is not None and not [h for h, _, _ in syncs if abs(h - due_s) < 0.1]:
                host, board, rate = max((sync for sync in syncs if sync[0] < due_s), key=lambda sync: sync[0])
                after_due.append(int.from_bytes(data[1][:4], "little") - (board + (due_s - host) * rate))
    assert len(after_due) >= 50, len(after_due)
    assert -3_000 <= min(after_due) and max(after_due) <= period + 3_000, (min(after_due), max(after_due))

    # the board's counters, as reported: a frame that reached it after its pulse start is surely late,
    # one more than 15 ms before it surely not (the motion step is 12 ms before the pulse)
    surely = sum(1 for arrived, play in sent if arrived >= play)
    maybe = sum(1 for arrived, play in sent if arrived > play - timed_jitter.STEP_CUT_US - 3_000)
    assert surely <= goals["late"] <= maybe, (goals, surely, maybe)
    assert goals["dropped"] == 0 and goals["queued"] == 0, goals


@pytest.mark.slow
def test_no_timed_frames_plays_plain_goals_on_the_bridge(mega: SimBoard, show: tuple[Path, HeadProfile],
                                                         sound_env: dict[str, str], tmp_path: Path) -> None:
    plan, head = show
    _ready(mega, head)
    done = subprocess.run(_play_args(plan, mega, tmp_path / "r.json", "--no-timed-frames"), env=sound_env,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["goals"] == {"way": "plain", "note": "timed frames turned off"}, report["goals"]
    assert "goals: plain, each cycle when it is due (timed frames turned off)" in done.stderr
    mega.stop()
    lines = mega.lines()
    pkts = simboard.packets(lines)
    assert not [p for p in pkts if _frame(p)]
    assert len(simboard.sync_writes(pkts, *simboard.GOAL_POSITION)) >= 0.9 * report["cycles"]
    widths = [w for _, w in simboard.pulses(lines, 0)]
    assert max(widths) - min(widths) > 50  # the plain goals moved the jaw


@pytest.mark.slow
def test_a_stop_empties_the_frame_buffer_before_the_neutral_pose(mega: SimBoard, show: tuple[Path, HeadProfile],
                                                                 sound_env: dict[str, str], tmp_path: Path) -> None:
    plan, head = show
    _ready(mega, head)
    proc = subprocess.Popen(_play_args(plan, mega, tmp_path / "r.json"), env=sound_env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 120
        frames = _FramesSoFar(mega)
        open_jaw = simboard.goal_ticks(head.servo("jaw"), 10.0)
        while proc.poll() is None:  # until the jaw is sent wide open: frames of an open mouth are buffered
            count, jaw = frames()
            if count >= 25 and jaw is not None and jaw >= open_jaw:
                break
            assert time.monotonic() < deadline, "play sent no timed frames"
            time.sleep(0.05)
        assert proc.poll() is None, "the show ended before the jaw opened"
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 128 + signal.SIGINT, err
    assert "stopped (SIGINT)" in err and GOALS_LINE.search(err), err
    mega.stop()
    lines = mega.lines()
    pkts = simboard.packets(lines)
    last_frame = max(p.cycle for p in pkts if _frame(p))
    neutral = {s.id: simboard.goal_ticks(s, s.neutral_deg) for s in head.servos}
    at_neutral = [p.cycle for p in pkts if simboard.goals_are(neutral)(p) and p.cycle > last_frame]
    cleared = [p.cycle for p in pkts if p.cycle > last_frame and simboard.writes(1, FRAMES_QUEUED, 0)(p)]
    assert at_neutral and cleared and cleared[0] < at_neutral[0], (cleared, at_neutral)  # emptied first
    jaw_off = [p.cycle for p in pkts if simboard.writes(1, simboard.TORQUE_ENABLE, 0)(p) and p.cycle > at_neutral[0]]
    assert jaw_off and [p for p in pkts if simboard.writes(head.servos[-1].id, simboard.TORQUE_ENABLE, 0)(p)
                        and p.cycle > at_neutral[0]]
    # from the motion step after the neutral goal (within a period and 12 ms) the jaw only heads for
    # neutral, and is there if its torque stayed on long enough (30° at its 400°/s): no buffered frame
    # took it anywhere else
    off = [abs(w - _width_us(neutral[1])) for r, w in simboard.pulses(lines, 0) if r > at_neutral[0] + 34_000 * CYC_US]
    assert all(b <= a + 0.5 for a, b in zip(off, off[1:])), off
    if jaw_off[0] - at_neutral[0] > 120_000 * CYC_US:
        assert off and off[-1] <= 1.0, off
