"""A blendshape track played through the simulated PWM bridge, and the face it moves, to video.

    python firmware/sim/play_through.py --track speech.csv --out through_firmware.mp4 [--audio speech.wav]

(`make -C firmware all sim` first; without --track the demo's babble plays.) In order:

1. the Mega build of the bridge starts in simavr (`simboard`) with its scope log;
2. the track is retargeted and planned for the head (default: the shipped pwm_mega) as `animaface sim`
   plans it, and played at the head's control rate by the project's ControlLoop through DynamixelBus
   on the real dynamixel_sdk — one SYNC WRITE and one SYNC READ a cycle, in real time;
3. from the board's log: the packets it received (CRC-checked by dynamixel_sdk) and the pulses it put
   on each pin;
4. every pulse becomes a horn angle again (the inverse of the channel's pulse calibration, read from
   the board) and, at its falling edge — when a servo has measured it — the goal of that servo in the
   MuJoCo face (animaface.sim's SimBus, whose ServoDynamics stand in for the hobby servo); a channel
   without pulses goes limp;
5. the face is rendered on the audio clock and written as MP4, the audio muxed in.

The face runs after the board, not beside it: rendering would take the CPU from a real-time loop.
The board's clock (AVR cycles) is put on the audio clock by the plan rows the SYNC WRITEs carry
(rows that occur once in the plan): between two such packets by interpolation, so a simulator that
fell behind the wall clock for a while (simavr needs a free core for a busy AVR) does not warp the
face. Each goal's arrival less its row's time, less their median, is the jitter the host, its port
and the simulator put on the goals (`arrival_jitter_ms`). Prints one JSON summary: the jaw's
correlation and lag against what the board received and against the track.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import tempfile
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from simboard import CPU_HZ, CYC_US, SimBoard, connected, goal_ticks, packets, pulses, sync_writes  # noqa: E402

from animaface.controller.bus.tables import model as lookup_model  # noqa: E402
from animaface.controller.bus.units import AngleMap  # noqa: E402
from animaface.controller.errors import AnimafaceError  # noqa: E402
from animaface.controller.loop import ControlLoop, trajectory_source  # noqa: E402
from animaface.controller.measure import rms, xcorr_lag_s  # noqa: E402
from animaface.controller.playback import ServoTrajectory, intended_angles, plan_commands  # noqa: E402
from animaface.controller.profile import HeadProfile, load_profile, parse_profile  # noqa: E402
from animaface.controller.track import Track  # noqa: E402

BRIDGE = lookup_model("PWM-BRIDGE")
MEGA_CHANNELS = 12
PERIOD_S = 0.020  # the Mega build's PWM period
# A goal waits for the next motion step (8 ms into each period: 10 ms on average), goes out at the
# period's end (12 ms later) and is measured by the servo at its pulse's end (1.5 ms): the mean delay
# from goal to servo that the pulses in the log carry themselves (firmware/avr/pwm_m2560.c).
PULSE_DELAY_S = 0.0235
SAMPLE_HZ = 100.0  # of the recorded angles (CSV, figures)


@dataclass(frozen=True)
class Channel:
    """A servo's output on the board: its pin, and the calibration that turns its pulses into ticks."""

    channel: int
    center_us: int
    per_90deg_us: int
    reverse: bool
    homing_offset: int  # the board's own register (the profile's offset the driver applies itself)

    def ticks(self, width_us: float) -> float:
        """The inverse of the firmware's pulse = center + (goal − homing − 2048) · per90 / 1024."""
        sign = -1.0 if self.reverse else 1.0
        return BRIDGE.center_tick + self.homing_offset + sign * (width_us - self.center_us) * 1024 / self.per_90deg_us


@dataclass
class Played:
    """What a run through the board leaves: the plan, the board's log, the loop's and driver's figures."""

    profile: HeadProfile
    plan: ServoTrajectory
    log: list[list[str]]
    channels: dict[str, Channel]
    loop: dict[str, float]
    driver: dict[str, int]


@dataclass
class Timeline:
    """The board's input and output on the audio clock (seconds; 0 = the sound starts)."""

    zero_avr_s: float  # AVR time at audio time 0, by the median offset of the matched rows
    arrival_s: np.ndarray  # (P,) when each SYNC WRITE of goals was whole at the board
    received_deg: np.ndarray  # (P, S) its goals, joint degrees
    jitter_s: np.ndarray  # arrival less its plan row's time (and the median offset), rows matched once
    pulses: dict[str, tuple[np.ndarray, np.ndarray]]  # per servo: falling edges, horn angles (joint degrees)


