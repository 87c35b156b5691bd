"""`animaface bench bus` through the simulated bridge board, and what the board itself took.

    python firmware/sim/bench_board.py --servos 8,16 --seconds 60 [--latency-timer-ms 2]

(`make -C firmware all sim` first.) For each count the board is started in simavr with its scope log
— the Mega build (12 channels) up to 12 servos, the ATmega328P build (16 PCA9685 channels + 2) above
— and `animaface bench bus --port … --servo-model PWM-BRIDGE` runs its control loop (DynamixelBus on
dynamixel_sdk, a SYNC WRITE and a SYNC READ a cycle) against it, as against any board on a port.

    python firmware/sim/bench_board.py --timed-frames 300

(`--timed-frames N`: pulse timing with and without timed frames, side by side on one Mega board: N
goals sent at jittered host times, as timed frames to channel 0 and as plain goals to channel 1 —
`timed_jitter.py` — and, from the log in simulated time, each channel's pulse change against the
play time meant for it.)

Two sets of figures come out, one JSON line per count:

* `bench`: the command's own (wall clock: the host, the pty and the simulator together);
* `board_side`: from the log, in simulated AVR time, so exact whatever the machine's load — for
  every cycle the board answered whole, the time from the first byte of its goals to the last byte
  of its answers (`cycle_ms`), the same less the wire time of every byte in it (`beyond_wire_ms`:
  what the board adds), and the control rate that allows at the p99; and simulated over wall time
  (`sim_over_wall`: the run's average, idle time included — simavr catches up while the AVR sleeps,
  but may run a busy AVR slower than 16 MHz, and then the host sees answers later than a real board
  would send them).
"""

from __future__ import annotations

import argparse
import json
import os
import select
import subprocess
import sys
import tempfile
import time
import tty
from pathlib import Path
from typing import Any

import numpy as np
from dynamixel_sdk.protocol2_packet_handler import Protocol2PacketHandler

sys.path.insert(0, str(Path(__file__).resolve().parent))
from simboard import (CPU_HZ, CYC_US, INST_SYNC_WRITE, INST_WRITE, TORQUE_ENABLE, SimBoard,  # noqa: E402
                      animaface_command, packets)

INST_SYNC_READ = 0x82
BYTE_US = 10.0  # 1 Mbps, 10 bits a byte


def board_figures(lines: list[list[str]], n: int, wall_s: float) -> dict[str, Any]:
    """The board's side of the loop, from its log (see the module doc)."""
    got = packets(lines)
    reads = [p for p in got if p.instruction == INST_SYNC_READ and len(p.params) > 4]
    writes = [p for p in got if p.instruction == INST_SYNC_WRITE]
    starts = np.array([w.start for w in writes], dtype=np.int64)
    tx = np.array([int(f[1]) for f in lines if f[0] == "T"], dtype=np.int64)
    cycle_us, beyond_us = [], []
    whole = 0
    for p in reads:
        ids = len(p.params) - 4  # all n, or those the driver still asks (a probe asks the missing ones)
        answers = ids * (11 + (p.params[2] | p.params[3] << 8))  # status packets (positions need no stuffing)
        i = int(np.searchsorted(tx, p.cycle, side="right"))
        k = int(np.searchsorted(starts, p.cycle, side="right")) - 1
        if i + answers > tx.size or k < 0 or p.start - writes[k].cycle > 1_000 * CYC_US:
            continue  # not answered whole, or not right after its goals
        end = int(tx[i + answers - 1])
        if end - p.cycle > 50_000 * CYC_US or ids != n:  # those bytes answered a later request, or a part
            continue
        whole += 1
        cycle_us.append((end - writes[k].start) / CYC_US)
        beyond_us.append(cycle_us[-1] - (writes[k].size + p.size + answers) * BYTE_US)
    sim_s = max(int(f[1]) for f in lines) / CPU_HZ
    out: dict[str, Any] = {"sync_reads": len(reads), "of_all_servos": sum(len(p.params) - 4 == n for p in reads),
                           "cycles_measured": whole, "simulated_s": round(sim_s, 2),
                           "sim_over_wall": round(sim_s / wall_s, 3)}
    if cycle_us:
        def pct(v: list[float]) -> dict[str, float]:
            return {q: round(float(np.percentile(v, x)) / 1e3, 3) for q, x in (("p50", 50), ("p99", 99), ("max", 100))}
        out["cycle_ms"] = pct(cycle_us)  # first goal byte in to last answer byte out
        out["beyond_wire_ms"] = pct(beyond_us)  # the same less every byte's wire time
        out["rate_hz_it_allows"] = round(1e3 / out["cycle_ms"]["p99"], 1)
    return out


