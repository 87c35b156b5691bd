"""The PWM bridge's AVR binaries run in simavr, driven by the project's DynamixelBus over the real
dynamixel_sdk through a pseudo-terminal: scan, connect, limits, goals, then the pulse widths read
off the simulated pins (and the simulated PCA9685 of the ATmega328P build) are checked against
the commanded angles, the speed limit, torque off, the watchdog and settings across a power cycle.

Every timing check is in simulated AVR cycles (deterministic); wall-clock waits only give the
simulation time to get there, with generous limits for a loaded machine.
"""

from __future__ import annotations

import math
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from animaface.calibration import profile as profile_mod
from animaface.calibration.profile import HeadProfile, load_profile, parse_profile
from animaface.controller.bus.dynamixel import DynamixelBus
from animaface.controller.bus.tables import model
from animaface.controller.bus.units import AngleMap
from animaface.controller.errors import BusError

FIRMWARE = Path(__file__).resolve().parents[1] / "firmware"
CPU_HZ = 16_000_000
CYC_US = CPU_HZ // 1_000_000
MEGA_PERIOD = 20_000 * CYC_US  # cycles per PWM period
UNO_PERIOD = 16_384 * CYC_US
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


class Board:
    """One simulated board: the harness process, its pty (a symlink), its log and its EEPROM file."""

    def __init__(self, build: Path, mcu: str, folder: Path, *extra: str) -> None:
        self.folder = folder
        self.link = folder / "tty"
        self.logfile = folder / "board.log"
        self.eeprom = folder / "eeprom.bin"
        self.mcu = mcu
        elf = build / ("bridge_mega.elf" if mcu == "atmega2560" else "bridge_uno.elf")
        self.args = [str(build / "simboard"), "--mcu", mcu, "--elf", str(elf), "--eeprom", str(self.eeprom),
                     "--log", str(self.logfile), "--link", str(self.link), *extra]
        self.proc: subprocess.Popen[str] | None = None
        self.start()

    def start(self) -> None:
        with open(self.folder / "board.out", "a") as out:  # a file: a full pipe would stall the simulation
            self.proc = subprocess.Popen(self.args, stdout=out, stderr=subprocess.STDOUT, text=True)
        deadline = time.monotonic() + 30
        while not self.link.exists() or not self.logfile.exists() or "S " not in self.logfile.read_text():
            if self.proc.poll() is not None or time.monotonic() > deadline:  # up, and the AVR has run 10 ms
                self.proc.kill()
                raise RuntimeError(f"simboard did not start: {(self.folder / 'board.out').read_text()}")
            time.sleep(0.02)

    def stop(self) -> None:
        """Power off: the harness saves the EEPROM on SIGTERM."""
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

    # --- what the scope saw ---------------------------------------------------------------------
    def lines(self) -> list[list[str]]:
        return [ln.split() for ln in self.logfile.read_text().splitlines() if ln.strip()]

    def last_rx(self) -> int:
        """Cycle of the last byte from the host, once the log has it (the harness flushes every 10 ms)."""
        time.sleep(0.05)
        rx = [int(f[1]) for f in self.lines() if f[0] == "R"]
        assert rx, "the board never heard the host"
        return rx[-1]

    def now(self) -> int:
        """The latest cycle the log shows (pin edges and host bytes alike)."""
        return max((int(f[1]) for f in self.lines()), default=0)

    def pulses(self, channel: int) -> list[tuple[int, float]]:
        """(rise cycle, width µs) of every complete pulse on a timer pin."""
        out: list[tuple[int, float]] = []
        rise: int | None = None
        for f in self.lines():
            if f[0] == "E" and int(f[2]) == channel:
                cycle, level = int(f[1]), int(f[3])
                if level == 1:
                    rise = cycle
                elif rise is not None:
                    out.append((rise, (cycle - rise) / CYC_US))
                    rise = None
        return out

    def pca(self, channel: int) -> list[tuple[int, float]]:
        """(cycle, width µs) of every change of a PCA9685 output."""
        return [(int(f[1]), int(f[3]) / 1000.0) for f in self.lines() if f[0] == "P" and int(f[2]) == channel]

    def wait_for(self, what: Callable[[], bool], timeout_s: float = 20.0) -> None:
        deadline = time.monotonic() + timeout_s
        while not what():
            assert time.monotonic() < deadline, "the simulated board did not get there in time"
            time.sleep(0.05)

    def wait_until(self, cycle: int, timeout_s: float = 20.0) -> None:
        """Until the simulation has passed `cycle` (its log shows a later event)."""
        self.wait_for(lambda: self.now() > cycle, timeout_s)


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
    """A connected driver. On a heavily loaded machine the simulator's pty thread can sit on answers past
    even these waits (its log shows every one sent within a millisecond of simulated time), so
    connect() is given three chances; a board that does not answer at all still fails."""
    for attempt in range(3):
        bus = DynamixelBus(profile, port=port, **FAST)
        try:
            bus.connect()
            return bus
        except BusError:
            bus.close()
            if attempt == 2:
                raise
            time.sleep(0.2)
    raise AssertionError("unreachable")


