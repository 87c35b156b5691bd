"""Sound devices through PortAudio (sounddevice): what there is, and an output whose clock is the
master of playback.

`SoundOut` plays one buffer from a callback that only copies samples. Each callback tells it
when its first sample reaches the speaker (PortAudio's `outputBufferDacTime`), so `clock()` can
say which point of the sound is being heard *now* — the time every servo command is scheduled
on, so sound and servos cannot drift apart however long the show. A device with no clock of its
own (ALSA's `null`, a file) would take samples as fast as they come; the callback then holds
each block back to real time, so such a device plays at the nominal rate too (and says so).

sounddevice loads PortAudio when it is first imported: nothing here imports it before a command
needs sound. Without a sound card, `find_device` says to use `--no-audio` or `--audio-device`.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType, TracebackType
from typing import Literal, Self

import numpy as np

from animaface.controller.errors import AnimafaceError

log = logging.getLogger(__name__)

Kind = Literal["input", "output"]

AHEAD_LIMIT_S = 0.02
"""How far a device may take samples ahead of real time, beyond its latency and two blocks, in its
first second, before the callback holds it to the nominal rate: a sound card never does (its clock
takes them, and its drift is parts per million); ALSA's null device does at its third callback."""


class SoundError(AnimafaceError):
    """A sound device that cannot be found, opened or kept running."""


def portaudio() -> ModuleType:
    """The sounddevice module (PortAudio loaded); a one-line error when PortAudio is missing."""
    try:
        import sounddevice
    except OSError as err:
        raise SoundError(f"PortAudio is not installed ({err}); install it (Debian/Ubuntu: apt install libportaudio2, "
                         "or run scripts/setup.sh), or play without sound: --no-audio") from None
    return sounddevice


@dataclass(frozen=True)
class Device:
    """One PortAudio device."""

    index: int
    name: str
    hostapi: str
    inputs: int
    outputs: int
    default_rate: float
    default_input: bool = False
    default_output: bool = False

    def channels(self, kind: Kind) -> int:
        return self.inputs if kind == "input" else self.outputs


def devices() -> list[Device]:
    """Every device PortAudio lists, inputs and outputs."""
    sd = portaudio()
    try:
        listed = sd.query_devices()
        apis = [a["name"] for a in sd.query_hostapis()]
        d_in, d_out = sd.default.device
    except sd.PortAudioError as err:
        raise SoundError(f"PortAudio cannot list the sound devices ({err})") from None
    return [Device(int(d["index"]), str(d["name"]), apis[int(d["hostapi"])], int(d["max_input_channels"]),
                   int(d["max_output_channels"]), float(d["default_samplerate"]), int(d["index"]) == d_in,
                   int(d["index"]) == d_out) for d in listed]


def _none_message(kind: Kind, option: str) -> str:
    if option == "--speaker":
        return ("no sound output device for --speaker (PortAudio lists none: no sound card?); run without "
                "--speaker, or name a device (see `animaface audio devices`)")
    if kind == "output":
        return ("no sound output device (PortAudio lists none: no sound card?); play the servos alone with "
                "--no-audio, or name a device with --audio-device (see `animaface audio devices`)")
    return ("no sound input device (PortAudio lists none: no microphone?); name one with --input (see "
            "`animaface audio devices`), or feed the sound with --stdin or --file")


def find_device(spec: str | int | None, kind: Kind, option: str | None = None) -> Device:
    """A device by number or by (part of) its name, or the default one; a one-line error naming the
    devices there are when it is not found, and the command's `option` that chooses it."""
    option = option or ("--audio-device" if kind == "output" else "--input")
    found = [d for d in devices() if d.channels(kind) > 0]
    if not found:
        raise SoundError(_none_message(kind, option))
    if spec is None or spec == "":
        default = [d for d in found if (d.default_output if kind == "output" else d.default_input)]
        return default[0] if default else found[0]
    text = str(spec).strip()
    if text.isdigit():
        match = [d for d in found if d.index == int(text)]
    else:
        exact = [d for d in found if d.name.lower() == text.lower()]
        match = exact or [d for d in found if text.lower() in d.name.lower()]
    if len(match) == 1:
        return match[0]
    names = "; ".join(f"{d.index}: {d.name}" for d in found)
    if not match:
        raise SoundError(f"{option} {text!r}: no {kind} device by that name or number; there are: {names}")
    raise SoundError(f"{option} {text!r} matches {len(match)} {kind} devices ({'; '.join(d.name for d in match)}); "
                     "give its number or more of its name")