def request(sid: int, instruction: int, params: list[int]) -> bytes:
    """An instruction packet (parameters without FF FF FD: nothing to stuff), CRC by dynamixel_sdk."""
    pkt = [0xFF, 0xFF, 0xFD, 0x00, sid, (len(params) + 3) & 0xFF, (len(params) + 3) >> 8, instruction, *params, 0, 0]
    crc = Protocol2PacketHandler().updateCRC(0, pkt, len(pkt) - 2)
    pkt[-2:] = [crc & 0xFF, crc >> 8]
    return bytes(pkt)


def board_only(build: Path, n: int, cycles: int = 300) -> dict[str, Any]:
    """The board alone: the control loop's two packets (goals for all n, then a SYNC READ of the state
    block) written straight to its pty, each answer waited for however long the machine takes, so no
    host timeout is involved; the timing comes from the log in simulated time (board_figures)."""
    mcu = "atmega2560" if n <= 12 else "atmega328p"
    with tempfile.TemporaryDirectory() as tmp, SimBoard(build, mcu, Path(tmp)) as board:
        fd = os.open(board.link, os.O_RDWR | os.O_NOCTTY)
        try:
            tty.setraw(fd)
            os.write(fd, request(0xFE, INST_WRITE, [TORQUE_ENABLE, 0, 1]))  # broadcast: no answer
            t0 = time.monotonic()
            for k in range(cycles):
                goals = [116, 0, 4, 0]
                for sid in range(1, n + 1):
                    goals += [sid, *(2048 + 40 * ((k + sid) % 5) - 80).to_bytes(4, "little")]
                os.write(fd, request(0xFE, INST_SYNC_WRITE, goals) + request(0xFE, INST_SYNC_READ, [120, 0, 28, 0, *range(1, n + 1)]))
                want, got, deadline = n * (11 + 28), 0, time.monotonic() + 2.0
                while got < want and time.monotonic() < deadline:
                    if select.select([fd], [], [], 0.1)[0]:
                        got += len(os.read(fd, 4096))
                time.sleep(0.002)
            wall = time.monotonic() - t0
        finally:
            os.close(fd)
        board.stop()
        return {"board": mcu, "servos": n, "cycles_sent": cycles, "board_side": board_figures(board.lines(), n, wall)}


def run(build: Path, n: int, rate_hz: float, seconds: float, latency_ms: float) -> dict[str, Any]:
    mcu = "atmega2560" if n <= 12 else "atmega328p"
    if n > 18:
        raise SystemExit(f"--servos {n}: the boards have 12 (ATmega2560) and 18 (ATmega328P) channels")
    with tempfile.TemporaryDirectory() as tmp, SimBoard(build, mcu, Path(tmp)) as board:
        t0 = time.monotonic()
        done = subprocess.run([*animaface_command(), "bench", "bus", "--port", str(board.link),
                               "--servo-model", "PWM-BRIDGE", "--servos", str(n), "--rate", str(rate_hz),
                               "--seconds", str(seconds), "--latency-timer-ms", str(latency_ms)],
                              capture_output=True, text=True, timeout=seconds + 300)
        wall = time.monotonic() - t0
        board.stop()
        if done.returncode != 0:
            raise SystemExit(f"bench bus failed: {done.stderr.strip().splitlines()[-1:] or done.stdout}")
        bench = json.loads(done.stdout[done.stdout.index("["):])[0]
        return {"board": mcu, "servos": n, "latency_timer_ms": latency_ms, "bench": bench,
                "board_side": board_figures(board.lines(), n, wall)}


