"""The PWM bridge's AVR binaries run in simavr, driven by the project's DynamixelBus over the real
dynamixel_sdk through a pseudo-terminal: scan, connect, limits, goals, then the pulse widths read
off the simulated pins (and the simulated PCA9685 of the ATmega328P build) are checked against
the commanded angles, the speed limit, torque off, the watchdog and settings across a power cycle.

Every timing check is in simulated AVR cycles (deterministic); wall-clock waits only give the
simulation time to get there, with generous limits for a loaded machine.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from animaface.controller.profile import HeadProfile, load_profile, parse_profile
from animaface.controller.bus.dynamixel import DynamixelBus
from animaface.controller.bus.tables import model
from animaface.controller.bus.units import AngleMap
from animaface.controller.errors import BusError

FIRMWARE = Path(__file__).resolve().parents[1] / "firmware"
sys.path.insert(0, str(FIRMWARE / "sim"))
import simboard  # noqa: E402  (firmware/sim/simboard.py: the board's process and its scope log)
from simboard import CPU_HZ, CYC_US  # noqa: E402
from simboard import SimBoard as Board  # noqa: E402

pytestmark = pytest.mark.realtime  # the board's pulse timing judged against the wall clock: `make test` runs these one at a time

MEGA_PERIOD = 20_000 * CYC_US  # cycles per PWM period
UNO_PERIOD = 16_384 * CYC_US
EDGE_CYCLES = 5  # simavr moves a pin at the end of the instruction under way (a CALL takes 5)
BRIDGE = model("PWM-BRIDGE")
# Generous waits (200 ms a try, three retries): the simulated board shares a loaded machine with the test.
FAST = dict(retries=3, latency_timer_ms=100.0, cycle_budget_s=0.8, probe_interval_s=0.05,
            reconnect_interval_s=0.05, shutdown_settle_s=0.3)


def _missing_toolchain() -> str | None:
    for tool in ("make", "cc", "avr-gcc", "avr-objcopy", "avr-size"):
        if shutil.which(tool) is None:
            return f"{tool} is not installed"
    if not Path("/usr/include/simavr/sim_avr.h").exists():
        return "libsimavr-dev is not installed"
    if not any(Path(p).exists() for p in ("/usr/lib/avr/include/avr/io.h", "/usr/avr/include/avr/io.h")):
        return "avr-libc is not installed"
    return None


@pytest.fixture(scope="session")
def build(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Both boards' firmware and the simavr harness, built by firmware/Makefile into a fresh folder."""
    reason = _missing_toolchain()
    if reason:
        pytest.skip(f"AVR toolchain absent ({reason}); scripts/setup.sh installs gcc-avr avr-libc simavr libsimavr-dev")
    out = tmp_path_factory.mktemp("firmware")
    done = subprocess.run(["nice", "-n", "10", "make", "-C", str(FIRMWARE), f"BUILD={out}", "all", "sim"],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, f"firmware build failed:\n{done.stdout}\n{done.stderr}"
    assert "bridge_mega (atmega2560): flash" in done.stdout and "bridge_uno (atmega328p): flash" in done.stdout
    return out


@pytest.fixture()
def mega(build: Path, tmp_path: Path) -> Iterator[Board]:
    b = Board(build, "atmega2560", tmp_path)
    yield b
    b.stop()


@pytest.fixture()
def uno(build: Path, tmp_path: Path) -> Iterator[Board]:
    b = Board(build, "atmega328p", tmp_path)
    yield b
    b.stop()


def head(port: str, servos: list[tuple[str, int, int, float, float, float]]) -> HeadProfile:
    """A PWM head: (name, id, direction, min_deg, max_deg, max_speed_dps) per servo."""
    return parse_profile({
        "name": "pwm_test", "bus": {"kind": "dynamixel", "port": port, "baud": 1_000_000, "protocol": "2.0",
                                    "timeout_ms": 300},
        "control_rate_hz": 50,
        "servos": [{"name": n, "id": i, "model": "PWM-BRIDGE", "direction": d, "neutral_deg": 0, "min_deg": lo,
                    "max_deg": hi, "max_speed_dps": v, "max_accel_dps2": 10000,
                    "latency": {"dead_time_s": 0.02, "time_constant_s": 0.03}} for n, i, d, lo, hi, v in servos],
    }, "test")


def connected(profile: HeadProfile, port: str | None = None) -> DynamixelBus:
    """A connected driver with the tests' generous waits (three tries at start-up: see simboard.connected)."""
    return simboard.connected(profile, port, **FAST)


def patient(bus: DynamixelBus) -> DynamixelBus:
    """Every channel's watchdog at 60 s: a host starved on a busy machine must not look gone to the
    board (whose simulated time runs on) while a test waits for its pulses."""
    for name in bus.servo_names:
        bus.write(name, "watchdog_timeout_ms", 60_000)
    return bus


def shipped_pwm_mega(port: str) -> HeadProfile:
    """The shipped pwm_mega head on the board, with a reply timeout a loaded machine does not outlast
    (the profile's 10 ms is a real board's)."""
    data = load_profile("pwm_mega").model_dump(mode="json", exclude_none=True)
    data["bus"].update(port=port, timeout_ms=300.0)
    return parse_profile(data, "pwm_mega")


def sent(board: Board, profile: HeadProfile, goals: dict[str, float]) -> int:
    """Cycle at which the board received the SYNC WRITE of these goals."""
    return board.received(simboard.goals_are({profile.servo(n).id: simboard.goal_ticks(profile.servo(n), d)
                                               for n, d in goals.items()}))


def torque_off(board: Board, sid: int) -> int:
    """Cycle at which the board received the write of torque off to servo `sid` (the driver writes
    them in profile order: give the last one's)."""
    return board.received(simboard.writes(sid, simboard.TORQUE_ENABLE, 0))


def expected_us(profile: HeadProfile, name: str, deg: float) -> tuple[float, float]:
    """Pulse for `deg` on a default channel (1500 µs at tick 2048, 1000 µs per 90°): from the ticks the
    driver sends, and straight from the angle."""
    s = profile.servo(name)
    ticks = AngleMap.for_servo(s, BRIDGE).to_ticks(deg)
    return 1500 + (ticks - 2048) * 1000 / 1024, 1500 + s.direction * deg * 1000 / 90


def settled(board: Board, channel: int, after: int, n: int = 3) -> float:
    """Width of a channel's pulses at the first `n` in a row since cycle `after` that agree: where it
    came to rest. (Not the last pulse: on a busy machine the board may have run on far enough in
    simulated time, while this waits, for its watchdog to have sent the channel back to neutral.)"""
    def first() -> float | None:
        ws = [w for r, w in board.pulses(channel) if r > after]
        for i in range(len(ws) - n + 1):
            if max(ws[i:i + n]) - min(ws[i:i + n]) < 0.01:
                return ws[i]
        return None
    board.wait_for(lambda: first() is not None)
    width = first()
    assert width is not None
    return width


# --- scanning and connecting ------------------------------------------------------------------


def test_bus_scan_finds_every_channel_of_the_board(mega: Board) -> None:
    done = subprocess.run([sys.executable, "-m", "animaface.sim", "bus", "scan", "--port", str(mega.link),
                           "--protocol", "dynamixel", "--baud", "1000000", "--ids", "0-20", "--timeout-ms", "200"],
                          capture_output=True, text=True, timeout=120, env={**os.environ, "COLUMNS": "200"})
    assert done.returncode == 0, done.stdout + done.stderr  # (200 ms a probe: the simulation lags on a busy machine)
    rows = [ln for ln in done.stdout.splitlines() if "PWM-BRIDGE" in ln]
    ids = sorted(int(ln.split("│")[3]) for ln in rows)
    assert ids == list(range(1, 13)), done.stdout + done.stderr
    assert all(str(BRIDGE.model_number) in ln for ln in rows)


def test_driver_connects_prepares_and_reads_the_estimate(mega: Board) -> None:
    profile = head(str(mega.link), [("jaw", 1, 1, -10, 30, 300), ("lip", 2, -1, -20, 20, 600)])
    bus = connected(profile)
    try:
        assert bus.read("jaw", "model_number") == 0x5057
        assert bus.read("jaw", "pwm_channel") == 0 and bus.read("lip", "pwm_channel") == 1
        # the driver wrote the profile's speed into Profile Velocity (a backstop in the firmware)
        assert bus.read("jaw", "profile_velocity") == math.ceil(300 / BRIDGE.velocity_unit_dps)
        states = bus.sync_read_state()
        assert set(states) == {"jaw", "lip"}
        assert all(abs(s.position_deg) < 0.1 and not s.faulted for s in states.values())
        assert bus.read("jaw", "torque_enable") == 0
    finally:
        bus.close()


# --- pulses: angles, limits, speed, torque ------------------------------------------------------


def test_pulses_follow_commanded_angles_within_2us(mega: Board) -> None:
    servos = [("jaw", 1, 1, -10, 30, 2000), ("lip", 2, -1, -40, 40, 2000), ("corner", 3, 1, -40, 40, 2000)]
    profile = head(str(mega.link), servos)
    bus = patient(connected(profile))
    try:
        # limits written through the driver (torque off: EEPROM) before the goals
        bus.write("jaw", "min_position_limit", AngleMap.for_servo(profile.servo("jaw"), BRIDGE).to_ticks(-10))
        bus.write("jaw", "max_position_limit", AngleMap.for_servo(profile.servo("jaw"), BRIDGE).to_ticks(30))
        bus.set_torque(True)
        for goals in ({"jaw": 12.5, "lip": -17.3, "corner": 33.0}, {"jaw": -7.0, "lip": 25.25, "corner": -1.1}):
            bus.sync_write_goal(goals)
            t = sent(mega, profile, goals)
            for ch, (name, deg) in enumerate(goals.items()):
                width = settled(mega, ch, t + 2 * MEGA_PERIOD)
                from_ticks, from_angle = expected_us(profile, name, deg)
                assert abs(width - from_ticks) <= 1.0, (name, deg, width, from_ticks)
                assert abs(width - from_angle) <= 2.0, (name, deg, width, from_angle)
            mega.wait_until(mega.now() + 15 * MEGA_PERIOD)  # the estimate lags the pulses (τ = 30 ms)
            for _ in range(3):  # Present Position: the firmware's estimate (a read a loaded host got late: again)
                states = bus.sync_read_state()
                if all(abs(states[n].position_deg - d) <= 0.1 for n, d in goals.items()):
                    break
            for name, deg in goals.items():
                assert states[name].position_deg == pytest.approx(deg, abs=0.1)
        # a goal past the written limit goes no further than the limit (the driver clamps too)
        limit = AngleMap.for_servo(profile.servo("jaw"), BRIDGE).to_ticks(30)
        bus.write("jaw", "goal_position", limit)
        t = mega.received(simboard.writes(1, simboard.GOAL_POSITION[0], limit, 4))
        assert settled(mega, 0, t + 2 * MEGA_PERIOD) == pytest.approx(expected_us(profile, "jaw", 30)[0], abs=1.0)
    finally:
        bus.set_torque(False)
        bus.close()


def test_pulses_never_leave_the_calibrated_range(mega: Board) -> None:
    profile = head(str(mega.link), [("jaw", 1, 1, -40, 40, 2000)])
    bus = patient(connected(profile))
    try:
        bus.write("jaw", "pulse_min_us", 1300)
        bus.write("jaw", "pulse_max_us", 1650)
        bus.set_torque(True)
        for deg in (39.0, -39.0, 10.0):  # 39° is 1933 µs, -39° is 1067 µs uncalibrated
            bus.sync_write_goal({"jaw": deg})
            t = sent(mega, profile, {"jaw": deg})
            settled(mega, 0, t + 2 * MEGA_PERIOD)
        widths = [w for _, w in mega.pulses(0)]
        assert widths and min(widths) >= 1300 - 0.5 and max(widths) <= 1650 + 0.5
        assert max(widths) > 1648 and min(widths) < 1302  # it did go to both ends (to the tick inside)
        assert mega.pulses(0)[-1][1] == pytest.approx(expected_us(profile, "jaw", 10.0)[0], abs=1.0)
    finally:
        bus.close()


def test_speed_limit_holds_in_the_firmware(mega: Board) -> None:
    profile = head(str(mega.link), [("jaw", 1, 1, -40, 40, 150)])  # 150 °/s: 3 ° per 20 ms period
    bus = patient(connected(profile))
    try:
        bus.set_torque(True)
        bus.sync_write_goal({"jaw": 36.0})
        t = sent(mega, profile, {"jaw": 36.0})
        settled(mega, 0, t + 2 * MEGA_PERIOD)
        ramp = [(r, w) for r, w in mega.pulses(0) if r > t]
        widths = [w for _, w in ramp]
        raw = math.ceil(150 / BRIDGE.velocity_unit_dps)
        per_period_us = raw * BRIDGE.velocity_unit_dps * 0.02 * 1000 / 90  # µs of pulse per period
        steps = [b - a for a, b in zip(widths, widths[1:])]
        assert max(steps) <= per_period_us + 0.6, steps  # 0.5 µs timer resolution
        assert max(steps) >= per_period_us - 0.6, steps  # and it did move at the limit
        periods = sum(1 for s in steps if s > 0.4)
        assert periods == pytest.approx(36 / (raw * BRIDGE.velocity_unit_dps * 0.02), abs=1.5), steps
        # the period is the timer's: 20 ms in cycles (simavr shows a pin's edge at the end of the
        # instruction under way, so a few cycles either way when the CPU is busy then)
        gaps = [b - a for (a, _), (b, _) in zip(ramp, ramp[1:])]
        assert all(abs(g - MEGA_PERIOD) <= EDGE_CYCLES for g in gaps), gaps
    finally:
        bus.close()


def test_torque_off_means_no_pulses(mega: Board) -> None:
    profile = head(str(mega.link), [("jaw", 1, 1, -40, 40, 2000), ("lip", 2, 1, -40, 40, 2000)])
    bus = patient(connected(profile))
    try:
        before = mega.now()
        mega.wait_until(before + 3 * MEGA_PERIOD)
        assert not [p for p in mega.pulses(0) if p[0] > before]  # torque is off at power-on: nothing
        bus.set_torque(True)
        bus.sync_write_goal({"jaw": 20.0, "lip": -20.0})
        t = sent(mega, profile, {"jaw": 20.0, "lip": -20.0})
        settled(mega, 0, t + 2 * MEGA_PERIOD)
        bus.set_torque(False, ("jaw",))
        off = torque_off(mega, 1)
        mega.wait_until(off + 5 * MEGA_PERIOD)
        later = [r for r, _ in mega.pulses(0) if r > off]
        assert len(later) <= 1 and all(r < off + MEGA_PERIOD for r in later)  # the period under way at most
        assert [p for p in mega.pulses(1) if p[0] > off + 4 * MEGA_PERIOD]  # the other channel goes on
        edges = [f for f in mega.lines() if f[0] == "E" and f[2] == "0"]
        assert edges[-1][3] == "0"  # and the pin rests low
    finally:
        bus.close()


def test_watchdog_sends_to_neutral_or_releases_when_the_host_goes_quiet(mega: Board) -> None:
    profile = head(str(mega.link), [("jaw", 1, 1, -40, 40, 2000), ("lip", 2, 1, -40, 40, 2000),
                                    ("cheek", 3, 1, -40, 40, 2000)])
    bus = connected(profile)
    try:
        neutral = AngleMap.for_servo(profile.servo("jaw"), BRIDGE).to_ticks(-10)
        bus.write("jaw", "watchdog_timeout_ms", 300)
        bus.write("jaw", "neutral_position", neutral)
        bus.write("lip", "watchdog_timeout_ms", 300)
        bus.write("lip", "watchdog_action", 0)  # release
        bus.write("cheek", "watchdog_timeout_ms", 0)  # off
        bus.set_torque(True)
        bus.sync_write_goal({"jaw": 20.0, "lip": 20.0, "cheek": 20.0})
        quiet = sent(mega, profile, {"jaw": 20.0, "lip": 20.0, "cheek": 20.0})  # from here on the host says nothing
        mega.wait_until(quiet + round(0.8 * CPU_HZ))
        deadline = quiet + round(0.3 * CPU_HZ)
        jaw = mega.pulses(0)
        goal_us, neutral_us = expected_us(profile, "jaw", 20.0)[0], 1500 + (neutral - 2048) * 1000 / 1024
        assert all(abs(w - goal_us) < 1 for r, w in jaw if quiet + 3 * MEGA_PERIOD < r < deadline - MEGA_PERIOD)
        assert jaw[-1][1] == pytest.approx(neutral_us, abs=1.0)  # the watchdog's neutral
        assert not [r for r, _ in mega.pulses(1) if r > deadline + 2 * MEGA_PERIOD]  # released
        assert [r for r, _ in mega.pulses(1) if quiet + 3 * MEGA_PERIOD < r < deadline - MEGA_PERIOD]
        assert mega.pulses(2)[-1][1] == pytest.approx(expected_us(profile, "cheek", 20.0)[0], abs=1.0)
        assert mega.pulses(2)[-1][0] > deadline + 10 * MEGA_PERIOD  # no watchdog: still driven
        assert bus.read("jaw", "watchdog_status") == 1 and bus.read("lip", "torque_enable") == 0
    finally:
        bus.close()


def test_settings_survive_a_power_cycle(mega: Board) -> None:
    profile = head(str(mega.link), [("jaw", 1, 1, -40, 40, 2000)])
    bus = connected(profile)
    bus.write("jaw", "pulse_center_us", 1520)
    bus.write("jaw", "pulse_per_90deg_us", 900)
    bus.write("jaw", "watchdog_timeout_ms", 4000)
    bus.write("jaw", "homing_offset", -12)
    bus.write("jaw", "status_return_level", 1)  # RAM: back to 2 after the power cycle
    bus.close()
    mega.wait_until(mega.now() + round(2.5 * CPU_HZ))  # EEPROM writes take 3.4 ms a byte, in the background
    mega.power_cycle()
    bus = connected(profile)
    try:
        assert bus.read("jaw", "pulse_center_us") == 1520
        assert bus.read("jaw", "pulse_per_90deg_us") == 900
        assert bus.read("jaw", "watchdog_timeout_ms") == 4000
        assert bus.read("jaw", "homing_offset") == -12
        assert bus.read("jaw", "status_return_level") == 2
        bus.set_torque(True)
        bus.sync_write_goal({"jaw": 30.0})
        t = sent(mega, profile, {"jaw": 30.0})
        width = settled(mega, 0, t + 2 * MEGA_PERIOD)
        ticks = AngleMap.for_servo(profile.servo("jaw"), BRIDGE).to_ticks(30.0)
        assert width == pytest.approx(1520 + (ticks - 2048 + 12) * 900 / 1024, abs=1.0)
    finally:
        bus.close()


def test_shipped_pwm_mega_head_drives_through_the_board(mega: Board) -> None:
    profile = shipped_pwm_mega(str(mega.link))
    bus = connected(profile)
    try:
        patient(bus)
        bus.set_torque(True)
        goals = {"jaw": 25.0, "lip_upper": 10.0, "corner_right": -20.0}
        bus.sync_write_goal(goals)
        t = sent(mega, profile, goals)
        for name, deg in goals.items():
            ch = profile.servo(name).id - 1
            width = settled(mega, ch, t + 2 * MEGA_PERIOD)
            assert abs(width - expected_us(profile, name, deg)[1]) <= 2.0
        bus.safe_shutdown()  # neutral, then torque off: the pins go quiet
        off = torque_off(mega, profile.servos[-1].id)
        mega.wait_until(off + 3 * MEGA_PERIOD)
        assert not [r for ch in range(7) for r, _ in mega.pulses(ch) if r > off + MEGA_PERIOD]
    finally:
        bus.close()


def test_shipped_pwm_mega_profile_loads(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.undo()  # without the allowance the other tests get
    load_profile("pwm_mega")


# --- the ATmega328P build: PCA9685 on I2C plus two timer pins -----------------------------------


def test_uno_drives_pca9685_and_direct_channels(uno: Board) -> None:
    servos = [("pca0", 1, 1, -40, 40, 2000), ("pca7", 8, -1, -40, 40, 2000), ("d9", 17, 1, -40, 40, 2000)]
    profile = head(str(uno.link), servos)
    bus = patient(connected(profile))
    try:
        assert bus.read("d9", "pwm_channel") == 16
        bus.set_torque(True)
        goals = {"pca0": 22.2, "pca7": -13.0, "d9": 31.0}
        bus.sync_write_goal(goals)
        t = sent(uno, profile, goals)
        uno.wait_until(t + round(0.5 * CPU_HZ))
        for ch, name in ((0, "pca0"), (7, "pca7")):
            width = uno.pca(ch)[-1][1]
            from_ticks, from_angle = expected_us(profile, name, goals[name])
            assert abs(width - from_ticks) <= 2.0 + 0.01  # a PCA9685 step is 4 µs at 61 Hz
            assert abs(width - from_angle) <= 2.5
        width = settled(uno, 16, t + 2 * UNO_PERIOD)
        assert abs(width - expected_us(profile, "d9", 31.0)[0]) <= 1.0
        last = uno.pulses(16)[-4:]
        periods = [b - a for (a, _), (b, _) in zip(last, last[1:])]
        assert all(abs(p - UNO_PERIOD) <= EDGE_CYCLES for p in periods)
        assert all(f[4] == "16384000" for f in uno.lines() if f[0] == "P")  # the PCA9685's period, ns
        bus.set_torque(False)
        off = torque_off(uno, 17)
        uno.wait_until(off + 3 * UNO_PERIOD)
        assert uno.pca(0)[-1][1] == 0 and uno.pca(7)[-1][1] == 0  # full off: no pulses
        assert not [r for r, _ in uno.pulses(16) if r > off + UNO_PERIOD]
    finally:
        bus.close()


def test_uno_without_a_pca9685_reports_a_hardware_error(build: Path, tmp_path: Path) -> None:
    board = Board(build, "atmega328p", tmp_path, "--no-pca")
    try:
        profile = head(str(board.link), [("pca0", 1, 1, -40, 40, 2000), ("d9", 17, 1, -40, 40, 2000)])
        bus = connected(profile)
        try:
            states = bus.sync_read_state()
            assert "electrical_shock" in states["pca0"].alarms
            assert not states["d9"].alarms
            assert bus.read("pca0", "hardware_error_status") == 0x10
            with pytest.raises(Exception, match="result_fail"):
                bus.write("pca0", "torque_enable", 1)
            bus.write("d9", "torque_enable", 1)  # the timer pins still work
        finally:
            bus.close()
    finally:
        board.stop()


# --- a track through the firmware, to the MuJoCo face and video ----------------------------------


@pytest.mark.render
def test_a_track_plays_through_the_firmware_to_video(build: Path, tmp_path: Path) -> None:
    """firmware/sim/play_through.py as a user runs it: the babble's first 2.5 s retargeted for pwm_mega,
    played by DynamixelBus through the simulated Mega, its pulses driving the MuJoCo face, rendered.
    The test checks what the script wrote against its own references: the track itself, the board's
    log and the decoded video."""
    import imageio_ffmpeg
    import numpy as np

    from animaface.controller.measure import xcorr_lag_s
    from animaface.controller.playback import intended_angles, plan_commands
    from animaface.controller.sample import synthesize_track
    from animaface.controller.track import Track
    from animaface.controller.trackio import write_track
    from animaface.sim.render import check_mp4

    full = synthesize_track()
    keep = full.times <= 2.5
    track = Track(full.times[keep], full.names, full.values[keep])
    write_track(track, tmp_path / "babble.csv")
    out, angles, kept = tmp_path / "through.mp4", tmp_path / "angles.csv", tmp_path / "board"
    fps = 15
    done = subprocess.run([sys.executable, str(FIRMWARE / "sim" / "play_through.py"), "--build", str(build),
                           "--track", str(tmp_path / "babble.csv"), "--out", str(out), "--fps", str(fps),
                           "--width", "320", "--height", "240", "--no-shadows", "--angles", str(angles),
                           "--keep", str(kept), "--latency-timer-ms", "100", "--timeout-ms", "300",
                           "--cycle-budget-ms", "800", "--read-every", "25"],  # simavr may be slower than a busy AVR
                          capture_output=True, text=True, timeout=300, env={**os.environ, "MUJOCO_GL": "egl"})
    assert done.returncode == 0, done.stdout + done.stderr
    summary = json.loads(done.stdout.strip().splitlines()[-1])
    figures = {k: summary[k] for k in ("jaw", "arrival_jitter_ms", "loop", "driver_stats")}

    # the MP4 is whole and holds every frame of the track's duration
    check_mp4(out)
    frames = [np.frombuffer(f, np.uint8).reshape(240, 320, 3).astype(float)
              for f in list(imageio_ffmpeg.read_frames(str(out)))[1:]]
    assert len(frames) == summary["frames"] == int(np.floor(track.times[-1] * fps)) + 1

    # the face's jaw follows the track (compensation leads the servos by the head's latency, so
    # through the firmware's delay and the servo the face is on time, to the plan's control period
    # and the arrival jitter of a loaded machine), not just the commands
    profile = load_profile("pwm_mega")
    table = np.genfromtxt(angles, delimiter=",", names=True)
    ref = intended_angles(track, profile, table["time"])[:, profile.servo_names.index("jaw")]
    face = table["jaw_face"]
    assert np.abs(table["jaw_track"] - ref).max() < 1e-3  # the script's reference is the track's
    lag = xcorr_lag_s(ref, face, 100.0)
    assert abs(lag) <= profile.control_period_s + 0.005, figures
    shifted = np.interp(table["time"] + lag, table["time"], face)
    assert np.corrcoef(ref, shifted)[0, 1] > 0.9, figures
    assert np.ptp(face) > 0.7 * np.ptp(ref) > 5.0  # it opened and closed, by most of the track's range

    # the face was moved by the board's pulses: the widest jaw pulse is the plan's widest jaw goal
    plan = plan_commands(track, profile)
    widest = simboard.goal_ticks(profile.servo("jaw"), float(plan.angles[:, 0].max()))
    log = [ln.split() for ln in (kept / "board.log").read_text().splitlines() if ln.strip()]
    jaw_pulses = [w for _, w in simboard.pulses(log, 0)]
    assert max(jaw_pulses) == pytest.approx(1500 + (widest - 2048) * 1000 / 1024, abs=6.0)  # a goal skipped: 0.5°
    assert summary["pulses"]["jaw"] >= 2.5 / 0.02  # a pulse every 20 ms while the track played

    # and the video shows it: the frame with the jaw open differs from the one with it shut far more
    # than neighbouring frames differ from each other
    at = [int(np.argmin(np.abs(table["time"] - k / fps))) for k in range(len(frames))]
    opened, shut = int(np.argmax(face[at])), int(np.argmin(face[at]))
    change = np.abs(frames[opened] - frames[shut]).mean()
    steps = np.median([np.abs(a - b).mean() for a, b in zip(frames, frames[1:])])
    assert change > 3 * steps and change > 1.0, (change, steps)


# --- calibration through the bridge ----------------------------------------------------------------


def test_calibration_runs_through_the_bridge(mega: Board, tmp_path: Path) -> None:
    """`animaface calibrate apply`, `verify` and `latency` on the shipped pwm_mega head against the
    simulated Mega; `setup` refuses the board with its reason (every channel answers)."""
    from animaface.calibration.store import read_profile, save_profile

    path = tmp_path / "head.yaml"
    data = shipped_pwm_mega(str(mega.link)).model_dump(mode="json", exclude_none=True)
    data["bus"]["latency_timer_ms"] = 100.0  # waits a loaded machine does not outlast
    save_profile(parse_profile(data, "pwm_head"), path)

    def calibrate(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([*simboard.animaface_command(), "calibrate", *args, "--head", str(path)],
                              capture_output=True, text=True, timeout=180, env={**os.environ, "COLUMNS": "200"})

    # apply: the profile's limits go into each channel's EEPROM registers
    done = calibrate("apply")
    assert done.returncode == 0, done.stdout + done.stderr
    limits = {ln.split(":")[0].strip(): tuple(map(int, ln.rsplit("limits ", 1)[1].split(".."))) for ln in
              done.stdout.splitlines() if "limits " in ln}
    profile = read_profile(path)
    assert set(limits) == set(profile.servo_names)
    bus = connected(profile)
    try:
        for name, (lo, hi) in limits.items():
            assert (bus.read(name, "min_position_limit"), bus.read(name, "max_position_limit")) == (lo, hi)
            assert (lo, hi) == AngleMap.for_servo(profile.servo(name), BRIDGE).tick_range(
                profile.servo(name).min_deg, profile.servo(name).max_deg)
        bus.write("jaw", "estimate_time_constant_ms", 100)  # what latency should find (below)
    finally:
        bus.close()

    # verify: the board matches the profile, and it moved (pulses) through the poses
    before = mega.now()
    done = calibrate("verify")
    assert done.returncode == 0 and "every servo matches" in done.stdout, done.stdout + done.stderr
    assert [r for r, _ in mega.pulses(0) if r > before]

    # latency measures what Present Position is on the bridge: the firmware's estimate (τ 100 ms now;
    # a window of 7 τ for the fit)
    done = calibrate("latency", "--servo", "jaw", "--steps", "2", "--window", "0.7")
    assert done.returncode == 0, done.stdout + done.stderr
    jaw = read_profile(path).servo("jaw").latency
    # (the split between dead time and time constant drifts with a loaded host's read timing, their sum
    # far less: about 40 ms at the default τ of 30 ms, well above 80 ms at 100)
    assert jaw.dead_time_s >= 0 and jaw.time_constant_s > 0, jaw
    assert 0.08 < jaw.dead_time_s + jaw.time_constant_s < 0.5, jaw

    # a wrong limit in a channel's EEPROM is caught
    bus = connected(profile)
    try:
        bus.write("lip_upper", "max_position_limit", limits["lip_upper"][1] - 50)
    finally:
        bus.close()
    done = calibrate("verify", "--no-motion")
    assert done.returncode != 0 and "lip_upper" in done.stdout and "position limits" in done.stdout, done.stdout

    # set-up gives one servo its ID on a bus of one: a board's twelve channels all answer
    done = calibrate("setup", "--port", str(mega.link), "--servo", "jaw", "--yes", "--ids", "0-13",
                     "--baud", "1000000")
    assert done.returncode != 0
    assert "connect only the jaw servo" in done.stderr and len(done.stderr.strip().splitlines()) == 1, done.stderr


# --- timed frames: goals tagged with a play time on the board's clock ------------------------------


def test_timed_frames_reach_the_pins_at_their_play_times_whatever_the_host_jitter(mega: Board) -> None:
    """The same goals, sent at the same jittered host times (0-25 ms extra), as timed frames to the jaw
    and as plain goals to the lip: the jaw's pulses change exactly on the tagged period starts, the
    lip's whenever its goal happened to arrive. Times are the board's (its log in simulated cycles,
    mapped to its clock by the clock reads), so a loaded host only makes frames later, which the
    board counts: those are the only ones that may miss their time."""
    import timed_jitter  # firmware/sim/timed_jitter.py

    profile = head(str(mega.link), [("jaw", 1, 1, -40, 40, 2000), ("lip", 2, 1, -40, 40, 2000)])
    bus = patient(connected(profile))
    try:
        frames = timed_jitter.synced_frames(bus)
        assert frames.period_us == 20_000 and frames.capacity == 16
        # (a window wider than a period meets a motion step whatever a starved host adds to it)
        sent = timed_jitter.play_jittered(bus, frames, "jaw", "lip", n=24, jitter_ms=25.0, lead_periods=4)
        origin = timed_jitter.settle(mega, frames, sent, 0)
        status = frames.status()
        timed = timed_jitter.changes(mega, sent, 0, True, origin, frames.period_us)
        plain = timed_jitter.changes(mega, sent, 1, False, origin, frames.period_us)
    finally:
        bus.close()
    widths = {s.goal_deg: expected_us(profile, "jaw", s.goal_deg)[0] for s in sent}
    in_time = timed_jitter.in_time(timed, timed_jitter.STEP_CUT_US + 1_000)
    assert len(in_time) >= 0.75 * len(sent), (status, [(c.play_us - c.arrived_us) for c in timed])
    for c, s in zip(timed, sent):
        if c in in_time:  # exactly on the tagged pulse start (simavr moves a pin a few cycles late)
            assert c.error_us is not None and abs(c.error_us) * CYC_US <= EDGE_CYCLES, (c, s)
            assert c.width_us == pytest.approx(widths[s.goal_deg], abs=1.0)
    late = sum(1 for c in timed if c.arrived_us > c.play_us - timed_jitter.STEP_CUT_US)
    assert status.late <= late + 1 and status.dropped == 0 and status.queued == 0, status
    # plain goals: each shows at the first pulse after the motion step that follows its arrival, so the
    # host's jitter moves it by whole periods
    period = frames.period_us
    shown = [c for c in plain if c.changed_us is not None]  # (two that a slow host sent close together: one)
    assert len(shown) >= 0.5 * len(sent)  # (a host starved on a busy machine sends many close together)
    for c in shown:
        assert c.arrived_us < c.changed_us <= c.arrived_us + period + timed_jitter.STEP_CUT_US + 1_500, c  # type: ignore[operator]
    errors = {c.error_us for c in shown}
    assert len(errors) >= 2, errors  # not all in the same period: the jitter reached the pins


def _judged(board: Board, channel: int, origin: int, period_us: int, ahead_us: int,
            capacity: int = 16) -> tuple[list, list]:
    """The timed frames in the board's log for `channel` that arrived `ahead_us` before their play time
    into a buffer with room, and those of them whose pulse at that time was not their goal (on a
    default channel: 1500 µs at 2048, 1000 µs per 90°). Judged by play time, not by pairing frames
    with pulse changes: a late frame that the next one supersedes in the same step changes nothing of
    its own. A frame that came while `capacity` earlier ones may still have been buffered (each is
    surely taken by its play time, or a period after it came if it came late) may have been refused,
    as the rules say: not judged."""
    import timed_jitter

    frames = timed_jitter.shown(board.lines(), channel, origin, period_us)

    def room(k: int) -> bool:
        t = frames[k].arrived_us
        return sum(1 for f in frames[:k] if f.arrived_us < t < max(f.play_us, f.arrived_us + period_us)) < capacity

    in_time = [s for k, s in enumerate(frames) if s.arrived_us <= s.play_us - ahead_us and room(k)]
    wrong = [s for s in in_time if s.error_us is None or abs(s.error_us) * CYC_US > EDGE_CYCLES
             or s.width_us is None or abs(s.width_us - (1500 + (s.goal - 2048) * 1000 / 1024)) > 1.0]
    return in_time, wrong


@pytest.mark.parametrize("board", ["mega", "uno"])
def test_timed_frames_keep_their_pulse_starts_while_the_host_reads_state_in_the_motion_step(
        board: str, build: Path, tmp_path: Path) -> None:
    """A SYNC READ of several channels' state sent into the window of the motion step: its answers cost
    the board as much CPU as their wire time (3 ms on the Mega), and a step left waiting behind them
    showed its frame a period late (10-12 of 24 frames before the firmware ran a due step ahead of
    each answer); a packet heard mid-step also tripped the watchdog of the channels stepped after it
    (the Uno's D9 comes 17th), which sent the frame's goal to neutral."""
    import timed_jitter

    mcu, period, step_before, timed = {"mega": ("atmega2560", 20_000, timed_jitter.STEP_CUT_US, ("jaw", 1)),
                                       "uno": ("atmega328p", 16_384, timed_jitter.UNO_STEP_CUT_US, ("d9", 17))}[board]
    b = Board(build, mcu, tmp_path)
    others = [(f"s{i}", i, 1, -40, 40, 2000) for i in range(2, 8)]
    profile = head(str(b.link), [(timed[0], timed[1], 1, -40, 40, 2000), *others])
    bus = patient(connected(profile))
    try:
        frames = timed_jitter.synced_frames(bus)
        sent = timed_jitter.play_jittered(bus, frames, timed[0], None, n=24, jitter_ms=0.0,
                                          read_in_step_us=step_before, sync_every=4)
        origin = timed_jitter.settle(b, frames, sent, timed[1] - 1, min_changes=0)  # judged by play time
        status = frames.status()
    finally:
        bus.close()
        b.stop()
    in_time, wrong = _judged(b, timed[1] - 1, origin, period, step_before + 1_000, frames.capacity)
    assert len(in_time) >= 3, (status, in_time)  # (a loaded machine's host sends many too late to judge)
    assert not wrong, (status, wrong)


def test_timed_frames_keep_their_pulse_starts_with_plays_traffic_in_the_motion_step(mega: Board) -> None:
    """`play`'s traffic from a late host: every period a timed SYNC WRITE of seven channels (for six
    periods on) and a SYNC READ of their state, both sent as the Mega's motion step is due. Every
    channel's every frame shows on its pulse start. With the step 15 ms into the period (4 ms before
    the quiet part ends) the burst's bytes, about twice their wire time to parse, held the later
    channels' steps past it: 6-35 of 40 frames of channels 1-6 showed a period late (this test judged
    only channel 0 then)."""
    import random
    import time

    import timed_jitter

    profile = head(str(mega.link), [(f"s{i}", i, 1, -40, 40, 2000) for i in range(1, 8)])
    # answers end each wait at once, so the loop keeps play's pace; the waits are what a loaded machine
    # needs when the simulation lags (an answer may also wait for a due step: up to 2.2 ms)
    bus = patient(simboard.connected(profile, None, latency_timer_ms=10.0, retries=3, cycle_budget_s=0.8))
    try:
        frames = timed_jitter.synced_frames(bus)
        period = frames.period_us
        first = frames.next_period_start(frames.board_us() + 5 * period)
        rng = random.Random(3)
        sent = []
        for k in range(40):
            if k and k % 8 == 0:
                frames.sync()
            play = first + k * period
            goal = 6.0 if k % 2 == 0 else 0.0
            # sent as the step is due, 6 periods ahead (the buffer holds 16): a host late by up to
            # 100 ms still sends in time, and its packets land in the window whatever frame they carry
            at = frames.host_s(play - 6 * period + timed_jitter.STEP_AT_US + round(rng.uniform(0, 1_500)))
            while (left := at - time.monotonic()) > 0:
                time.sleep(left)
            frames.send(play, {f"s{i}": goal + i * 0.5 for i in range(1, 8)})
            bus.sync_read_state()
            sent.append(timed_jitter.Sent(play, goal, time.monotonic()))
        timed_jitter.settle(mega, frames, sent, 0, min_changes=0)  # judged by play time, below
    finally:
        bus.close()
    for channel in range(7):  # each on its own timer's period starts (simavr's four timers differ by a few cycles)
        own = timed_jitter.clock_origin(mega.lines(), period, [r for r, _ in mega.pulses(channel)])
        in_time, wrong = _judged(mega, channel, own, period, timed_jitter.STEP_CUT_US + 1_000)
        assert len(in_time) >= 10, (channel, in_time)
        assert not wrong, (channel, wrong)


def test_timed_frames_on_the_uno_and_its_stack(uno: Board) -> None:
    """The ATmega328P build: a 2-frame buffer, 16.384 ms periods; timed frames on a Timer1 pin (D9)
    change it on their tagged period starts; and its 2 KB leave the stack room (the harness paints
    RAM and reports what the stack never reached)."""
    import timed_jitter

    profile = head(str(uno.link), [("d9", 17, 1, -40, 40, 2000), ("d10", 18, 1, -40, 40, 2000)])
    bus = patient(connected(profile))
    try:
        frames = timed_jitter.synced_frames(bus)
        assert (frames.period_us, frames.capacity) == (16_384, 2)
        sent = timed_jitter.play_jittered(bus, frames, "d9", "d10", n=12)
        origin = timed_jitter.settle(uno, frames, sent, 16)
        status = frames.status()
        timed = timed_jitter.changes(uno, sent, 16, True, origin, frames.period_us)
        frames.send(frames.next_period_start(frames.board_us() + 2_000_000), {"d9": 10.0})
        assert frames.status().queued == 1
        frames.clear()  # a stopped show's frames do not play on
        assert frames.status().queued == 0
    finally:
        bus.close()
    cut = timed_jitter.UNO_STEP_CUT_US  # the motion step is 8 ms into the period
    in_time = timed_jitter.in_time(timed, cut + 1_000)
    seen = f"{status}\n" + "\n".join(f"{c} error {c.error_us}" for c in timed)
    assert len(in_time) >= 3, seen
    assert status.dropped == 0, seen
    assert all(c.error_us is not None and abs(c.error_us) * CYC_US <= EDGE_CYCLES for c in in_time), seen
    uno.stop()
    free = int(uno.output.read_text().rsplit("stack: ", 1)[1].split()[0])
    assert free >= 48, f"the ATmega328P's stack came within {free} bytes of .bss"


# --- standalone shows: a baked plan in the board's flash, played on its trigger, no host -----------


def _show_plan(profile: HeadProfile, rows: int, lead_s: float) -> "Plan":
    """A plan for `profile`'s servos: each a slow sine (2.5° a row at most, well within the firmware's
    speed limit), a different phase each, the sound `lead_s` after row 0."""
    import numpy as np

    from animaface.controller.bake import Plan

    k = np.arange(rows)[:, None]
    phase = np.arange(len(profile.servos))[None, :]
    commands = (10.0 * np.sin(2 * np.pi * k / 25 + phase)).astype(np.float32)
    return Plan(head=profile, t0_s=-lead_s, commands=commands, intended=commands.copy(),
                sound=np.zeros(0, np.int16), sound_rate=16_000, cues=())


@pytest.mark.parametrize("board", ["mega", "uno"])
def test_a_standalone_show_plays_from_flash_on_its_trigger_with_no_host(board: str, build: Path,
                                                                          tmp_path: Path) -> None:
    """The show's HEX written over the firmware as `avrdude -D` would; no host ever opens the port. A
    press of the trigger: a second later the channel's pulses are the show's rows, one a period, each
    exactly the goal the driver would have sent; the cue output rises at the sound's time; after the
    last row the channel goes to neutral, then its pulses stop (torque off)."""
    import numpy as np

    from animaface.controller.bus.board_show import BOARDS, show_image, write_show_hex

    mcu, period_us, servos = {"mega": ("atmega2560", 20_000, [("jaw", 1), ("lip", 3)]),
                              "uno": ("atmega328p", 16_384, [("d9", 17), ("pca", 2)])}[board]
    profile = head("/dev/null", [(n, i, 1, -40, 40, 600) for n, i in servos])
    plan = _show_plan(profile, rows=60, lead_s=0.1)
    image = show_image(plan, BOARDS[board])
    hexfile = write_show_hex(image, tmp_path / "show.hex")
    b = Board(build, mcu, tmp_path, "--show", str(hexfile), "--trigger", "300")
    try:
        done_s = 0.3 + 1.0 + 60 * 0.02 + 1.0 + 0.3  # press, lead-in, rows, ending, margin
        b.wait_until(round(done_s * CPU_HZ), timeout_s=60)
    finally:
        b.stop()
    lines = b.lines()
    channel = servos[0][1] - 1
    got = simboard.pulses(lines, channel)
    widths = np.array([w for _, w in got])
    ticks = np.frombuffer(image.data[20 + 2:20 + 2 + 2 * 2 * 60], dtype="<u2").reshape(60, 2)[:, 0]
    want = 1500 + (ticks.astype(float) - 2048) * 1000 / 1024  # a default channel: 1000 µs per 90°
    # rows are 20 ms each, the pulses a period each (the Uno's 16.384 ms: the row due at each pulse start)
    rises_us = np.array([r for r, _ in got]) / CYC_US
    start = next(i for i in range(len(got) - 3)
                 if all(abs(widths[i + j] - want[min(int(j * period_us / 20_000), 59)]) <= 1.0 for j in range(4))
                 and rises_us[i] > 1.2e6)
    t0 = rises_us[start]
    assert 1.2e6 < t0 < 1.4e6, t0  # the press at 300 ms, two steps to count it, the 1 s lead-in
    shown = [(t, w) for t, w in zip(rises_us[start:], widths[start:]) if t < t0 + 60 * 20_000]
    assert len(shown) >= 60 * 20_000 // period_us - 1
    for t, w in shown:
        row = int(round(t - t0) // 20_000)
        assert abs(w - want[row]) <= 1.0, (t - t0, row, w, want[row])
    after = [(t, w) for t, w in zip(rises_us, widths) if t >= t0 + 60 * 20_000]
    assert after and all(abs(w - 1500) <= abs(want[-1] - 1500) + 1 for _, w in after)  # heading for neutral
    assert abs(after[-1][1] - 1500) <= 1.0  # there
    assert after[-1][0] < t0 + 60 * 20_000 + 1.0e6 + period_us + 100  # then no more pulses: torque off
    cue = [(int(f[1]) / CYC_US, int(f[3])) for f in lines if f[0] == "E" and int(f[2]) == 31]
    assert [v for _, v in cue] == [1, 0], cue
    rise, fall = cue[0][0], cue[1][0]
    assert abs(rise - (t0 + 100_000)) <= period_us / 2 + 1_000, rise - t0  # at the sound: the step nearest it
    end = t0 + 60 * 20_000  # the last row's end: the cue falls at the step for the first pulse after it
    assert end - period_us - 1_000 <= fall <= end + period_us, fall - t0