def on_board(profile: HeadProfile, port: str, timeout_ms: float | None = None) -> HeadProfile:
    """The head on the simulated board's port (and with another reply timeout)."""
    data = profile.model_dump(mode="json", exclude_none=True)
    data["bus"]["port"] = port
    if timeout_ms is not None:
        data["bus"]["timeout_ms"] = timeout_ms
    return parse_profile(data, profile.name)


def check_head(profile: HeadProfile) -> None:
    """One-line errors for a head the simulated Mega cannot play."""
    if profile.bus.kind != "dynamixel":
        raise AnimafaceError(f"head {profile.name!r} has a {profile.bus.kind} bus; the bridge answers as a dynamixel one")
    wrong = [s.name for s in profile.servos if s.model != "PWM-BRIDGE"]
    if wrong:
        raise AnimafaceError(f"head {profile.name!r}: {', '.join(wrong)} not of model PWM-BRIDGE; give a PWM head "
                             "such as pwm_mega")
    off = [s.name for s in profile.servos if not 1 <= s.id <= MEGA_CHANNELS]
    if off:
        raise AnimafaceError(f"head {profile.name!r}: {', '.join(off)} outside IDs 1-{MEGA_CHANNELS}, the simulated "
                             "Mega's channels at their factory IDs")


def play(track: Track, profile: HeadProfile, build: Path, folder: Path, *, compensate: bool = True,
         latency_timer_ms: float | None = None, timeout_ms: float | None = None, cycle_budget_s: float | None = None,
         read_every: int = 1, tail_s: float = 0.3) -> Played:
    """Play the track through a fresh simulated Mega in `folder` (its log, tty and EEPROM stay there)."""
    check_head(profile)
    if not (build / "simboard").exists():
        raise AnimafaceError(f"{build}/simboard not found; run `make -C firmware all sim` first")
    plan = plan_commands(track, profile, compensate=compensate, tail_s=tail_s)
    with SimBoard(build, "atmega2560", folder) as board:
        head = on_board(profile, str(board.link), timeout_ms)
        bus = connected(head, latency_timer_ms=latency_timer_ms, cycle_budget_s=cycle_budget_s, retries=2,
                        shutdown_settle_s=0.3)
        try:
            channels = {s.name: Channel(*(bus.read(s.name, r) for r in ("pwm_channel", "pulse_center_us",
                                                                        "pulse_per_90deg_us")),
                                        bool(bus.read(s.name, "drive_mode") & 1), bus.read(s.name, "homing_offset"))
                        for s in head.servos}
            bus.set_torque(True)
            source = trajectory_source(plan.times, plan.names, plan.angles)
            stats = ControlLoop(bus, source, rate_hz=head.control_rate_hz, read_every=read_every).run()  # then safe_shutdown
            driver = dict(bus.stats)
        finally:
            bus.close()
        board.stop()  # flushes the log
        log = board.lines()
    return Played(profile, plan, log, channels, stats.summary(), driver)


def plan_ticks(profile: HeadProfile, plan: ServoTrajectory) -> np.ndarray:
    """The goal ticks DynamixelBus sends for each plan row."""
    return np.array([[goal_ticks(s, float(d)) for s, d in zip(profile.servos, row)] for row in plan.angles],
                    dtype=np.int64)


