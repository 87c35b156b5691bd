"""Offscreen rendering of the face: the mouth visibly moves, and the MP4 has video and sound."""

from __future__ import annotations

import os
import subprocess
import sys
import wave
from pathlib import Path

import imageio_ffmpeg
import numpy as np
import pytest

from animaface.controller.profile import HeadProfile, load_profile
from animaface.sim.face import FaceModel
from animaface.sim.render import FaceRenderer, RenderError, sim_frames, write_mp4
from animaface.sim.simbus import SimBus

pytestmark = pytest.mark.render

OPEN_POSE = {"jaw": 22.0, "corner_left_up": 20.0, "corner_right_up": 20.0}


@pytest.fixture(scope="module")
def profile() -> HeadProfile:
    return load_profile("sim")


def _tone_wav(path: Path, seconds: float, rate: int = 16000) -> Path:
    t = np.arange(int(seconds * rate)) / rate
    samples = (0.3 * np.sin(2 * np.pi * 440.0 * t) * 32767).astype("<i2")
    with wave.open(str(path), "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(2)
        w.setframerate(rate)
        w.writeframes(samples.tobytes())
    return path


def _probe(path: Path) -> str:
    """ffmpeg's description of a media file (it prints it on stderr)."""
    run = subprocess.run(
        [imageio_ffmpeg.get_ffmpeg_exe(), "-hide_banner", "-i", str(path)],
        capture_output=True,
        text=True,
        timeout=30,
    )
    return run.stderr


def _mouth_box(cam: FaceRenderer) -> tuple[slice, slice]:
    """Rows and columns around the closed mouth and where the open jaw takes the lower lip."""
    face = cam.face
    left = cam.project_px(face.site_pos_m("corner_left"))
    right = cam.project_px(face.site_pos_m("corner_right"))
    mid = cam.project_px(face.site_pos_m("lip_upper_mid"))
    half_w = 0.5 * abs(left[0] - right[0]) + 5
    rows = slice(int(mid[1] - 10), int(mid[1] + 0.25 * cam.height))
    cols = slice(int(mid[0] - half_w), int(mid[0] + half_w))
    return rows, cols


def test_open_mouth_differs_visibly_from_closed(profile: HeadProfile) -> None:
    face = FaceModel(profile)
    with FaceRenderer(face, 320, 240) as cam:
        rows, cols = _mouth_box(cam)
        closed = cam.render().astype(float)
        again = cam.render().astype(float)
        face.set_pose_deg(OPEN_POSE)
        opened = cam.render().astype(float)
    noise = np.abs(closed - again)[rows, cols].mean()
    change = np.abs(opened - closed)[rows, cols].mean()
    assert closed.shape == (240, 320, 3)
    assert noise < 0.5
    assert change > 5.0, f"mouth region changed by only {change:.2f} of 255"
    assert opened.mean() > 40  # lit: not a black frame


def test_mp4_has_video_and_audio(profile: HeadProfile, tmp_path: Path) -> None:
    wav = _tone_wav(tmp_path / "tone.wav", 1.0)
    out = tmp_path / "face.mp4"
    fps = 25
    with SimBus(profile) as bus, FaceRenderer(bus.face, 320, 240) as cam:

        def speak(t0: float, t1: float) -> None:
            while bus.time_s < t1 - 1e-9:
                opening = 0.5 - 0.5 * np.cos(2 * np.pi * 3.0 * bus.time_s)
                bus.sync_write_goal({"jaw": 20.0 * opening, "lip_lower": 6.0 * opening})
                bus.advance(min(0.01, t1 - bus.time_s))

        count = write_mp4(sim_frames(bus, cam, fps, 1.0, speak), fps, out, wav)
        assert bus.time_s == pytest.approx(1.0 - 1.0 / fps)  # frame k shows sim time k / fps
    assert count == 25
    info = _probe(out)
    assert "Video: h264" in info and "yuv420p" in info and "320x240" in info
    assert "Audio: aac" in info


def test_write_mp4_from_a_callback_without_audio(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)

    def frame(k: int) -> np.ndarray | None:
        return None if k == 4 else rng.integers(0, 255, (51, 63, 3), dtype=np.uint8)  # odd size: padded

    out = tmp_path / "sub" / "noise.mp4"
    assert write_mp4(frame, 10, out) == 4
    info = _probe(out)
    assert "Video: h264" in info and "64x52" in info and "Audio:" not in info


def test_write_mp4_errors(tmp_path: Path) -> None:
    with pytest.raises(RenderError, match="audio file not found"):
        write_mp4([np.zeros((8, 8, 3), np.uint8)], 25, tmp_path / "a.mp4", tmp_path / "missing.wav")
    with pytest.raises(RenderError, match="no frames"):
        write_mp4([], 25, tmp_path / "b.mp4")
    with pytest.raises(RenderError, match="uint8"):
        write_mp4([np.zeros((8, 8, 3), np.float32)], 25, tmp_path / "c.mp4")


def test_unknown_camera_and_size_are_render_errors() -> None:
    face = FaceModel()
    with pytest.raises(RenderError, match="no camera 'top'"):
        FaceRenderer(face, camera="top")
    with pytest.raises(RenderError, match="outside"):
        FaceRenderer(face, 5000, 240)
    from animaface.controller.options import VIDEO_MAX, video_size_problem

    gl = face.model.vis.global_
    assert VIDEO_MAX == (gl.offwidth, gl.offheight)  # what the commands check before the work is what renders
    assert video_size_problem(*VIDEO_MAX) is None and video_size_problem(VIDEO_MAX[0] + 1, 240) is not None


def test_missing_gl_backend_gives_the_fix() -> None:
    """With a GL backend that cannot open here, the message names the packages to install."""
    code = (
        "from animaface.sim.face import FaceModel\n"
        "from animaface.sim.render import FaceRenderer, RenderError\n"
        "try:\n    FaceRenderer(FaceModel())\n"
        "except RenderError as err:\n    print('RENDER-ERROR', err)\n"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    env["MUJOCO_GL"] = "glfw"
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=60)
    assert "RENDER-ERROR" in run.stdout, run.stderr
    line = run.stdout.split("RENDER-ERROR", 1)[1].strip()
    assert "libegl1" in line and "libosmesa6" in line and "MUJOCO_GL=osmesa" in line
    assert "\n" not in line