def read_sound(path: str | Path) -> tuple[np.ndarray, int]:
    """A sound file as mono float32 at its own rate (to be heard as recorded); files soundfile cannot
    read come through ffmpeg at 16 kHz."""
    import soundfile as sf

    from animaface.controller.audio import SAMPLE_RATE, AudioError, load_audio

    p = Path(path)
    try:
        x, rate = sf.read(str(p), dtype="float32", always_2d=True)
    except (sf.LibsndfileError, RuntimeError, TypeError):
        return load_audio(p), SAMPLE_RATE
    except OSError as err:
        raise AudioError(f"{p}: cannot read audio ({err})") from None
    if x.size == 0:
        raise AudioError(f"{p}: the file has no audio samples")
    mono = x.mean(axis=1).astype(np.float32)
    if not np.all(np.isfinite(mono)):
        raise AudioError(f"{p}: the audio contains NaN or infinite samples; re-export it")
    return mono, int(rate)


class _Output:
    """What both outputs share: an open PortAudio stream (`_stream`), its latency, and stopping it."""

    _stream: object | None
    _latency: float

    def start(self) -> None:
        raise NotImplementedError

    @property
    def latency_s(self) -> float:
        """The device's output latency as PortAudio reports it."""
        return self._latency

    def close(self) -> None:
        """Stop at once (abort: no waiting for queued samples) and release the device."""
        stream, self._stream = self._stream, None
        if stream is not None:
            try:
                stream.abort()  # type: ignore[attr-defined]
            finally:
                stream.close()  # type: ignore[attr-defined]

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


class SoundOut(_Output):
    """One buffer of sound played on an output device, with a clock: `clock()` is the time on the
    buffer's timeline (seconds; negative during `lead_in_s` of silence first) that is being heard now.
    """

    def __init__(self, samples: np.ndarray, rate: int, device: str | int | None = None, *,
                 lead_in_s: float = 0.0, blocksize: int = 0) -> None:
        self.samples = np.asarray(samples, np.float32).reshape(-1)
        self.rate = int(rate)
        self.device = find_device(device, "output")
        self.lead = int(round(max(0.0, lead_in_s) * self.rate))
        self.blocksize = blocksize
        self.underflows = 0
        self.held_back = 0  # callbacks held to real time (a device with no clock of its own)
        self._lock = threading.Lock()
        self._pos = 0  # next sample index on the lead-in + buffer timeline
        self._anchor: tuple[int, float] | None = None  # (sample index, its DAC time in stream time)
        self._started = threading.Event()
        self._done = threading.Event()
        self._t_first: float | None = None
        self._stream = None
        self._mono_minus_stream = 0.0
        self._latency = 0.0

    # --- the PortAudio thread: copy samples, note the timing, nothing else ---------------------------
    def _callback(self, out: np.ndarray, frames: int, when: object, status: object) -> None:
        if status.output_underflow:  # type: ignore[attr-defined]
            self.underflows += 1
        start = self._pos
        out.fill(0.0)
        j0 = max(0, self.lead - start)  # the first slot of this block that the buffer (not the lead-in) fills
        i0 = start + j0 - self.lead
        n = min(frames - j0, self.samples.size - i0)
        if n > 0:
            out[j0:j0 + n, 0] = self.samples[i0:i0 + n]
        now = float(when.currentTime)  # type: ignore[attr-defined]
        dac = float(when.outputBufferDacTime) or now + self._latency
        if self._t_first is None:
            self._t_first = now
        due = self._t_first + start / self.rate  # when this block would be asked for at the nominal rate
        if (not self.held_back and now - self._t_first < 1.0
                and due - now > self._latency + 2 * frames / self.rate + AHEAD_LIMIT_S):
            self.held_back = 1  # no clock of its own: from now on it plays at the nominal rate
        if self.held_back:
            self.held_back += 1
            if due - now > 0.005:
                time.sleep(due - now - 0.005)
            dac = due + self._latency
        with self._lock:
            self._anchor = (start, dac)
            self._pos = start + frames
        self._started.set()
        if start + frames - self.lead >= self.samples.size:
            self._done.set()

    # --- the caller's side -----------------------------------------------------------------------
    def start(self, timeout_s: float = 3.0) -> None:
        """Open the device and start the sound; returns once the device has asked for its first samples."""
        sd = portaudio()
        try:
            self._stream = sd.OutputStream(device=self.device.index, samplerate=self.rate, channels=1, dtype="float32",
                                           callback=self._callback, blocksize=self.blocksize, latency="low")
            self._latency = float(self._stream.latency)
            self._mono_minus_stream = time.monotonic() - self._stream.time
            self._stream.start()
        except sd.PortAudioError as err:
            self.close()
            raise SoundError(f"sound device {self.device.name!r} cannot play {self.rate} Hz mono ({err}); pick "
                             "another with --audio-device, or play without sound: --no-audio") from None
        if not self._started.wait(timeout_s):
            self.close()
            raise SoundError(f"sound device {self.device.name!r} did not start within {timeout_s:g} s; pick "
                             "another with --audio-device, or play without sound: --no-audio")
        if self.held_back:
            log.warning("sound device %r has no clock of its own (ALSA null or a file?): held to real time",
                        self.device.name)

    def clock(self) -> float:
        """Seconds on the sound's timeline being heard now (−lead_in_s at the first sample)."""
        assert self._stream is not None, "start() first"
        with self._lock:
            idx, dac = self._anchor if self._anchor is not None else (0, 0.0)
        return (idx + (self._stream.time - dac) * self.rate - self.lead) / self.rate

    def monotonic_at(self, t: float) -> float:
        """The `time.monotonic()` instant at which timeline time `t` is (or was) heard."""
        with self._lock:
            idx, dac = self._anchor if self._anchor is not None else (0, 0.0)
        return dac + (t * self.rate + self.lead - idx) / self.rate + self._mono_minus_stream


    @property
    def finished(self) -> bool:
        """Every sample has been handed to the device."""
        return self._done.is_set()



