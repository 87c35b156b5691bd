"""The standalone show image for the PWM bridge (controller/bus/board_show.py), on its own: the bytes
the firmware reads (firmware/core/show.h), the goals `play` would send, and the refusals. The board
playing it is tests/test_firmware_sim.py's."""

from __future__ import annotations

import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf
from dynamixel_sdk.protocol2_packet_handler import Protocol2PacketHandler
from intelhex import IntelHex

from animaface.controller.bake import Plan
from animaface.controller.bus.board_show import BOARDS, HEADER, show_image, write_show_hex
from animaface.controller.bus.tables import PWM_BRIDGE
from animaface.controller.bus.units import AngleMap
from animaface.controller.errors import AnimafaceError
from animaface.controller.profile import HeadProfile, load_profile


def _plan(head: HeadProfile, seconds: float, t0_s: float = -0.06, past_ends: float = 0.0) -> Plan:
    """Each servo ramps across its range (and `past_ends` of it beyond each end) over the show."""
    rows = round(seconds / head.control_period_s)
    k = np.arange(rows)[:, None] / (rows - 1)
    lo = np.array([s.min_deg for s in head.servos])[None, :]
    hi = np.array([s.max_deg for s in head.servos])[None, :]
    commands = (lo + (hi - lo) * (k * (1 + 2 * past_ends) - past_ends)).astype(np.float32)
    return Plan(head=head, t0_s=t0_s, commands=commands, intended=commands.copy(), sound=np.zeros(0, np.int16),
                sound_rate=16_000, cues=())


def test_the_image_holds_the_goals_play_would_send_with_its_header_and_crc(tmp_path: Path) -> None:
    head = load_profile("pwm_mega")
    plan = _plan(head, 2.0, past_ends=0.1)  # the ends clamped, as `play` clamps them
    image = show_image(plan, BOARDS["mega"], loop=True)
    magic, columns, flags, zero, period_us, rows, sound_at_us = HEADER.unpack_from(image.data)
    assert (magic, columns, flags, zero) == (b"AFS1", len(head.servos), 1, 0)
    assert (period_us, rows, sound_at_us) == (20_000, 100, 60_000)
    ids = image.data[HEADER.size:HEADER.size + columns]
    assert list(ids) == [s.id for s in head.servos]
    body_end = HEADER.size + columns + 2 * rows * columns
    goals = np.frombuffer(image.data[HEADER.size + columns:body_end], dtype="<u2").reshape(rows, columns)
    for k, servo in enumerate(head.servos):
        angles = AngleMap.for_servo(servo, PWM_BRIDGE)
        lo, hi = angles.tick_range(servo.min_deg, servo.max_deg)
        want = [min(max(angles.to_ticks(min(max(float(d), servo.min_deg), servo.max_deg)), lo), hi)
                for d in plan.commands[:, k]]
        assert goals[:, k].tolist() == want
        assert goals[:, k].min() == lo and goals[:, k].max() == hi  # the clamped ends
    crc = struct.unpack_from("<H", image.data, body_end)[0]
    assert crc == Protocol2PacketHandler().updateCRC(0, image.data[:body_end], body_end)
    assert len(image.data) == body_end + 2

    path = write_show_hex(image, tmp_path / "show.hex")
    read = IntelHex(str(path))
    assert read.minaddr() == 0x20000 and read.tobinstr(start=0x20000, size=len(image.data)) == image.data


def test_refused_heads_and_shows_say_what_fits() -> None:
    with pytest.raises(AnimafaceError, match="not PWM-BRIDGE channels"):
        show_image(_plan(load_profile("dynamixel_xl330"), 1.0), BOARDS["mega"])
    head = load_profile("pwm_mega")
    with pytest.raises(AnimafaceError, match=r"holds 13824 bytes of show, 19 s of 7 servos: shorten it, or use a Mega"):
        show_image(_plan(head, 25.0), BOARDS["uno"])
    assert show_image(_plan(head, 19.0), BOARDS["uno"]).seconds == pytest.approx(19.0)


def _animaface(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "animaface.sim", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=300)


def test_bake_writes_a_board_show_and_its_sound_or_says_what_is_wrong(tmp_path: Path) -> None:
    from animaface.controller.bake import save_plan

    head = load_profile("pwm_mega")
    plan = _plan(head, 2.0)
    tone = (8000 * np.sin(np.arange(16_000) * 2 * np.pi * 440 / 16_000)).astype(np.int16)
    save_plan(Plan(head=head, t0_s=plan.t0_s, commands=plan.commands, intended=plan.intended, sound=tone,
                   sound_rate=16_000, cues=()), tmp_path / "show.plan")
    done = _animaface("bake", "show.plan", "--out", "show.hex", "--board", "uno", "--loop", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert "a standalone show for the uno board" in done.stderr and "looping" in done.stderr
    assert "make -C firmware flash-show-uno" in done.stderr and "D2" in done.stderr
    read = IntelHex(str(tmp_path / "show.hex"))
    data = read.tobinstr(start=BOARDS["uno"].show_address, size=HEADER.size)
    assert HEADER.unpack(data)[:2] == (b"AFS1", 7) and HEADER.unpack(data)[2] == 1
    sound, rate = sf.read(tmp_path / "show.wav", dtype="int16")
    assert rate == 16_000 and np.array_equal(sound, tone)

    for args, says in ((["--out", "x.plan", "--board", "mega"], "give a name ending in .hex"),
                       (["--out", "x.hex"], "a plan file's name ends in .plan"),
                       (["--out", "x.plan", "--loop"], "--loop is for a board's standalone show"),
                       (["--out", "show.plan", "--board", "mega"], "give a name ending in .hex")):
        bad = _animaface("bake", "show.plan", *args, cwd=tmp_path)
        assert bad.returncode == 2 and says in bad.stderr and "Traceback" not in bad.stderr, (args, bad.stderr)
    long = _plan(head, 30.0)
    save_plan(long, tmp_path / "long.plan")
    bad = _animaface("bake", "long.plan", "--out", "long.hex", "--board", "uno", cwd=tmp_path)
    assert bad.returncode == 2 and "shorten it, or use a Mega" in bad.stderr, bad.stderr
    assert not (tmp_path / "long.hex").exists()
