"""Every command that moves servos, stopped by SIGINT or SIGTERM, leaves the head at neutral with
torque off, and leaves nothing behind (processes, temporary folders, half-written files).

Each command runs as a user runs it (`python -m animaface.sim …`, so the entry point's
stop path is the one tested) against servos on the virtual workbench in this process; it is
signalled once the head is really moving (torque on, a goal away from neutral).
"""

from __future__ import annotations

import os
import pty
import select
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from conftest import calibrated_bench

from animaface.sim.workbench import VirtualHead
from animaface.controller.profile import HeadProfile
from animaface.calibration.store import save_profile

pytestmark = pytest.mark.emulated  # in-process emulators answer against the wall clock: `make test` runs these apart

CLI = [sys.executable, "-m", "animaface.sim"]
# Both signals take one path (controller.stopping); each command is stopped by the one a user of
# it is likeliest to send (a service manager's SIGTERM, a person's Ctrl-C), both where it matters.


@pytest.fixture()
def bench(tmp_path: Path) -> Iterator[tuple[VirtualHead, HeadProfile, Path]]:
    for vh, profile in calibrated_bench("dynamixel_xl330"):
        path = tmp_path / "head.yaml"
        save_profile(profile, path)
        yield vh, profile, path


def _wait(what: str, done: "callable[[], bool]", proc: subprocess.Popen, timeout_s: float = 60.0) -> None:
    """Until `done()`; fails (not hangs) when the command ends first or it takes far too long."""
    deadline = time.monotonic() + timeout_s
    while not done():
        if proc.poll() is not None:
            err = proc.stderr.read().decode(errors="replace") if proc.stderr else ""
            raise AssertionError(f"the command ended ({proc.returncode}) before {what}: {err[-800:]}")
        assert time.monotonic() < deadline, f"no {what} within {timeout_s:g} s"
        time.sleep(0.01)


def _moving(vh: VirtualHead, profile: HeadProfile) -> bool:
    """Some servo holds torque with a goal away from where neutral puts it."""
    for s in profile.servos:
        emu = vh.servos[s.name]
        if emu.get_register("torque_enable") and abs(emu.get_register("goal_position") - _neutral_ticks(s)) > 20:
            return True
    return False


def _neutral_ticks(servo: object) -> int:
    from animaface.controller.bus.tables import model as lookup_model
    from animaface.controller.bus.units import AngleMap

    m = lookup_model(servo.model)  # type: ignore[attr-defined]
    return AngleMap.for_servo(servo, m).to_ticks(servo.neutral_deg)  # type: ignore[arg-type, attr-defined]


def _assert_safe(vh: VirtualHead, profile: HeadProfile) -> None:
    for s in profile.servos:
        emu = vh.servos[s.name]
        assert emu.get_register("torque_enable") == 0, f"{s.name} still holds torque"
        assert abs(emu.get_register("goal_position") - _neutral_ticks(s)) <= 1, f"{s.name} not sent to neutral"