def expected_us(profile: HeadProfile, name: str, deg: float) -> tuple[float, float]:
    """Pulse for `deg` on a default channel (1500 µs at tick 2048, 1000 µs per 90°): from the ticks the
    driver sends, and straight from the angle."""
    s = profile.servo(name)
    ticks = AngleMap.for_servo(s, BRIDGE).to_ticks(deg)
    return 1500 + (ticks - 2048) * 1000 / 1024, 1500 + s.direction * deg * 1000 / 90


def settled(board: Board, channel: int, after: int, n: int = 3) -> float:
    """Width of the last pulses of a channel once `n` of them since cycle `after` agree."""
    def ok() -> bool:
        ws = [w for r, w in board.pulses(channel) if r > after]
        return len(ws) >= n and max(ws[-n:]) - min(ws[-n:]) < 0.01
    board.wait_for(ok)
    return board.pulses(channel)[-1][1]


# --- scanning and connecting ------------------------------------------------------------------


def test_bus_scan_finds_every_channel_of_the_board(mega: Board) -> None:
    done = subprocess.run([sys.executable, "-m", "animaface.controller", "bus", "scan", "--port", str(mega.link),
                           "--protocol", "dynamixel", "--baud", "1000000", "--ids", "0-20", "--timeout-ms", "50"],
                          capture_output=True, text=True, timeout=120, env={**os.environ, "COLUMNS": "200"})
    assert done.returncode == 0, done.stdout + done.stderr
    rows = [ln for ln in done.stdout.splitlines() if "PWM-BRIDGE" in ln]
    ids = sorted(int(ln.split("│")[3]) for ln in rows)
    assert ids == list(range(1, 13))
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
    bus = connected(profile)
    try:
        # limits written through the driver (torque off: EEPROM) before the goals
        bus.write("jaw", "min_position_limit", AngleMap.for_servo(profile.servo("jaw"), BRIDGE).to_ticks(-10))
        bus.write("jaw", "max_position_limit", AngleMap.for_servo(profile.servo("jaw"), BRIDGE).to_ticks(30))
        bus.set_torque(True)
        for goals in ({"jaw": 12.5, "lip": -17.3, "corner": 33.0}, {"jaw": -7.0, "lip": 25.25, "corner": -1.1}):
            bus.sync_write_goal(goals)
            t = mega.last_rx()
            for ch, (name, deg) in enumerate(goals.items()):
                width = settled(mega, ch, t + 2 * MEGA_PERIOD)
                from_ticks, from_angle = expected_us(profile, name, deg)
                assert abs(width - from_ticks) <= 1.0, (name, deg, width, from_ticks)
                assert abs(width - from_angle) <= 2.0, (name, deg, width, from_angle)
            mega.wait_until(mega.now() + 15 * MEGA_PERIOD)  # the estimate lags the pulses (τ = 30 ms)
            states = bus.sync_read_state()  # Present Position: the firmware's estimate
            for name, deg in goals.items():
                assert states[name].position_deg == pytest.approx(deg, abs=0.1)
        # a goal past the written limit goes no further than the limit (the driver clamps too)
        bus.write("jaw", "goal_position", AngleMap.for_servo(profile.servo("jaw"), BRIDGE).to_ticks(30))
        t = mega.last_rx()
        assert settled(mega, 0, t + 2 * MEGA_PERIOD) == pytest.approx(expected_us(profile, "jaw", 30)[0], abs=1.0)
    finally:
        bus.set_torque(False)
        bus.close()


