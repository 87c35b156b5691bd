"""The real dynamixel_sdk, through the emulator, moves the MuJoCo face (and reads it back)."""

from __future__ import annotations

import time

import pytest

from animaface.controller.profile import load_profile
from animaface.controller.bus.dynamixel import DynamixelBus
from animaface.controller.bus.tables import model as lookup_model
from animaface.sim.emulator import EmulatedServo, Emulator
from animaface.sim.facelink import FaceLink


def test_sdk_through_emulator_moves_the_face() -> None:
    profile = load_profile("dynamixel_xl330")
    face = FaceLink(profile)
    servos = [EmulatedServo(lookup_model(s.model), s.id, baud=1_000_000) for s in profile.servos]
    with Emulator("dynamixel", servos) as emu:
        emu.link(face, rate_hz=200.0)
        bus = DynamixelBus(profile, port=emu.port, retries=2, latency_timer_ms=5.0)
        bus.connect()
        bus.set_torque(True)
        bus.sync_write_goal({"jaw": 20.0, "corner_left": 10.0})
        time.sleep(0.6)
        state = bus.sync_read_state()
        with face.lock:
            jaw = face.bus.face.joint_deg("jaw")
            corner = face.bus.face.joint_deg("corner_left_up")
            aperture = face.bus.face.lip_aperture_mm()
        bus.safe_shutdown()
        bus.close()
    assert jaw == pytest.approx(20.0, abs=0.5)
    assert corner == pytest.approx(10.0, abs=0.5)
    assert aperture > 15.0
    assert state["jaw"].position_deg == pytest.approx(jaw, abs=0.5)  # the SDK reads the face's joint