def timeline(played: Played) -> Timeline:
    """The board's log on the audio clock (see the module doc)."""
    profile = played.profile
    reg = BRIDGE.table["goal_position"]
    ids = [s.id for s in profile.servos]
    goals = [(c, tuple(v[i] for i in ids)) for c, v in sync_writes(packets(played.log), reg.address, reg.size)
             if all(i in v for i in ids)]
    if not goals:
        raise AnimafaceError("the board received no SYNC WRITE of goals; see its log (--keep)")
    rows = [tuple(r) for r in plan_ticks(profile, played.plan).tolist()]
    in_plan, in_packets = Counter(rows), Counter(key for _, key in goals)
    row_of = {r: k for k, r in enumerate(rows)}
    pairs = np.array([(c / CPU_HZ, float(played.plan.times[row_of[key]])) for c, key in goals
                      if in_plan[key] == 1 and in_packets[key] == 1])
    if len(pairs) < 10:
        raise AnimafaceError(f"only {len(pairs)} of the board's {len(goals)} goal packets match one row of the plan: "
                             "too few to put the board's clock on the audio clock")
    offsets = pairs[:, 0] - pairs[:, 1]
    zero = float(np.median(offsets))
    board_s, audio_s = pairs[:, 0], pairs[:, 1]
    keep = np.concatenate([[True], np.diff(audio_s) > 0])  # rows in order (a late packet's row is dropped)
    board_s, audio_s = board_s[keep], audio_s[keep]

    def on_audio(t: np.ndarray) -> np.ndarray:
        """Board seconds to audio seconds: through the matched rows (so a simulator that fell behind
        the wall clock for a while, and caught up, does not warp the face), one offset beyond them."""
        t = np.asarray(t, dtype=float)
        return np.where(t < board_s[0], audio_s[0] + t - board_s[0],
                        np.where(t > board_s[-1], audio_s[-1] + t - board_s[-1], np.interp(t, board_s, audio_s)))
    maps = {s.name: AngleMap.for_servo(s, BRIDGE) for s in profile.servos}
    received = np.array([[maps[s.name].to_degrees(t) for s, t in zip(profile.servos, key)] for _, key in goals])
    out = {}
    for name, ch in played.channels.items():
        ps = pulses(played.log, ch.channel)
        out[name] = (on_audio(np.array([(r + w * CYC_US) / CPU_HZ for r, w in ps])),
                     np.array([maps[name].to_degrees(ch.ticks(w)) for _, w in ps]))
    return Timeline(zero, on_audio(np.array([c / CPU_HZ for c, _ in goals])), received, offsets - zero, out)


def face_profile(profile: HeadProfile, dead_s: float | None, tau_s: float | None) -> HeadProfile:
    """The head as the face replays it: each servo's dynamics are the hobby servo's own, after its pulse.

    The profile's dead time covers the whole chain, including the firmware's delay from goal to pulse,
    which the recorded pulses now carry themselves: by default that delay (PULSE_DELAY_S, on average)
    comes off it, and the time constant stays."""
    data = profile.model_dump(mode="json", exclude_none=True)
    for s in data["servos"]:
        lat = s["latency"]
        lat["dead_time_s"] = max(0.0, lat["dead_time_s"] - PULSE_DELAY_S) if dead_s is None else dead_s
        if tau_s is not None:
            lat["time_constant_s"] = tau_s
    return parse_profile(data, profile.name)


def replay(tl: Timeline, profile: HeadProfile, start_s: float, frame_times: np.ndarray, sample_times: np.ndarray,
           samples: list[list[float]], renderer_size: tuple[int, int, bool] | None) -> Iterator[np.ndarray]:
    """Drive the face from the pulses, from audio time `start_s`; yield a frame at each of `frame_times`
    (rendered when `renderer_size` = (width, height, shadows) is given) and append each servo's face
    angle to `samples` at `sample_times`."""
    from animaface.sim.render import FaceRenderer
    from animaface.sim.simbus import SimBus

    names = profile.servo_names
    events = sorted((t, k, d) for k, n in enumerate(names) for t, d in zip(*tl.pulses[n]))
    limits = [(s.min_deg, s.max_deg) for s in profile.servos]
    with SimBus(profile) as bus:
        bus.set_torque(False)  # no pulse yet: the horns rest where they are
        cam = FaceRenderer(bus.face, *renderer_size[:2], shadows=renderer_size[2]) if renderer_size else None
        try:
            ts = bus.face.timestep_s
            last = [-np.inf] * len(names)
            driven = [False] * len(names)
            ei = fi = si = step = 0
            while fi < frame_times.size or si < sample_times.size:
                t = start_s + step * ts
                while ei < len(events) and events[ei][0] <= t:
                    _, k, deg = events[ei]
                    if not driven[k]:
                        bus.set_torque(True, (names[k],))
                        driven[k] = True
                    bus.sync_write_goal({names[k]: min(max(deg, limits[k][0]), limits[k][1])})
                    last[k] = events[ei][0]
                    ei += 1
                for k, n in enumerate(names):  # an analog hobby servo without pulses lets go
                    if driven[k] and t - last[k] > 1.5 * PERIOD_S:
                        bus.set_torque(False, (n,))
                        driven[k] = False
                while si < sample_times.size and sample_times[si] <= t + 1e-9:
                    state = bus.sync_read_state()
                    samples.append([state[n].position_deg for n in names])
                    si += 1
                while fi < frame_times.size and frame_times[fi] <= t + 1e-9:
                    yield cam.render() if cam is not None else np.zeros((1, 1, 3), np.uint8)
                    fi += 1
                bus.advance(ts)
                step += 1
        finally:
            if cam is not None:
                cam.close()


