"""The interactive screens in a real pseudo-terminal (stdlib pty): set-up prompt, range table, posing keys."""

from __future__ import annotations

import fcntl
import os
import pty
import re
import select
import struct
import subprocess
import sys
import termios
import textwrap
import time
from pathlib import Path

import pytest

from animaface.calibration.keys import KeyReader, decode
from animaface.calibration.store import read_profile
from animaface.controller.stopping import Stopped

ANSI = re.compile(rb"\x1b\[[0-9;?]*[ -/]*[@-~]|\x1b[()][0-9A-Za-z]|\x1b[=>]")
UP, DOWN, RIGHT, LEFT, PGUP, ENTER = b"\x1b[A", b"\x1b[B", b"\x1b[C", b"\x1b[D", b"\x1b[5~", b"\r"


def test_decode_keys() -> None:
    assert decode(b"\x1b[A\x1b[B\x1b[C\x1b[D") == ["up", "down", "right", "left"]
    assert decode(b"\x1b[5~\x1b[6~\r\tq\x1b") == ["pgup", "pgdn", "enter", "tab", "q", "esc"]
    assert decode("é+".encode()) == ["é", "+"]
    with pytest.raises(Stopped):
        decode(b"\x03")


def test_key_reader_on_a_pty_restores_the_terminal() -> None:
    master, slave = pty.openpty()
    try:
        stream = os.fdopen(slave, "r", closefd=False)
        before = termios.tcgetattr(slave)
        with KeyReader(stream) as keys:
            assert keys.tty
            assert not termios.tcgetattr(slave)[3] & termios.ICANON  # cbreak: a key at a time
            os.write(master, b"\x1b[Ax")
            assert keys.read(5.0) == "up"
            assert keys.read(5.0) == "x"
            assert keys.read(0.01) is None
        assert termios.tcgetattr(slave) == before
    finally:
        os.close(master)
        os.close(slave)


def test_key_reader_without_a_tty_reads_key_names_by_line() -> None:
    r, w = os.pipe()
    os.write(w, b"up right\n\nq\n")
    os.close(w)
    with os.fdopen(r) as stream, KeyReader(stream) as keys:
        assert not keys.tty
        assert [keys.read(1.0) for _ in range(5)] == ["up", "right", "enter", "q", "eof"]


class Terminal:
    """A child process on a pseudo-terminal, read and typed at like a person would."""

    def __init__(self, args: list[str], cols: int = 160, rows: int = 50) -> None:
        self.master, slave = pty.openpty()
        fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", rows, cols, 0, 0))
        env = {**os.environ, "TERM": "xterm-256color", "COLUMNS": str(cols), "LINES": str(rows)}
        env.pop("NO_COLOR", None)
        self.proc = subprocess.Popen(args, stdin=slave, stdout=slave, stderr=slave, env=env, start_new_session=True)
        os.close(slave)
        self.raw = b""
        self.seen = 0  # text before this offset has been matched already

    def _pump(self, timeout: float) -> None:
        ready, _, _ = select.select([self.master], [], [], timeout)
        if ready:
            try:
                self.raw += os.read(self.master, 65536)
            except OSError:  # the child closed the terminal
                time.sleep(timeout)

    @property
    def text(self) -> str:
        return ANSI.sub(b"", self.raw).decode("utf-8", "replace")

    def expect(self, pattern: str, timeout: float = 60.0) -> str:
        end = time.monotonic() + timeout
        rx = re.compile(pattern)
        while time.monotonic() < end:
            m = rx.search(self.text, self.seen)
            if m:
                self.seen = m.end()
                return m.group(0)
            if self.proc.poll() is not None:
                self._pump(0.2)
                m = rx.search(self.text, self.seen)
                if m:
                    self.seen = m.end()
                    return m.group(0)
                break
            self._pump(0.1)
        raise AssertionError(f"{pattern!r} did not appear; the terminal shows:\n{self.text[-3000:]}")

    def idle(self, seconds: float) -> None:
        """Wait, still reading: a terminal nobody reads blocks the program that writes to it."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self._pump(min(0.05, max(0.0, end - time.monotonic())))

    def send(self, *keys: bytes, pause: float = 0.15) -> None:
        for k in keys:
            os.write(self.master, k)
            self.idle(pause)

    def wait(self, timeout: float = 60.0) -> int:
        end = time.monotonic() + timeout
        while self.proc.poll() is None and time.monotonic() < end:
            self._pump(0.1)
        if self.proc.poll() is None:
            self.proc.kill()
        self._pump(0.1)
        return self.proc.wait(5)

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)
        os.close(self.master)


CHILD = textwrap.dedent("""
    import sys, threading, time
    from animaface.sim.workbench import VirtualHead
    from animaface.controller.bus.tables import FACTORY_BAUD
    from animaface.calibration.cli import calibrate_group
    from animaface.controller.profile import load_profile

    head = sys.argv[1]
    template = load_profile("dynamixel_xl330")
    vh = VirtualHead(template, link_rate_hz=300.0).start()

    def step(*args):
        try:
            calibrate_group()(list(args), standalone_mode=False)
        except SystemExit:
            pass
        print("STEP DONE", flush=True)

    vh.plug_only("jaw")  # out of the box: ID 1, 57600 baud
    step("setup", "--head", head, "--port", vh.port, "--template", "dynamixel_xl330", "--servo", "jaw",
         "--ids", "0-3")
    for s in template.servos[1:]:  # the others were set up already
        e = vh.servos[s.name]
        e.set_register("id", s.id)
        e.set_register("baud_rate", 3)
    vh.plug_all()
    hands = vh.sweep_in_background(duration_s=0.8)  # the hands, once the screen reads the servos
    threading.Thread(target=lambda: (hands.join(), open(head + ".hands-done", "w").close()), daemon=True).start()
    step("range", "--head", head)
    step("pose", "--head", head)
    vh.stop()
