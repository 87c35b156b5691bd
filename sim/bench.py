"""How fast the sim runs here: physics through SimBus, and offscreen rendering.

Numbers for `animaface bench sim` (the CLI lives in the controller): they tell a user whether
a simulated run or a video render will go faster than real time on this machine. Each
measurement runs for about `seconds` of wall time.
"""

from __future__ import annotations

import math
import os
import time
from typing import Any

from animaface.controller.profile import HeadProfile, Servo, load_profile
from animaface.sim.face import FaceModel
from animaface.sim.render import FaceRenderer
from animaface.sim.simbus import SimBus


def _toward_limit(servo: Servo, fraction: float) -> float:
    """Neutral moved `fraction` of the way to max_deg (positive) or min_deg (negative)."""
    limit = servo.max_deg if fraction > 0 else servo.min_deg
    return servo.neutral_deg + abs(fraction) * (limit - servo.neutral_deg)


def bench_physics(seconds: float = 2.0, profile: HeadProfile | None = None) -> dict[str, Any]:
    """Physics steps per second with every servo driven, stepping through SimBus.advance.

    Goals change every control period, as a controller sends them, so the servo dynamics do
    real work on every step.
    """
    profile = profile or load_profile("sim")
    period = profile.control_period_s
    with SimBus(profile) as bus:
        timestep = bus.face.timestep_s
        sim_start = bus.time_s
        start = time.perf_counter()
        while time.perf_counter() - start < seconds:
            swing = 0.4 * math.sin(2.0 * math.pi * 3.0 * (bus.time_s - sim_start))  # 3 Hz, 40 % of range
            bus.sync_write_goal({s.name: _toward_limit(s, swing) for s in profile.servos})
            bus.advance(period)
        wall = time.perf_counter() - start
        sim_s = bus.time_s - sim_start
    steps = round(sim_s / timestep)
    return {
        "servos": len(profile.servos),
        "timestep_ms": timestep * 1e3,
        "control_rate_hz": profile.control_rate_hz,
        "sim_s": sim_s,
        "wall_s": wall,
        "steps_per_s": steps / wall,
        "realtime_factor": sim_s / wall,
    }


def bench_render(width: int = 320, height: int = 240, seconds: float = 2.0, *, shadows: bool = True) -> dict[str, Any]:
    """Frames per second of offscreen rendering from the front camera at width x height."""
    face = FaceModel(load_profile("sim"))
    with FaceRenderer(face, width, height, shadows=shadows) as cam:
        cam.render()  # the first frame pays for shader and buffer set-up
        frames = 0
        start = time.perf_counter()
        while frames < 3 or time.perf_counter() - start < seconds:
            face.set_pose_deg({"jaw": 12.0 + 10.0 * math.sin(frames / 3.0)})
            cam.render()
            frames += 1
        wall = time.perf_counter() - start
    return {
        "width": width,
        "height": height,
        "shadows": shadows,
        "frames": frames,
        "wall_s": wall,
        "fps": frames / wall,
        "gl_backend": os.environ.get("MUJOCO_GL", ""),
    }


def run_bench(seconds: float = 2.0) -> dict[str, Any]:
    """Everything `animaface bench sim` reports: physics, rendering at two sizes, retargeting."""
    from animaface.controller.bench import retarget_cost  # the controller's side of the loop

    return {
        "physics": bench_physics(seconds),
        "render_320x240": bench_render(320, 240, seconds),
        "render_640x480": bench_render(640, 480, seconds),
        "retarget": retarget_cost(seconds),
    }