def held(times: np.ndarray, values: np.ndarray, at: np.ndarray, before: float) -> np.ndarray:
    """Zero-order hold of `values` (changed at `times`) sampled at `at`; `before` until the first."""
    idx = np.searchsorted(times, at, side="right") - 1
    return np.where(idx >= 0, values[np.clip(idx, 0, None)], before) if times.size else np.full(at.shape, before)


def follow(ref: np.ndarray, measured: np.ndarray) -> dict[str, float]:
    """How late `measured` follows `ref` (both at SAMPLE_HZ), and their correlation at that lag."""
    lag = xcorr_lag_s(ref, measured, SAMPLE_HZ)
    t = np.arange(ref.size) / SAMPLE_HZ
    keep = t + lag <= t[-1]
    shifted = np.interp(t[keep] + lag, t, measured)
    return {"lag_ms": round(lag * 1e3, 1), "corr": round(float(np.corrcoef(ref[keep], shifted)[0, 1]), 4)}


def render_through(played: Played, out: Path | None, *, fps: float = 30.0, width: int = 640, height: int = 480,
                   shadows: bool = True, audio: Path | None = None, track: Track, angles_csv: Path | None = None,
                   servo_dead_s: float | None = None, servo_tau_s: float | None = None) -> dict[str, Any]:
    """The face driven by the recorded pulses, rendered to `out` (None: not rendered); the summary."""
    from animaface.sim.render import write_mp4

    profile = played.profile
    tl = timeline(played)
    duration = float(track.times[-1])
    n_frames = int(np.floor(duration * fps)) + 1
    frame_times = np.arange(n_frames) / fps if out is not None else np.array([])
    sample_times = np.arange(0.0, duration + 1e-9, 1 / SAMPLE_HZ)
    first = min([float(tl.arrival_s[0])] + [float(f[0]) for f, _ in tl.pulses.values() if f.size])
    samples: list[list[float]] = []
    replayed = face_profile(profile, servo_dead_s, servo_tau_s)
    frames = replay(tl, replayed, min(first, 0.0) - 0.05, frame_times, sample_times, samples,
                    (width, height, shadows) if out is not None else None)
    written = write_mp4(frames, fps, out, audio) if out is not None else sum(1 for _ in frames)
    face = np.array(samples)
    names = profile.servo_names
    neutral = [s.neutral_deg for s in profile.servos]
    sent = np.stack([held(tl.arrival_s, tl.received_deg[:, k], sample_times, neutral[k]) for k in range(len(names))], 1)
    pulse = np.stack([held(*tl.pulses[n], sample_times, neutral[k]) for k, n in enumerate(names)], 1)
    intended = intended_angles(track, profile, sample_times)
    if angles_csv is not None:
        with angles_csv.open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["time"] + [f"{n}_{what}" for n in names for what in ("track", "received", "pulse", "face")])
            for i, t in enumerate(sample_times):
                w.writerow([f"{t:.3f}"] + [f"{a[i, k]:.3f}" for k in range(len(names))
                                           for a in (intended, sent, pulse, face)])
    jaw = names.index("jaw") if "jaw" in names else 0
    jitter = np.abs(tl.jitter_s) * 1e3
    return {
        "out": str(out) if out is not None else None, "frames": written, "fps": fps, "duration_s": duration,
        "goal_packets": int(tl.arrival_s.size), "plan_cycles": int(played.plan.times.size),
        "arrival_jitter_ms": {"matched": int(jitter.size), "p50": round(float(np.percentile(jitter, 50)), 2),
                              "p99": round(float(np.percentile(jitter, 99)), 2), "max": round(float(jitter.max()), 2)},
        "pulses": {n: int(tl.pulses[n][0].size) for n in names},
        "servo_model": {n: {"dead_time_ms": round(s.latency.dead_time_s * 1e3, 1),
                            "time_constant_ms": round(s.latency.time_constant_s * 1e3, 1)}
                        for n, s in zip(names, replayed.servos)},
        "jaw": {"servo": names[jaw],
                "pulses_after_received": follow(sent[:, jaw], pulse[:, jaw]),
                "face_after_received": follow(sent[:, jaw], face[:, jaw]),
                "face_after_track": follow(intended[:, jaw], face[:, jaw]),
                "face_rms_error_deg": round(float(rms(face[:, jaw] - intended[:, jaw])), 2)},
        "loop": {k: round(v, 3) for k, v in played.loop.items()}, "driver_stats": played.driver,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--track", type=Path, help="blendshape track (CSV, Live Link Face CSV, JSON); default: the demo babble")
    ap.add_argument("--seconds", type=float, help="play only the track's first SECONDS")
    ap.add_argument("--out", type=Path, help="MP4 to write (without it: the figures only)")
    ap.add_argument("--audio", type=Path, help="sound to mux into the video")
    ap.add_argument("--head", default="pwm_mega", help="a PWM head: shipped name or YAML (default pwm_mega)")
    ap.add_argument("--build", type=Path, default=Path(__file__).resolve().parents[1] / "build")
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--no-shadows", action="store_true", help="render about 3x faster, flatter")
    ap.add_argument("--no-compensation", action="store_true", help="do not lead each servo by its latency")
    ap.add_argument("--latency-timer-ms", type=float, help="DynamixelBus latency_timer_ms (default: the head's)")
    ap.add_argument("--timeout-ms", type=float, help="the head's bus.timeout_ms, the most a reply is waited for "
                    "beyond wire time (default: the head's; a loaded machine may want 100 or more)")
    ap.add_argument("--cycle-budget-ms", type=float, help="how long a control cycle's bus work may take "
                    "(default: 70 %% of the control period)")
    ap.add_argument("--read-every", type=int, default=1, help="read the servos' state every N control cycles "
                    "(default 1; simavr may not run a busy AVR at full speed on a slow or loaded machine)")
    ap.add_argument("--servo-dead-ms", type=float, help="the hobby servo's dead time after its pulse "
                    f"(default: the head's dead time less {PULSE_DELAY_S * 1e3:g} ms, the firmware's mean delay)")
    ap.add_argument("--servo-tau-ms", type=float, help="its time constant (default: the head's)")
    ap.add_argument("--angles", type=Path, help="CSV of every servo's track, received, pulse and face angles at 100 Hz")
    ap.add_argument("--keep", type=Path, help="keep the board's folder (log, EEPROM) here")
    a = ap.parse_args(argv)
    try:
        from animaface.controller.sample import synthesize_track
        from animaface.controller.trackio import read_track

        if a.fps <= 0 or not (16 <= a.width <= 7680 and 16 <= a.height <= 4320) or a.read_every < 1:
            raise AnimafaceError("--fps must be positive, --width/--height 16..7680 × 16..4320 and --read-every 1 or more")
        track = read_track(a.track) if a.track else synthesize_track()
        if a.seconds is not None:
            if a.seconds <= 0:
                raise AnimafaceError("--seconds must be positive")
            keep = track.times <= track.times[0] + a.seconds
            track = Track(track.times[keep], track.names, track.values[keep])
        profile = load_profile(a.head)
        options: dict[str, Any] = dict(
            compensate=not a.no_compensation, latency_timer_ms=a.latency_timer_ms, timeout_ms=a.timeout_ms,
            cycle_budget_s=None if a.cycle_budget_ms is None else a.cycle_budget_ms / 1e3, read_every=a.read_every)
        if a.keep is not None:
            a.keep.mkdir(parents=True, exist_ok=True)
            played = play(track, profile, a.build, a.keep, **options)
        else:
            with tempfile.TemporaryDirectory() as tmp:
                played = play(track, profile, a.build, Path(tmp), **options)
        summary = render_through(played, a.out, fps=a.fps, width=a.width, height=a.height, shadows=not a.no_shadows,
                                 audio=a.audio, track=track, angles_csv=a.angles,
                                 servo_dead_s=None if a.servo_dead_ms is None else a.servo_dead_ms / 1e3,
                                 servo_tau_s=None if a.servo_tau_ms is None else a.servo_tau_ms / 1e3)
    except AnimafaceError as err:
        print(f"play_through: {err}", file=sys.stderr)
        return 2
    print(json.dumps(summary), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