""")


def test_setup_range_and_pose_screens_in_a_terminal(tmp_path: Path) -> None:
    script = tmp_path / "child.py"
    script.write_text(CHILD)
    head = tmp_path / "head.yaml"
    term = Terminal([sys.executable, str(script), str(head)])
    try:
        term.expect(r"Connect only the jaw servo.*press Enter")
        term.send(ENTER)
        term.expect(r"✓ jaw: XL330-M288 found at ID 1, 57600 baud")
        term.expect("STEP DONE")
        term.expect(r"range of motion")
        term.expect(r"cheek_right")  # the live table, all seven servos
        hands_done = Path(str(head) + ".hands-done")  # the hands sweep every joint and put it back at rest
        deadline = time.monotonic() + 60.0
        while not hands_done.exists():
            assert time.monotonic() < deadline, "the hands never finished their sweep: " + term.text[-1500:]
            term.idle(0.1)
        term.idle(0.3)  # the screen shows the joints back at rest
        term.send(ENTER)
        term.expect(r"wrote .*head\.yaml")
        term.expect("STEP DONE")
        term.expect(r"pose: neutral")
        term.send(ENTER)  # save neutral as it is
        term.expect(r"saved neutral")
        term.send(PGUP, PGUP, PGUP, PGUP, RIGHT, RIGHT)  # jaw (selected) +21°
        term.send(DOWN, DOWN, PGUP, LEFT)  # lip_lower +4.5°
        term.expect(r"pose: jawOpen")
        term.send(ENTER)
        term.expect(r"saved jawOpen")
        term.send(b"q")
        term.expect(r"poses still to record")
        term.expect("STEP DONE")
        assert term.wait() == 0, term.text[-2000:]
    finally:
        term.close()
    profile = read_profile(head)
    assert profile.servo("jaw").id == 1 and profile.servo("jaw").eeprom_homing_offset is not None
    assert profile.servo("jaw").min_deg == pytest.approx(-2.0, abs=0.3)
    assert profile.servo("jaw").max_deg == pytest.approx(29.0, abs=0.3)
    assert profile.poses["jawOpen"]["jaw"] == pytest.approx(21.0)
    assert profile.poses["jawOpen"]["lip_lower"] == pytest.approx(4.5)
    assert profile.poses["neutral"]["jaw"] == pytest.approx(0.0)


def test_without_a_terminal_every_step_wants_its_flags(tmp_path: Path) -> None:
    """No tty (a script, a pipe): nothing waits for a key; a step without its flags says which it needs."""
    from typer.testing import CliRunner

    from animaface.calibration.cli import calibrate_group
    from animaface.controller.profile import shipped_profiles

    head = tmp_path / "h.yaml"
    head.write_bytes(shipped_profiles()["dynamixel_xl330"].read_bytes())
    runner = CliRunner()
    for args, needs in ((["range", "--head", str(head)], "--seconds"),
                        (["setup", "--head", str(head), "--port", "/dev/null"], "--servo"),
                        (["pose", "--head", str(head)], "--set or --capture")):
        out = runner.invoke(calibrate_group(), args, input="")
        assert out.exit_code != 0 and needs in str(out.exception), (args, out.output)
