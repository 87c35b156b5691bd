"""`animaface bench bus`: the control loop against the emulator, as fast as the wire allows.

The emulator runs as its own process (as a real bus would be another device), so the numbers
measure the driver and the loop, not a thread fighting for the GIL.
"""

from __future__ import annotations

import math
import os
import select
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

from animaface.controller.profile import HeadProfile, parse_profile
from animaface.controller.errors import BusError
from animaface.controller.loop import ControlLoop
from animaface.controller.stopping import driving

MODELS = {"dynamixel": "XL330-M288", "feetech": "STS3215"}


def bench_head(protocol: str, n_servos: int, port: str, baud: int, rate_hz: float,
               model: str | None = None, timeout_ms: float = 10.0) -> HeadProfile:
    """A head of n identical servos, IDs 1..n, for the benchmark."""
    return parse_profile({
        "name": f"bench_{protocol}_{n_servos}",
        "bus": {"kind": protocol, "port": port, "baud": baud, "protocol": "2.0" if protocol == "dynamixel" else "sts",
                "timeout_ms": timeout_ms},
        "control_rate_hz": rate_hz,
        "servos": [{"name": f"s{i}", "id": i, "model": model or MODELS[protocol], "neutral_deg": 0, "min_deg": -40,
                    "max_deg": 40, "max_speed_dps": 300, "max_accel_dps2": 10000,
                    "latency": {"dead_time_s": 0.01, "time_constant_s": 0.03}} for i in range(1, n_servos + 1)],
    }, "bench")


def _raise_priority() -> None:
    """Real servos do not share the host's CPU: give the emulator a head start when allowed."""
    try:
        os.nice(-10)
    except OSError:
        pass


def _start_emulator(protocol: str, n: int, baud: int, link: Path, model: str | None = None) -> subprocess.Popen[bytes]:
    """The emulator, serving: `emulate` prints its port only once its serving thread runs, so the
    run does not start talking to a pty nobody reads yet (on a busy machine that took seconds)."""
    proc = subprocess.Popen([sys.executable, "-m", "animaface.sim", "emulate", protocol, "--ids", f"1-{n}",
                             "--servo-model", model or MODELS[protocol], "--baud", str(baud), "--link", str(link)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, preexec_fn=_raise_priority)
    assert proc.stdout is not None
    ready, _, _ = select.select([proc.stdout], [], [], 60.0)
    if not ready or not proc.stdout.readline().strip() or not link.exists():
        proc.kill()
        raise BusError(f"the emulator did not start: {proc.stderr.read().decode() if proc.stderr else ''}")
    return proc


def bench_bus(protocol: str, n_servos: int, baud: int = 1_000_000, rate_hz: float = 100.0,
              seconds: float = 60.0, *, port: str | None = None, model: str | None = None,
              latency_timer_ms: float = 1.0, timeout_ms: float = 10.0) -> dict[str, Any]:
    """Run the loop (sync write + sync read every cycle) for `seconds`; timing and the wire bound.
    Without `port` the servos are an emulator of `model` started for the run (its own process).
    `timeout_ms`: the longest wait for an answer (a slow board, or a busy machine's emulator)."""
    from animaface.controller.bus import open_bus

    with tempfile.TemporaryDirectory() as tmp:  # removed, and the emulator stopped, however the run ends
        link = Path(tmp) / "tty"
        emu = _start_emulator(protocol, n_servos, baud, link, model) if port is None else None
        try:
            profile = bench_head(protocol, n_servos, port or str(link), baud, rate_hz, model, timeout_ms)
            with driving(open_bus(profile, latency_timer_ms=latency_timer_ms), connect=False) as bus:
                bus.set_torque(True)
                names = profile.servo_names

                def source(t: float) -> dict[str, float]:
                    return {n: 20.0 * math.sin(2 * math.pi * 1.0 * t + k) for k, n in enumerate(names)}

                stats = ControlLoop(bus, source, rate_hz=rate_hz).run(duration_s=seconds)
                bound = bus.wire_time_bound_s()
                faults = dict(bus.stats)
        finally:
            if emu is not None:
                emu.terminate()
                try:
                    emu.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    emu.kill()
    out: dict[str, Any] = {"protocol": protocol, "servos": n_servos, "baud": baud, "seconds": seconds}
    out.update(stats.summary())
    out["wire_time_bound_ms"] = bound * 1e3
    out["p99_over_bound"] = out["cycle_ms_p99"] / out["wire_time_bound_ms"]
    out["driver_stats"] = faults
    return out