def timed_frames(build: Path, n: int, jitter_ms: float) -> dict[str, Any]:
    """Pulse change against intended play time, timed frames beside plain goals (module doc)."""
    from animaface.controller.bus.timed_frames import TimedFrames
    from animaface.controller.profile import parse_profile
    from simboard import connected
    import timed_jitter

    with tempfile.TemporaryDirectory() as tmp, SimBoard(build, "atmega2560", Path(tmp)) as board:
        servo = {"model": "PWM-BRIDGE", "direction": 1, "neutral_deg": 0, "min_deg": -40, "max_deg": 40,
                 "max_speed_dps": 2000, "max_accel_dps2": 10000, "latency": {"dead_time_s": 0.03, "time_constant_s": 0.03}}
        profile = parse_profile({"name": "bench_timed", "control_rate_hz": 50,
                                 "bus": {"kind": "dynamixel", "port": str(board.link), "baud": 1_000_000,
                                         "protocol": "2.0", "timeout_ms": 300},
                                 "servos": [{"name": "timed", "id": 1, **servo}, {"name": "plain", "id": 2, **servo}]},
                                "bench")
        bus = connected(profile, retries=3, latency_timer_ms=100.0, cycle_budget_s=0.8)
        try:
            bus.set_torque(True)
            frames = TimedFrames(bus)
            frames.sync()
            t0 = time.monotonic()
            sent = timed_jitter.play_jittered(bus, frames, "timed", "plain", n=n, jitter_ms=jitter_ms)
            wall = time.monotonic() - t0
            origin = timed_jitter.settle(board, frames, sent, 0)
            status = frames.status()
        finally:
            bus.close()
        out: dict[str, Any] = {"board": "atmega2560", "frames": n, "jitter_ms": jitter_ms, "wall_s": round(wall, 1),
                               "board_status": status.__dict__}
        for name, channel, timed in (("timed", 0, True), ("plain", 1, False)):
            got = timed_jitter.changes(board, sent, channel, timed, origin, frames.period_us)
            err = np.array([c.error_us for c in got if c.error_us is not None], dtype=float) / 1e3
            lead = np.array([c.play_us - c.arrived_us for c in got if c.arrived_us >= 0], dtype=float) / 1e3
            dev = np.abs(err - np.median(err))
            out[name] = {"changes": int(err.size), "error_ms": {"p50": round(float(np.median(err)), 3),
                                                               "min": round(float(err.min()), 3),
                                                               "max": round(float(err.max()), 3)},
                         "jitter_ms": {"std": round(float(err.std()), 3), "p99_from_median": round(float(np.percentile(dev, 99)), 3),
                                       "max_from_median": round(float(dev.max()), 3)},
                         "arrival_lead_ms": {"min": round(float(lead.min()), 2), "p50": round(float(np.median(lead)), 2)}}
        return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--build", type=Path, default=Path(__file__).resolve().parents[1] / "build")
    ap.add_argument("--servos", default="8,16")
    ap.add_argument("--rate", type=float, default=100.0)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--latency-timer-ms", type=float, default=1.0,
                    help="bench bus --latency-timer-ms: the driver waits 2 × this + 1 ms beyond wire time")
    ap.add_argument("--board-only", action="store_true",
                    help="no driver: the loop's packets straight to the pty, the board's own cycle time")
    ap.add_argument("--timed-frames", type=int, metavar="N", default=0,
                    help="pulse timing with and without timed frames: N goals of each, side by side")
    ap.add_argument("--jitter-ms", type=float, default=15.0, help="--timed-frames: random extra host delay, 0..this")
    a = ap.parse_args()
    if not (a.build / "simboard").exists():
        raise SystemExit(f"{a.build}/simboard not found; run `make -C firmware all sim` first")
    if a.timed_frames:
        print(json.dumps(timed_frames(a.build, a.timed_frames, a.jitter_ms)), flush=True)
        return
    for n in a.servos.split(","):
        if a.board_only:
            print(json.dumps(board_only(a.build, int(n))), flush=True)
        else:
            print(json.dumps(run(a.build, int(n), a.rate, a.seconds, a.latency_timer_ms)), flush=True)


if __name__ == "__main__":
    main()
