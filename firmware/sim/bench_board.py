"""The control loop through the simulated bridge board, as `animaface bench bus` runs it against
the emulator: DynamixelBus on the real dynamixel_sdk, one SYNC WRITE and one SYNC READ a cycle.

`animaface bench bus` starts its own emulator and cannot be pointed at a port, so this script does
the same measurement against `simboard` (firmware/Makefile `sim`):

    python firmware/sim/bench_board.py --build firmware/build --servos 8,16 --seconds 60

8 servos run on the ATmega2560 build, 16 on the ATmega328P build (its PCA9685 channels). Prints a
JSON line per run.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

from animaface.controller import profile as profile_mod
from animaface.controller.profile import HeadProfile, parse_profile
from animaface.controller.bus.dynamixel import DynamixelBus
from animaface.controller.errors import BusError
from animaface.controller.loop import ControlLoop



def bridge_head(port: str, n: int, rate_hz: float) -> HeadProfile:
    """n bridge channels, IDs 1..n, as bench_head makes them for the emulator."""
    if "PWM-BRIDGE" not in profile_mod.MODELS_BY_BUS["dynamixel"]:  # until calibration/profile.py lists it
        profile_mod.MODELS_BY_BUS["dynamixel"] = profile_mod.MODELS_BY_BUS["dynamixel"] + ("PWM-BRIDGE",)
    return parse_profile({
        "name": f"bench_bridge_{n}", "bus": {"kind": "dynamixel", "port": port, "baud": 1_000_000, "protocol": "2.0"},
        "control_rate_hz": rate_hz,
        "servos": [{"name": f"s{i}", "id": i, "model": "PWM-BRIDGE", "neutral_deg": 0, "min_deg": -40, "max_deg": 40,
                    "max_speed_dps": 300, "max_accel_dps2": 10000,
                    "latency": {"dead_time_s": 0.02, "time_constant_s": 0.03}} for i in range(1, n + 1)],
    }, "bench")


def run(build: Path, n: int, rate_hz: float, seconds: float, latency_ms: float = 1.0) -> dict[str, Any]:
    mcu, elf = ("atmega2560", "bridge_mega.elf") if n <= 12 else ("atmega328p", "bridge_uno.elf")
    with tempfile.TemporaryDirectory() as tmp:
        link = Path(tmp) / "tty"
        log = open(Path(tmp) / "board.out", "w")  # a file, not a pipe: a full pipe would stall the board
        board = subprocess.Popen([str(build / "simboard"), "--mcu", mcu, "--elf", str(build / elf), "--link", str(link)],
                                 stdout=log, stderr=subprocess.STDOUT, text=True)
        try:
            deadline = time.monotonic() + 30
            while not link.exists():
                if board.poll() is not None or time.monotonic() > deadline:
                    raise SystemExit(f"simboard did not start: {(Path(tmp) / 'board.out').read_text()}")
                time.sleep(0.05)
            profile = bridge_head(str(link), n, rate_hz)
            for attempt in range(3):  # the simulator shares the machine: give start-up three chances
                bus = DynamixelBus(profile, latency_timer_ms=latency_ms, retries=2)
                try:
                    bus.connect()
                    bus.set_torque(True)
                    break
                except BusError:
                    bus.close()
                    if attempt == 2:
                        raise
            names = profile.servo_names

            def source(t: float) -> dict[str, float]:
                return {name: 20.0 * math.sin(2 * math.pi * t + k) for k, name in enumerate(names)}

            stats = ControlLoop(bus, source, rate_hz=rate_hz).run(duration_s=seconds)
            bound = bus.wire_time_bound_s()
            faults = dict(bus.stats)
            bus.close()
        finally:
            board.terminate()
            board.wait(timeout=20)
            log.close()
    out: dict[str, Any] = {"board": mcu, "servos": n, "baud": 1_000_000, "seconds": seconds}
    out.update(stats.summary())
    out["wire_time_bound_ms"] = bound * 1e3
    out["driver_stats"] = faults
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--build", type=Path, default=Path(__file__).resolve().parents[1] / "build")
    ap.add_argument("--servos", default="8,16")
    ap.add_argument("--rate", type=float, default=100.0)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--latency-ms", type=float, default=1.0,
                    help="DynamixelBus latency_timer_ms: it waits 2 × this + 1 ms beyond wire time (bench bus: 1)")
    a = ap.parse_args()
    if not (a.build / "simboard").exists():
        raise SystemExit(f"{a.build}/simboard not found; run `make -C firmware all sim` first")
    for n in a.servos.split(","):
        print(json.dumps(run(a.build, int(n), a.rate, a.seconds, a.latency_ms)), flush=True)  # one line per run


if __name__ == "__main__":
    main()
