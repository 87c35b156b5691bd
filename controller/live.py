"""Live lip-sync: sound as it happens → the streaming speech model → the causal path → the bus.

Three threads, each with one job, so the audio is never late for the model's sake nor the servos
for the audio's:

* the **producer** (a PortAudio callback, a stdin or file reader, or the caller of `LipSync.push`)
  only copies samples into a ring (controller/listen.py), stamped with their arrival time;
* the **worker** takes whatever the ring holds, resamples it to 16 kHz, runs the model on the
  whole block (`Streamer.push`), hands the sound to the speaker when there is one, and queues the
  frames;
* the **control loop** (controller/loop.py, in the main thread for the command, so SIGINT and
  SIGTERM stop it at once) takes one frame per cycle through `CausalPath` (retarget, the live
  plan's delays, the safety limiter) and writes the goals.

With a speaker (`speaker=`), the sound is played max_i(D + L_i) after it arrived and each servo
is delayed by the rest (latency.live_plan), so the mouth and the sound come out together; without
one, nothing is delayed and the mouth is D + L_i late. D, the path's own latency, is the model's
(lookahead + a hop + compute − lead) plus the ~2 ms a frame waits for its cycle (the loop's phase is
locked to the frames' arrival, `PHASE_TARGET_S`) plus the worker's wake-up. A frame a little
later than that (the worker held up a moment) is waited for, up to `FRAME_WAIT_S`, instead of
being left for the next cycle a whole period later.

No sound (a pause in the input, a lost device, an idle pipe) → neutral frames after IDLE_S, so
the mouth relaxes; digital silence below GATE_DBFS for GATE_S does the same whatever the model
says. Latency is measured per frame: from the arrival of the sample the frame stands for (the
model's audio time for it) to the end of the bus write that first carries it.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any

import numpy as np

from animaface.controller.bus.base import Bus, ServoState
from animaface.controller.errors import AnimafaceError
from animaface.controller.listen import PcmFormat, PushInput, Ring, Source, StreamResampler
from animaface.controller.profile import HeadProfile

if TYPE_CHECKING:
    from animaface.controller.latency import LivePlan
    from animaface.controller.loop import LoopStats
    from animaface.controller.model.runtime import SpeechModel
    from animaface.controller.sound import SoundStream

log = logging.getLogger(__name__)

IDLE_S = 0.1
"""No new frame for this long (no sound coming in) → the path is fed neutral frames."""
GATE_DBFS = -65.0
"""Sound quieter than this (digital silence, a muted input) for GATE_S → neutral frames."""
GATE_S = 0.25
VOICE_DBFS = -45.0
"""The terminal view calls sound louder than this a voice."""
MAX_BACKLOG = 1
"""Frames that may wait for the loop after it took one; older ones are dropped (counted), so a
frame never waits more than a cycle or two however the worker's and the loop's phases drift."""
WARM_HOPS = 10
"""Hops of silence the model runs before the input starts (a fresh session's first calls are slow)."""
SWITCH_INTERVAL_S = 0.001
"""Python's thread switch interval while the live loop runs (default 5 ms: a busy worker could
hold the control loop up by that much)."""
WORKER_WAKE_S = 0.001
"""What the worker's wake-up adds to D (measured well under a millisecond on a quiet machine)."""
LATENCY_HISTORY = 60_000
PHASE_TARGET_S = 0.002
"""How long before a control cycle a frame should be ready: the loop's phase is pulled towards it
(PHASE_GAIN of the error per cycle, at most PHASE_STEP_S), so a frame waits ~2 ms for its cycle,
not up to a whole period, whatever phase the input started at and however its clock drifts."""
PHASE_GAIN = 0.1
PHASE_STEP_S = 0.0005
FRAME_WAIT_S = 0.003
"""While frames are coming (the last cycle took one), a cycle that finds none waits this long for it:
a frame ready 2.5 ms late then goes out 2.5 ms late, not a period late (without the wait, the frames
the worker was late with put the latency's p99 at 57–59 ms against a 52 ms median)."""


@dataclass
class LiveStats:
    """What a live run counts, for the view, the end report and the benchmark."""

    samples_in: int = 0
    frames: int = 0
    frames_dropped: int = 0
    neutral_cycles: int = 0
    level_dbfs: float = -120.0
    latency_s: deque[float] = field(default_factory=lambda: deque(maxlen=LATENCY_HISTORY))
    goals: dict[str, float] = field(default_factory=dict)

    @property
    def voice(self) -> bool:
        return self.level_dbfs > VOICE_DBFS

    def latency_ms(self, q: float) -> float:
        return float(np.percentile(np.array(self.latency_s), q) * 1e3) if self.latency_s else math.nan


@dataclass
class _Frame:
    values: np.ndarray  # (52,)
    arrival: float  # when the sample it stands for arrived (monotonic)
    audio_s: float  # its time on the input's timeline
    ready: float  # when the worker queued it (monotonic)


class _TimedBus:
    """The bus, with the end of each goal write noted (the latency's far end)."""

    def __init__(self, bus: Bus, on_written: Callable[[float], None]) -> None:
        self._bus = bus
        self._on_written = on_written

    def sync_write_goal(self, targets_deg: Mapping[str, float]) -> None:
        self._bus.sync_write_goal(targets_deg)
        self._on_written(time.monotonic())

    def sync_read_state(self) -> dict[str, ServoState]:
        return self._bus.sync_read_state()

    def safe_shutdown(self) -> None:
        self._bus.safe_shutdown()

    def __getattr__(self, name: str) -> Any:
        return getattr(self._bus, name)


class _PhaseClock:
    """The control loop's clock: monotonic, shifted by `offset` (a larger offset runs cycles sooner)."""

    def __init__(self) -> None:
        self.offset = 0.0

    def __call__(self) -> float:
        return time.monotonic() + self.offset


class LiveEngine:
    """One live stream onto one bus: `run()` in the thread that should own the control loop."""

    def __init__(self, profile: HeadProfile, bus: Bus, source: Source, *, model: "SpeechModel | str | Path | None" = None,
                 speaker: str | int | None = None, use_speaker: bool = False,
                 notify: Callable[[str], None] | None = None,
                 on_cycle: Callable[[float, np.ndarray], None] | None = None,
                 on_sound: Callable[[np.ndarray, float], None] | None = None,
                 on_frames: Callable[[np.ndarray, np.ndarray], None] | None = None,
                 heard_log_s: float = 60.0) -> None:
        """`speaker`: an output device (number or name) to replay the voice through, delayed;
        `use_speaker` plans for one (delays) without opening a device (the bench, a render);
        `on_cycle(t_monotonic, commands)` sees every cycle's goals (loop thread), `on_sound(samples,
        arrival of the last)` every block of sound as it arrives and `on_frames(audio_s, frames)` the
        model's frames with their times on the input's timeline (worker thread); `heard_log_s`: how
        far back the speaker's `heard_at` answers."""
        from animaface.controller.latency import CausalPath
        from animaface.controller.model.runtime import SpeechModel

        self.profile = profile
        self.bus = bus
        self.source = source
        self.notify = notify or log.warning
        self.source.notify = self.notify
        self.model = model if isinstance(model, SpeechModel) else SpeechModel(model)
        self.streamer = self.model.streamer(smooth=False)
        # the first calls of a fresh onnxruntime session are slow: make them before the loop starts,
        # on silence (what a live stream starts from anyway); the input's time 0 comes after them
        hop = self.model.meta.features.hop
        self._warm_frames = self.streamer.push(np.zeros(WARM_HOPS * hop, np.float32)).shape[0]
        self._warm_s = WARM_HOPS * hop / self.model.meta.features.sample_rate
        self.period = profile.control_period_s
        lat = self.model.latency(compute_s=0.001, hops=1)
        self.model_latency_s = lat.total_s + PHASE_TARGET_S + WORKER_WAKE_S
        self.replay = speaker is not None or use_speaker
        self.path = CausalPath(profile, self.model_latency_s, self.replay)
        self.speaker_spec = speaker
        self.speaker: "SoundStream | None" = None
        self.on_cycle = on_cycle
        self.on_sound = on_sound
        self.on_frames = on_frames
        self.heard_log_s = heard_log_s
        self.names = profile.servo_names
        self.stats = LiveStats()
        self.loop_stats: "LoopStats | None" = None
        self.ring = Ring(source.rate)
        self._resampler = StreamResampler(self.ring.rate, self.model.meta.features.sample_rate)  # made here: scipy
        self._frames: deque[_Frame] = deque()
        self._lock = threading.Lock()
        self._ready = threading.Condition(self._lock)  # a frame was queued
        self._stop = threading.Event()
        self._worker: threading.Thread | None = None
        self._worker_error: BaseException | None = None
        self._last_frame_at = time.monotonic()
        self._quiet_since: float | None = None
        self._pending: float | None = None  # arrival of the frame in the write now going out
        self._drained_at: float | None = None
        self._loop = None
        self._clock = _PhaseClock()
        self._neutral = np.zeros(len(self.model.meta.names), np.float32)  # every blendshape at rest
        self._held = self._neutral
        self._started = False

    @property
    def plan(self) -> "LivePlan":
        return self.path.plan

    # --- the worker ------------------------------------------------------------------------------
    def _work(self) -> None:
        resampler = self._resampler
        frames_out = self._warm_frames
        next_check = 0.0
        while not self._stop.is_set():
            has = self.ring.wait(0.02)
            now = time.monotonic()
            if now >= next_check:
                self.source.check()
                next_check = now + 0.05
            if not has:
                continue
            x, first = self.ring.read()
            t_last = self.ring.arrival(first + x.size - 1) or now
            if self.speaker is not None:
                self.speaker.write(x, t_last)
            if self.on_sound is not None:
                self.on_sound(x, t_last)
            rms = float(np.sqrt(np.mean(np.square(x, dtype=np.float64)))) if x.size else 0.0
            level = 20.0 * math.log10(max(rms, 1e-6))
            self.stats.level_dbfs = level
            self.stats.samples_in += x.size
            if level < GATE_DBFS:
                self._quiet_since = self._quiet_since or now
            else:
                self._quiet_since = None
            gated = self._quiet_since is not None and now - self._quiet_since > GATE_S
            out = self.streamer.push(resampler.feed(x))
            if not out.shape[0]:
                continue
            new = []
            for j in range(out.shape[0]):
                audio_s = self.streamer.frame_time_s(frames_out + j) - self._warm_s
                arrival = self.ring.arrival(max(0, int(round(audio_s * self.ring.rate)))) or t_last
                new.append(_Frame(np.zeros_like(out[j]) if gated else out[j], arrival, audio_s, now))
            frames_out += out.shape[0]
            if self.on_frames is not None:
                self.on_frames(np.array([f.audio_s for f in new]), np.array([f.values for f in new]))
            with self._lock:
                self._frames.extend(new)
                self.stats.frames += len(new)
                while len(self._frames) > MAX_BACKLOG + 2:  # the loop is stalled: keep the newest
                    self._frames.popleft()
                    self.stats.frames_dropped += 1
                self._ready.notify()

    def _guarded_work(self) -> None:
        try:
            self._work()
        except BaseException as err:  # reported by the control loop's thread, which then stops
            self._worker_error = err
            log.exception("live worker failed")

    # --- the control loop's source ------------------------------------------------------------------
    def _next(self, t: float) -> dict[str, float] | None:
        if self._worker_error is not None:
            raise self._worker_error
        now = time.monotonic()
        with self._lock:
            if not self._frames and now - self._last_frame_at < 1.5 * self.period:  # one is due: wait a little
                self._ready.wait(FRAME_WAIT_S)
                now = time.monotonic()
            frame = self._frames.popleft() if self._frames else None
            while len(self._frames) > MAX_BACKLOG:  # the loop fell behind the model: catch up
                frame = self._frames.popleft()
                self.stats.frames_dropped += 1
            backlog = len(self._frames)
        self._pending = frame.arrival if frame is not None and frame.audio_s >= 0 else None
        if frame is not None:
            error = (now - frame.ready) - PHASE_TARGET_S  # > 0: the cycle could have come sooner
            self._clock.offset += max(-PHASE_STEP_S, min(PHASE_STEP_S, PHASE_GAIN * error))
            self._last_frame_at = now
            values = frame.values
        elif now - self._last_frame_at > IDLE_S:
            values = self._neutral
            self.stats.neutral_cycles += 1
        else:
            values = self._held
        self._held = values
        if self.source.ended.is_set() and frame is None and backlog == 0 and self.ring.written == self.ring.read_pos:
            self._drained_at = self._drained_at or now
            if now - self._drained_at > IDLE_S + 0.4:  # the mouth has relaxed: the input is over
                return None
        else:
            self._drained_at = None
        cmds = self.path.step(values)
        self.stats.goals = dict(zip(self.names, cmds.tolist()))
        if self.on_cycle is not None:
            self.on_cycle(now, cmds)
        return self.stats.goals

    def _written(self, t: float) -> None:
        if self._pending is not None:
            self.stats.latency_s.append(t - self._pending)
            self._pending = None

    # --- running -----------------------------------------------------------------------------------
    def start_inputs(self) -> None:
        """Open the speaker (if any), start the worker, then the input (in that order: no sound is lost)."""
        if self.speaker_spec is not None:
            from animaface.controller.sound import SoundStream

            self.speaker = SoundStream(self.ring.rate, self.speaker_spec, delay_s=self.plan.speaker_delay_s,
                                       heard_log_s=self.heard_log_s)
            self.speaker.start()
        self._worker = threading.Thread(target=self._guarded_work, name="animaface-live-worker", daemon=True)
        self._worker.start()
        self.source.start(self.ring)
        self._started = True

    def stop_inputs(self) -> None:
        """Stop the input, the worker and the speaker (safe to call twice)."""
        self._stop.set()
        try:
            self.source.stop()
        finally:
            self.ring.wake()
            if self._worker is not None and self._worker is not threading.current_thread():
                self._worker.join(timeout=1.0)
            if self.speaker is not None:
                self.speaker.close()

    def run(self, duration_s: float | None = None) -> "LoopStats":
        """The control loop in this thread until the input ends, `duration_s` passes or `stop()`;
        the inputs are stopped on the way out; the bus is left as it is (hold it in `driving`)."""
        from animaface.controller.loop import ControlLoop

        import sys

        self.bus.set_torque(True)
        self._loop = ControlLoop(_TimedBus(self.bus, self._written), self._next, rate_hz=self.profile.control_rate_hz,
                                 read_every=max(1, int(round(self.profile.control_rate_hz / 10))),
                                 clock=self._clock)
        switch = sys.getswitchinterval()
        sys.setswitchinterval(min(switch, SWITCH_INTERVAL_S))
        try:
            if not self._started:
                self.start_inputs()
            self.loop_stats = self._loop.run(duration_s, shutdown=False)
        finally:
            sys.setswitchinterval(switch)
            self.stop_inputs()
        if isinstance(getattr(self.source, "error", None), AnimafaceError):
            raise self.source.error  # type: ignore[misc]
        return self.loop_stats

    def stop(self) -> None:
        """Ask `run()` to return after this cycle (from any thread)."""
        self._stop.set()
        if self._loop is not None:
            self._loop.stop()

    def report(self) -> dict[str, Any]:
        """The run's figures as JSON-friendly numbers."""
        st = self.stats
        loop = self.loop_stats.summary() if self.loop_stats is not None else {}
        out: dict[str, Any] = {
            "input": self.source.name,
            "input_rate_hz": self.ring.rate,
            "seconds_of_sound": st.samples_in / self.ring.rate,
            "frames": st.frames,
            "frames_dropped": st.frames_dropped,
            "neutral_cycles": st.neutral_cycles,
            "latency_ms_p50": st.latency_ms(50),
            "latency_ms_p99": st.latency_ms(99),
            "latency_ms_max": float(max(st.latency_s) * 1e3) if st.latency_s else math.nan,
            "model_latency_ms": self.model_latency_s * 1e3,
            "speaker_delay_ms": self.plan.speaker_delay_s * 1e3,
            "servo_delay_ms": {n: d * 1e3 for n, d in self.plan.servo_delay_s.items()},
            "residual_lateness_ms": ({n: 0.0 for n in self.names} if self.replay else
                                     {s.name: (self.model_latency_s + s.latency.total_s) * 1e3
                                      for s in self.profile.servos}),
            "input_overflows": self.ring.overflows + self.source.overflows,
            "input_underflows": self.source.underflows,
            "input_lost": self.source.lost,
            "deadline_misses": loop.get("deadline_misses", 0),
            "cycles": loop.get("cycles", 0),
            "bus_errors": loop.get("bus_errors", 0),
        }
        if self.speaker is not None:
            out.update(speaker_underflows=self.speaker.underflows, speaker_skipped=self.speaker.skipped,
                       speaker_held_to_real_time=bool(self.speaker.held_back))
        return out


class LipSync:
    """The Python API: `with LipSync(head="my_head.yaml") as lips: lips.push(chunk, rate=22050)`.

    Entering opens the head's bus (or takes `bus=`, any connected or unconnected Bus), turns torque
    on and starts the control loop in a background thread; `push` takes any block size, int16 or
    float32, mono or (frames, channels), at any rate, and blocks while the caller is ahead of real
    time (pushing a TTS's whole answer at once plays it at speaking speed). Leaving — normally or by
    an exception — sends the head to neutral, releases torque and closes the bus.
    """

    def __init__(self, head: str | HeadProfile = "dynamixel_xl330", *, port: str | None = None,
                 model: "SpeechModel | str | Path | None" = None, speaker: str | int | None = None,
                 rate: int = 16_000, bus: Bus | None = None) -> None:
        from animaface.controller.profile import load_profile

        self.profile = head if isinstance(head, HeadProfile) else load_profile(head)
        self._port = port
        self._bus = bus
        self._model = model
        self._speaker = speaker
        self.input = PushInput(rate)
        self.engine: LiveEngine | None = None
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None

    def __enter__(self) -> "LipSync":
        if self._bus is None:
            from animaface.controller.bus import open_bus

            if self.profile.bus.kind == "sim":
                raise AnimafaceError(f"head {self.profile.name!r} is the sim face: give LipSync a bus (bus=SimBus(...)) "
                                     "or use `animaface live --head sim --render live.mp4`")
            self._bus = open_bus(self.profile, self._port)
        else:
            self._bus.connect()
        try:
            self.engine = LiveEngine(self.profile, self._bus, self.input, model=self._model, speaker=self._speaker)
            self.engine.start_inputs()
            self._thread = threading.Thread(target=self._run, name="animaface-lipsync", daemon=True)
            self._thread.start()
        except BaseException:
            self._shutdown()
            raise
        return self

    def _run(self) -> None:
        assert self.engine is not None
        try:
            self.engine.run()
        except BaseException as err:
            self._error = err

    def push(self, chunk: np.ndarray | bytes, rate: int = 16_000, fmt: PcmFormat | None = None) -> None:
        """Hand the next block of sound in (`fmt` s16 or f32 for raw bytes)."""
        if self._error is not None:
            raise self._error
        self.input.push(chunk, rate, fmt)

    @property
    def stats(self) -> LiveStats:
        assert self.engine is not None, "enter the LipSync first"
        return self.engine.stats

    def report(self) -> dict[str, Any]:
        assert self.engine is not None, "enter the LipSync first"
        return self.engine.report()

    def _shutdown(self) -> None:
        if self._bus is None:
            return
        try:
            self._bus.safe_shutdown()
        finally:
            self._bus.close()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        try:
            if self.engine is not None:
                self.engine.stop()
            if self._thread is not None:
                self._thread.join(timeout=2.0)
        finally:
            self._shutdown()
        if self._error is not None and exc is None:
            raise self._error