def _stop(proc: subprocess.Popen, sig: signal.Signals) -> None:
    proc.send_signal(sig)
    try:
        code = proc.wait(timeout=60)
    except subprocess.TimeoutExpired:
        proc.kill()
        raise AssertionError(f"the command did not stop within 60 s of {sig.name}") from None
    err = proc.stderr.read().decode(errors="replace") if proc.stderr else ""
    assert code == 128 + sig, f"exit {code} after {sig.name}: {err[-800:]}"
    assert "Traceback" not in err and f"stopped ({sig.name})" in err, err[-800:]


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=lambda s: s.name)
def test_calibrate_verify_stops_safely(bench: tuple[VirtualHead, HeadProfile, Path], sig: signal.Signals) -> None:
    vh, profile, path = bench
    proc = subprocess.Popen([*CLI, "calibrate", "verify", "--head", str(path), "--port", vh.port, "--motion-speed", "5"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        _wait("the test motion", lambda: _moving(vh, profile), proc)
        _stop(proc, sig)
    finally:
        proc.kill()
    _assert_safe(vh, profile)


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM], ids=lambda s: s.name)
def test_calibrate_latency_stops_safely(bench: tuple[VirtualHead, HeadProfile, Path], sig: signal.Signals) -> None:
    vh, profile, path = bench
    before = path.read_bytes()
    proc = subprocess.Popen([*CLI, "calibrate", "latency", "--head", str(path), "--port", vh.port, "--steps", "20"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        _wait("a latency step", lambda: _moving(vh, profile), proc)
        _stop(proc, sig)
    finally:
        proc.kill()
    _assert_safe(vh, profile)
    assert path.read_bytes() == before  # the profile is not touched by a run that did not finish


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT], ids=lambda s: s.name)
def test_calibrate_pose_stops_safely(bench: tuple[VirtualHead, HeadProfile, Path], sig: signal.Signals) -> None:
    """The posing screen, in a real terminal: torque on at neutral, a nudge, then the signal."""
    vh, profile, path = bench
    master, slave = pty.openpty()
    proc = subprocess.Popen([*CLI, "calibrate", "pose", "--head", str(path), "--port", vh.port],
                            stdin=slave, stdout=slave, stderr=subprocess.PIPE, close_fds=True)
    os.close(slave)
    try:
        screen = b""

        def shown() -> bool:
            nonlocal screen
            while select.select([master], [], [], 0)[0]:
                try:
                    screen += os.read(master, 65536)
                except OSError:
                    break
            return b"jaw" in screen and any(vh.servos[s.name].get_register("torque_enable") for s in profile.servos)

        _wait("the posing screen with torque on", shown, proc)
        for _ in range(4):
            os.write(master, b"\x1b[5~")  # PgUp: a coarse nudge of the selected servo
        _wait("a nudged servo", lambda: shown() and _moving(vh, profile), proc)
        _stop(proc, sig)
    finally:
        proc.kill()
        os.close(master)
    _assert_safe(vh, profile)


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT], ids=lambda s: s.name)
def test_calibrate_range_stops_without_touching_the_profile(bench: tuple[VirtualHead, HeadProfile, Path],
                                                            sig: signal.Signals) -> None:
    vh, profile, path = bench
    before = path.read_bytes()
    proc = subprocess.Popen([*CLI, "calibrate", "range", "--head", str(path), "--port", vh.port, "--yes",
                             "--seconds", "60"], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        assert proc.stdout is not None
        _wait("the recording", lambda: bool(select.select([proc.stdout], [], [], 0)[0]), proc)
        time.sleep(0.3)
        _stop(proc, sig)
    finally:
        proc.kill()
    _assert_safe(vh, profile)
    assert path.read_bytes() == before
    assert sorted(p.name for p in path.parent.iterdir()) == ["head.yaml"]  # no temporary, no backup


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM], ids=lambda s: s.name)
def test_bench_bus_stops_with_its_emulator_and_its_folder(tmp_path: Path, sig: signal.Signals) -> None:
    env = {**os.environ, "TMPDIR": str(tmp_path)}
    proc = subprocess.Popen([*CLI, "bench", "bus", "--servos", "4", "--seconds", "120",
                             "--timeout-ms", "300"], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        def emulator() -> list[int]:  # the bench's emulator process, found by its link in tmp_path
            pids = []
            for d in Path("/proc").iterdir():
                try:
                    if d.name.isdigit() and str(tmp_path).encode() in (d / "cmdline").read_bytes():
                        pids.append(int(d.name))
                except OSError:
                    continue
            return pids

        _wait("the emulator", lambda: bool(emulator()) and any(tmp_path.iterdir()), proc)
        time.sleep(1.0)  # the loop is running
        _stop(proc, sig)
        deadline = time.monotonic() + 30
        while emulator() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert emulator() == [], "the emulator process was left running"
        assert list(tmp_path.iterdir()) == [], "the bench's temporary folder was left behind"
    finally:
        proc.kill()


@pytest.mark.parametrize("failure", ["RuntimeError('the renderer lost its context')",
                                     "RenderError('face.mp4: ffmpeg could not finish the video')"])
def test_a_clean_up_that_fails_while_stopping_still_ends_as_the_stop(failure: str) -> None:
    # A `finally` that raises while a stop unwinds (an encoder's pipe, a GL context) replaces the
    # stop in Python; the entry point still ends as the signal says and names what failed.
    code = ("import signal, animaface.sim.cli as cli\n"
            "from animaface.sim.render import RenderError\n"
            "def command():\n"
            "    try:\n"
            "        signal.raise_signal(signal.SIGTERM)\n"
            "    finally:\n"
            f"        raise {failure}\n"
            "cli.build_app = lambda *args: command\n"
            "cli.main()\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 128 + signal.SIGTERM, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("stopped (SIGTERM); while stopping: "), proc.stderr