# --- live output: sound that arrives as it happens, played a fixed delay after it arrived ---------

LATE_S = 0.02
"""A live output this far off its schedule (clock drift, a burst, a gap) skips or waits to get back."""


class SoundStream(_Output):
    """Live sound out: samples written as they arrive (`write(samples, t_arrival)`, from a worker)
    are heard `delay_s` after they arrived — the speaker delay that makes a live voice and the
    servos meet (latency.live_plan). The callback only copies from a ring; each block it plays is
    put on the monotonic clock (PortAudio's DAC time), so `heard_at(i)` says when sample i was heard.

    A device with no clock of its own (ALSA null) is held to real time, as `SoundOut` holds it.
    Off schedule by more than LATE_S (the input's clock drifts from the speaker's, the input had a
    gap), it skips samples (`skipped`) or waits in silence (`underflows`) to get back on it.
    """

    def __init__(self, rate: int, device: str | int | None = None, *, delay_s: float = 0.0,
                 capacity_s: float = 5.0, blocksize: int = 0, heard_log_s: float = 60.0) -> None:
        """`heard_log_s`: how far back `heard_at` can answer (a bounded log: memory stays flat)."""
        self.rate = int(rate)
        self.device = find_device(device, "output", "--speaker")
        self.delay_s = max(0.0, float(delay_s))
        self.blocksize = blocksize
        self._buf = np.zeros(max(1, int(capacity_s * self.rate)), np.float32)
        self._lock = threading.Lock()
        self.written = 0
        self.read_pos = 0
        self._log: list[tuple[int, float]] = []  # (end index of a write, arrival of its last sample)
        # (index, monotonic time heard), one per block played; blocks are ≥ 1 ms, so this covers heard_log_s
        self._heard: deque[tuple[int, float]] = deque(maxlen=max(1000, int(heard_log_s * 1000)))
        self._playing = False
        self.underflows = 0
        self.skipped = 0
        self.overflows = 0
        self.held_back = 0
        self._t_first: float | None = None
        self._blocks_n = 0
        self._stream = None
        self._latency = 0.0
        self._mono_minus_stream = 0.0

    # --- the worker's side -------------------------------------------------------------------------
    def write(self, samples: np.ndarray, t_arrival: float | None = None) -> None:
        """Queue samples whose last one arrived at `t_arrival` (monotonic; default now)."""
        x = np.asarray(samples, np.float32).reshape(-1)
        if x.size == 0:
            return
        t = time.monotonic() if t_arrival is None else t_arrival
        cap = self._buf.size
        with self._lock:
            if self.written + x.size - self.read_pos > cap:  # the device is not taking them: newest win
                self.overflows += 1
                self.read_pos = self.written + x.size - cap
                self._playing = False
            x = x[-cap:]
            i = self.written % cap
            k = min(x.size, cap - i)
            self._buf[i:i + k] = x[:k]
            self._buf[:x.size - k] = x[k:]
            self.written += x.size
            self._log.append((self.written, t))
            if len(self._log) > 1024:
                del self._log[:512]

    def _arrival(self, index: int) -> float:
        """When sample `index` arrived (under the lock)."""
        end, t = self._log[-1]
        for e, te in reversed(self._log):  # the sample due is near the newest: search from there
            if e <= index:
                break
            end, t = e, te
        return t - (end - 1 - index) / self.rate

    # --- the PortAudio thread: copy, note the timing ------------------------------------------------
    def _callback(self, out: np.ndarray, frames: int, when: object, status: object) -> None:
        if status.output_underflow:  # type: ignore[attr-defined]
            self.underflows += 1
        out.fill(0.0)
        now = float(when.currentTime)  # type: ignore[attr-defined]
        dac = float(when.outputBufferDacTime) or now + self._latency  # type: ignore[attr-defined]
        if self._t_first is None:
            self._t_first = now
        due = self._t_first + self._blocks_n / self.rate
        if self.held_back or due - now > self._latency + LATE_S:  # no clock of its own: give it the nominal one
            self.held_back += 1
            if due - now > 0.001:
                time.sleep(due - now - 0.001)
            dac = due + self._latency
        self._blocks_n += frames
        dac_mono = dac + self._mono_minus_stream
        with self._lock:
            avail = self.written - self.read_pos
            if avail <= 0:
                if self._playing:
                    self.underflows += 1
                self._playing = False
                return
            start = 0
            late = dac_mono - (self._arrival(self.read_pos) + self.delay_s)  # > 0: behind schedule
            if not self._playing or abs(late) > LATE_S:
                if late > 0:  # behind: skip to the sample due now
                    skip = min(avail, int(round(late * self.rate)))
                    self.skipped += skip
                    self.read_pos += skip
                    avail -= skip
                else:  # early: silence until it is due
                    start = int(round(-late * self.rate))
                    if start >= frames:
                        self._playing = False
                        return
                self._playing = True
            n = min(frames - start, avail)
            cap = self._buf.size
            i = self.read_pos % cap
            k = min(n, cap - i)
            out[start:start + k, 0] = self._buf[i:i + k]
            out[start + k:start + n, 0] = self._buf[:n - k]
            self._heard.append((self.read_pos, dac_mono + start / self.rate))
            self.read_pos += n
            if n < frames - start:  # ran dry: the next sound is scheduled afresh
                self._playing = False

    # --- the caller's side ---------------------------------------------------------------------------
    def start(self) -> None:
        """Open the device and start playing (silence until something is written and due)."""
        sd = portaudio()
        try:
            self._stream = sd.OutputStream(device=self.device.index, samplerate=self.rate, channels=1,
                                           dtype="float32", callback=self._callback, blocksize=self.blocksize,
                                           latency="low")
            self._latency = float(self._stream.latency)
            self._mono_minus_stream = time.monotonic() - self._stream.time
            self._stream.start()
        except sd.PortAudioError as err:
            self.close()
            raise SoundError(f"--speaker {self.device.name!r} cannot play {self.rate} Hz mono ({err}); pick another "
                             "with --speaker (see `animaface audio devices`)") from None

    def heard_log(self) -> tuple[np.ndarray, np.ndarray]:
        """The log `heard_at` reads: sample indices and the monotonic times they were heard."""
        with self._lock:
            heard = list(self._heard)
        return (np.array([i for i, _ in heard], np.float64), np.array([t for _, t in heard], np.float64))

    def heard_at(self, index: int) -> float | None:
        """The monotonic time sample `index` (counted over everything written) was heard, or None."""
        with self._lock:
            heard = list(self._heard)
        lo, hi = 0, len(heard)
        while lo < hi:
            mid = (lo + hi) // 2
            if heard[mid][0] <= index:
                lo = mid + 1
            else:
                hi = mid
        if lo == 0:
            return None
        i0, t0 = heard[lo - 1]
        return t0 + (index - i0) / self.rate