def test_pulses_never_leave_the_calibrated_range(mega: Board) -> None:
    profile = head(str(mega.link), [("jaw", 1, 1, -40, 40, 2000)])
    bus = connected(profile)
    try:
        bus.write("jaw", "pulse_min_us", 1300)
        bus.write("jaw", "pulse_max_us", 1650)
        bus.set_torque(True)
        for deg in (39.0, -39.0, 10.0):  # 39° is 1933 µs, -39° is 1067 µs uncalibrated
            bus.sync_write_goal({"jaw": deg})
            t = mega.last_rx()
            settled(mega, 0, t + 2 * MEGA_PERIOD)
        widths = [w for _, w in mega.pulses(0)]
        assert widths and min(widths) >= 1300 - 0.5 and max(widths) <= 1650 + 0.5
        assert max(widths) > 1648 and min(widths) < 1302  # it did go to both ends (to the tick inside)
        assert mega.pulses(0)[-1][1] == pytest.approx(expected_us(profile, "jaw", 10.0)[0], abs=1.0)
    finally:
        bus.close()


def test_speed_limit_holds_in_the_firmware(mega: Board) -> None:
    profile = head(str(mega.link), [("jaw", 1, 1, -40, 40, 150)])  # 150 °/s: 3 ° per 20 ms period
    bus = connected(profile)
    try:
        bus.set_torque(True)
        bus.sync_write_goal({"jaw": 36.0})
        t = mega.last_rx()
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
        # the period is the timer's: 20 ms in cycles
        gaps = [b - a for (a, _), (b, _) in zip(ramp, ramp[1:])]
        assert all(g == MEGA_PERIOD for g in gaps), gaps
    finally:
        bus.close()


def test_torque_off_means_no_pulses(mega: Board) -> None:
    profile = head(str(mega.link), [("jaw", 1, 1, -40, 40, 2000), ("lip", 2, 1, -40, 40, 2000)])
    bus = connected(profile)
    try:
        before = mega.now()
        mega.wait_until(before + 3 * MEGA_PERIOD)
        assert not [p for p in mega.pulses(0) if p[0] > before]  # torque is off at power-on: nothing
        bus.set_torque(True)
        bus.sync_write_goal({"jaw": 20.0, "lip": -20.0})
        t = mega.last_rx()
        settled(mega, 0, t + 2 * MEGA_PERIOD)
        bus.set_torque(False, ("jaw",))
        off = mega.last_rx()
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
        quiet = mega.last_rx()  # from here on the host says nothing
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
        t = mega.last_rx()
        width = settled(mega, 0, t + 2 * MEGA_PERIOD)
        ticks = AngleMap.for_servo(profile.servo("jaw"), BRIDGE).to_ticks(30.0)
        assert width == pytest.approx(1520 + (ticks - 2048 + 12) * 900 / 1024, abs=1.0)
    finally:
        bus.close()


def test_shipped_pwm_mega_head_drives_through_the_board(mega: Board) -> None:
    profile = load_profile("pwm_mega")
    bus = connected(profile, str(mega.link))
    try:
        bus.set_torque(True)
        goals = {"jaw": 25.0, "lip_upper": 10.0, "corner_right": -20.0}
        bus.sync_write_goal(goals)
        t = mega.last_rx()
        for name, deg in goals.items():
            ch = profile.servo(name).id - 1
            width = settled(mega, ch, t + 2 * MEGA_PERIOD)
            assert abs(width - expected_us(profile, name, deg)[1]) <= 2.0
        bus.safe_shutdown()  # neutral, then torque off: the pins go quiet
        off = mega.last_rx()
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
    bus = connected(profile)
    try:
        assert bus.read("d9", "pwm_channel") == 16
        bus.set_torque(True)
        goals = {"pca0": 22.2, "pca7": -13.0, "d9": 31.0}
        bus.sync_write_goal(goals)
        t = uno.last_rx()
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
        assert all(p == UNO_PERIOD for p in periods)
        assert all(f[4] == "16384000" for f in uno.lines() if f[0] == "P")  # the PCA9685's period, ns
        bus.set_torque(False)
        off = uno.last_rx()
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
