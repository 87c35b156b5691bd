"""Live sound in: a ring buffer the producers only copy into, and the producers themselves — a
PortAudio capture device, raw PCM on stdin, a file played as if spoken now, or the Python API.

Every producer hands the ring samples *as they happen*: each write is stamped with its arrival
time (`time.monotonic()`), which the latency figures and the speaker delay are measured from. A
producer that can give sound faster than real time (a file, a TTS piping raw PCM, ALSA's `null`
or `file` capture devices, which have no clock of their own and deliver millions of samples a
second) is held to real time by a `Pacer`: sound that arrives early waits, sound that arrives
late (a gap) restarts the timeline and is counted as an underflow. A ring that fills (the
reader fell behind) drops its oldest samples and counts an overflow: in live use fresh sound is
worth more than old sound.

A capture device that stops delivering (unplugged, or stalled) is noticed by `DeviceInput.check`
(called by the engine's worker): the stream is given up (closed in the background: PortAudio's
ALSA abort waits for a blocked read) and reopened once the device delivers again.
"""

from __future__ import annotations

import logging
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from fractions import Fraction
from pathlib import Path
from typing import Any, BinaryIO, Literal

import numpy as np

from animaface.controller.errors import AnimafaceError

log = logging.getLogger(__name__)

PcmFormat = Literal["s16", "f32"]
RING_S = 2.0
"""Seconds of sound the ring holds; more than that unread is an overflow (the oldest go)."""
AHEAD_S = 0.05
"""How far ahead of real time a paced producer may hand sound in before it is held back."""
GAP_S = 0.1
"""A producer this far behind its timeline has had a gap (an underflow): the timeline restarts."""
STALL_S = 0.5
"""A capture device that has not called back for this long is taken as lost."""
STOP_WAIT_S = 2.0
"""How long stopping waits for a delivering capture stream to end itself at its next block."""
RETRY_S = 0.5
"""How often a lost capture device is tried again."""

Notify = Callable[[str], None]


def as_mono_float(chunk: np.ndarray | bytes, fmt: PcmFormat | None = None) -> np.ndarray:
    """Any block a user has — int16 or float32, mono or (frames, channels), or raw bytes in `fmt` —
    as mono float32 in [-1, 1]."""
    if isinstance(chunk, (bytes, bytearray, memoryview)):
        if fmt is None:
            raise AnimafaceError("raw bytes need a sample format: s16 or f32")
        x = np.frombuffer(chunk, dtype="<i2" if fmt == "s16" else "<f4")
    else:
        x = np.asarray(chunk)
    if x.dtype.kind in "iu":
        scale = float(2 ** (8 * x.dtype.itemsize - 1))
        y = x.astype(np.float32) / scale if x.dtype.kind == "i" else (x.astype(np.float32) - scale) / scale
    elif x.dtype.kind == "f":
        y = x.astype(np.float32, copy=False)
    else:
        raise AnimafaceError(f"sound samples must be integers or floats, not {x.dtype}")
    if y.ndim == 2:
        y = y.mean(axis=1, dtype=np.float32)
    elif y.ndim != 1:
        raise AnimafaceError(f"sound must be mono samples or (frames, channels), not shape {y.shape}")
    y = np.nan_to_num(y, nan=0.0, posinf=1.0, neginf=-1.0)
    return np.clip(y, -1.0, 1.0)


class Ring:
    """Mono float32 samples at `rate`, written by one producer, read by one worker.

    Each write is stamped with its arrival time, so `arrival(i)` can say when sample i (counted
    from the first ever written) came in: the write's time, less the samples after it in that
    write at the nominal rate (a producer hands in sound as it happens)."""

    def __init__(self, rate: int, seconds: float = RING_S) -> None:
        self.rate = int(rate)
        self._buf = np.zeros(max(1, int(seconds * rate)), np.float32)
        self._cond = threading.Condition()
        self.written = 0  # samples ever written
        self.read_pos = 0  # samples ever read or dropped
        self.overflows = 0  # writes that found the ring full
        self.dropped = 0  # samples dropped by those
        self._log: deque[tuple[int, float]] = deque(maxlen=8192)  # (end index of a write, its time)

    def write(self, x: np.ndarray, t: float | None = None) -> None:
        """Copy `x` in (the producer's only work); a full ring drops its oldest samples."""
        n = int(x.size)
        if n == 0:
            return
        cap = self._buf.size
        now = time.monotonic() if t is None else t
        with self._cond:
            if n > cap:  # more than the ring holds: only the newest fit
                self.overflows += 1
                self.dropped += n - cap
                self.written += n - cap
                x, n = x[-cap:], cap
            over = self.written + n - self.read_pos - cap
            if over > 0:
                self.overflows += int(n <= cap)
                self.dropped += over
                self.read_pos += over
            i = self.written % cap
            k = min(n, cap - i)
            self._buf[i:i + k] = x[:k]
            if k < n:
                self._buf[:n - k] = x[k:]
            self.written += n
            self._log.append((self.written, now))
            self._cond.notify()

    def read(self) -> tuple[np.ndarray, int]:
        """Every unread sample (a copy) and the index of the first."""
        with self._cond:
            start, n = self.read_pos, self.written - self.read_pos
            cap = self._buf.size
            i = start % cap
            k = min(n, cap - i)
            out = np.concatenate([self._buf[i:i + k], self._buf[:n - k]]) if k < n else self._buf[i:i + n].copy()
            self.read_pos += n
            return out, start

    def wait(self, timeout_s: float) -> bool:
        """Until there is something to read (True) or `timeout_s` passed (False)."""
        with self._cond:
            if self.written == self.read_pos:
                self._cond.wait(timeout_s)
            return self.written > self.read_pos

    def wake(self) -> None:
        """Wake a waiting reader (to stop it)."""
        with self._cond:
            self._cond.notify_all()

    def arrival(self, index: int) -> float | None:
        """When sample `index` arrived (monotonic seconds), or None if it is too old to know or not in."""
        with self._cond:
            entries = list(self._log)
        lo, hi = 0, len(entries)
        while lo < hi:  # the first write whose end is past `index`
            mid = (lo + hi) // 2
            if entries[mid][0] > index:
                hi = mid
            else:
                lo = mid + 1
        if lo == len(entries):
            return None
        end, t = entries[lo]
        return t - (end - 1 - index) / self.rate


class Pacer:
    """Holds a producer to real time: `hold(n)` before handing in the next `n` samples sleeps until
    they are due (less `ahead_s`); a producer that fell `GAP_S` behind restarts the timeline (an
    underflow, counted)."""

    def __init__(self, rate: int, ahead_s: float = AHEAD_S, sleep: Callable[[float], object] = time.sleep) -> None:
        self.rate = int(rate)
        self.ahead_s = ahead_s
        self.sleep = sleep
        self.t0: float | None = None
        self.n = 0  # samples handed in since t0
        self.underflows = 0
        self.held = 0  # times a producer was early and waited

    def hold(self, n: int) -> float:
        """Wait until `n` more samples are due; returns their arrival time (now, after the wait)."""
        now = time.monotonic()
        if self.t0 is None:
            self.t0, self.n = now, 0
        elif now - (self.t0 + self.n / self.rate) > GAP_S:
            self.underflows += 1
            self.t0, self.n = now, 0
        due = self.t0 + (self.n + n) / self.rate - self.ahead_s
        if due > now:
            self.held += 1
            self.sleep(due - now)
            now = time.monotonic()
        self.n += n
        return now


class StreamResampler:
    """Polyphase resampling from `rate_in` to `rate_out`, block by block, with the filter of
    scipy's `resample_poly` (Kaiser-windowed sinc, 10 zero crossings each side) but holding back
    only the filter's half-length (under 1 ms of sound), not a block: made for live sound."""

    def __init__(self, rate_in: int, rate_out: int) -> None:
        r = Fraction(int(rate_out), int(rate_in)).limit_denominator(1000)
        self.up, self.down = r.numerator, r.denominator
        self.identity = self.up == self.down
        if self.identity:
            return
        from scipy.signal import firwin  # slow to import: only when there is something to resample

        half = 10 * max(self.up, self.down)
        h = firwin(2 * half + 1, 1.0 / max(self.up, self.down), window=("kaiser", 5.0)) * self.up
        self.center = half
        taps = -(-h.size // self.up)
        padded = np.zeros(taps * self.up)
        padded[:h.size] = h
        self.phases = padded.reshape(taps, self.up).T.copy()  # phases[φ][k] = h[φ + k·up]
        self.taps = taps
        self.buf = np.zeros(0, np.float64)  # the inputs later outputs can still reach
        self.buf_start = 0  # absolute input index of buf[0]
        self.done = 0  # outputs given

    def feed(self, x: np.ndarray) -> np.ndarray:
        """The outputs the new samples complete (float32)."""
        if self.identity:
            return np.asarray(x, np.float32)
        self.buf = np.concatenate([self.buf, np.asarray(x, np.float64)])
        seen = self.buf_start + self.buf.size
        # output m is y[m] = Σ_k x[n0 − k]·h[φ + k·up], n0, φ = divmod(m·down + center, up): it needs
        # inputs up to n0, so the last one ready has n0 = seen − 1
        last = ((seen - 1) * self.up + self.up - 1 - self.center) // self.down
        m = np.arange(self.done, last + 1)
        if m.size == 0:
            return np.zeros(0, np.float32)
        n0, phase = np.divmod(m * self.down + self.center, self.up)
        absolute = n0[:, None] - np.arange(self.taps)[None, :]
        rel = np.clip(absolute - self.buf_start, 0, self.buf.size - 1)
        vals = np.where(absolute >= 0, self.buf[rel], 0.0)  # zeros before the first sample
        y = np.einsum("ij,ij->i", vals, self.phases[phase])
        self.done = int(last + 1)
        keep_from = max(0, (self.done * self.down + self.center) // self.up - self.taps + 1)
        if keep_from > self.buf_start:
            self.buf = self.buf[keep_from - self.buf_start:]
            self.buf_start = keep_from
        return y.astype(np.float32)


# --- the producers ---------------------------------------------------------------------------------

class Source:
    """A producer of live sound into a Ring; `start()` returns once it runs, `stop()` ends it."""

    rate: int
    name: str = "input"

    def __init__(self) -> None:
        self.ring: Ring | None = None
        self.notify: Notify = log.warning
        self.ended = threading.Event()  # the sound is over (end of file or stdin)
        self.lost = 0  # times the input went away

    @property
    def underflows(self) -> int:
        return 0

    @property
    def overflows(self) -> int:
        return 0

    def start(self, ring: Ring) -> None:
        raise NotImplementedError

    def check(self) -> None:
        """Called now and then by the worker: notice a lost device, reopen it (no-op by default)."""

    def stop(self) -> None:
        raise NotImplementedError


class _ThreadSource(Source):
    """A producer in its own thread, paced to real time."""

    def __init__(self, rate: int, ahead_s: float = 0.0) -> None:
        super().__init__()
        self.rate = int(rate)
        self.pacer = Pacer(self.rate, ahead_s)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None

    @property
    def underflows(self) -> int:
        return self.pacer.underflows

    def start(self, ring: Ring) -> None:
        self.ring = ring
        self._thread = threading.Thread(target=self._guarded, name=f"animaface-{self.name}", daemon=True)
        self._thread.start()

    def _guarded(self) -> None:
        try:
            self._produce()
        except Exception as err:  # a user error (unreadable file): the engine reports it
            self.error = err
        finally:
            self.ended.set()
            if self.ring is not None:
                self.ring.wake()

    def _produce(self) -> None:
        raise NotImplementedError

    def _hand_in(self, x: np.ndarray) -> None:
        """Hand `x` in as it happens, in hops of 10 ms (so a big block is not one late burst)."""
        assert self.ring is not None
        step = max(1, self.rate // 100)
        for i in range(0, x.size, step):
            if self._stop.is_set():
                return
            part = x[i:i + step]
            t = self.pacer.hold(part.size)
            self.ring.write(part, t)

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=1.0)


class FileInput(_ThreadSource):
    """A sound file handed in at real time, as if it were being spoken now (16 kHz, `iter_audio`)."""

    def __init__(self, path: str | Path, then_silence_s: float = 0.0) -> None:
        from animaface.controller.audio import SAMPLE_RATE, iter_audio

        super().__init__(SAMPLE_RATE)
        self.path = Path(path)
        self.name = self.path.name
        self._blocks = iter_audio(self.path, block_s=1.0)
        self._first = next(self._blocks)  # a file that cannot be read is an error now, not later
        self.then_silence_s = then_silence_s

    def _produce(self) -> None:
        self._hand_in(self._first)
        for block in self._blocks:
            if self._stop.is_set():
                return
            self._hand_in(block)
        if self.then_silence_s > 0:
            self._hand_in(np.zeros(int(self.then_silence_s * self.rate), np.float32))


class SamplesInput(_ThreadSource):
    """Samples already in memory handed in at real time, `repeat` times with `gap_s` of silence
    between (a benchmark's long run from a short real recording)."""

    def __init__(self, samples: np.ndarray, rate: int, *, name: str = "samples", repeat: int = 1,
                 gap_s: float = 0.0) -> None:
        super().__init__(rate)
        self.samples = as_mono_float(samples)
        self.name = name
        self.repeat = max(1, int(repeat))
        self.gap = np.zeros(int(gap_s * self.rate), np.float32)

    def _produce(self) -> None:
        for _ in range(self.repeat):
            if self._stop.is_set():
                return
            self._hand_in(self.samples)
            self._hand_in(self.gap)


class StdinInput(_ThreadSource):
    """Raw PCM (mono, `fmt` s16 little-endian or f32) read from a pipe at `rate`, paced to real time:
    a TTS that writes faster than it speaks is held back (the pipe fills and waits)."""

    def __init__(self, rate: int, fmt: PcmFormat = "s16", stream: BinaryIO | None = None) -> None:
        if not 4000 <= int(rate) <= 192_000:
            raise AnimafaceError(f"--rate {rate}: give the PCM's sample rate in Hz, 4000..192000")
        super().__init__(rate, AHEAD_S)
        self.fmt: PcmFormat = fmt
        self.stream = stream if stream is not None else sys.stdin.buffer
        self.name = "stdin"

    def _produce(self) -> None:
        width = 2 if self.fmt == "s16" else 4
        chunk = width * max(1, self.rate // 100)
        rest = b""
        while not self._stop.is_set():
            data = self.stream.read1(chunk) if hasattr(self.stream, "read1") else self.stream.read(chunk)
            if not data:
                return
            data = rest + data
            usable = len(data) // width * width
            rest = data[usable:]
            if usable:
                self._hand_in(as_mono_float(data[:usable], self.fmt))


class PushInput(Source):
    """The Python API's producer: `push()` hands blocks in from the caller's thread, converted to
    the ring's rate and paced to real time (pushing faster than real time blocks the caller)."""

    def __init__(self, rate: int) -> None:
        super().__init__()
        self.rate = int(rate)
        self.name = "push"
        self.pacer = Pacer(self.rate)
        self._resamplers: dict[int, StreamResampler] = {}
        self._lock = threading.Lock()

    @property
    def underflows(self) -> int:
        return self.pacer.underflows

    def start(self, ring: Ring) -> None:
        self.ring = ring

    def push(self, chunk: np.ndarray | bytes, rate: int, fmt: PcmFormat | None = None) -> None:
        """Hand `chunk` (any size; int16 or float32, mono or (frames, channels)) at `rate` in."""
        if not 4000 <= int(rate) <= 192_000:
            raise AnimafaceError(f"rate {rate}: give the sound's sample rate in Hz, 4000..192000")
        x = as_mono_float(chunk, fmt)
        with self._lock:
            if int(rate) != self.rate:
                r = self._resamplers.setdefault(int(rate), StreamResampler(int(rate), self.rate))
                x = r.feed(x)
            assert self.ring is not None, "start() first"
            step = max(1, self.rate // 100)
            for i in range(0, x.size, step):
                part = x[i:i + step]
                self.ring.write(part, self.pacer.hold(part.size))

    def stop(self) -> None:
        self.ended.set()


class DeviceInput(Source):
    """A PortAudio capture device through sounddevice; its callback only copies into the ring
    (held to real time when the device has no clock of its own, like ALSA's null and file PCMs)."""

    def __init__(self, spec: str | int | None = None, rate: int | None = None, blocksize: int | None = None) -> None:
        from animaface.controller.sound import find_device

        super().__init__()
        self.device = find_device(spec, "input")
        self.name = self.device.name
        self.rate = int(rate or self.device.default_rate or 16_000)
        self.blocksize = int(blocksize if blocksize is not None else max(1, self.rate // 100))  # 10 ms
        self._stream = None
        self._retiring: list[Any] = []  # given-up streams, closed once their callback has ended them
        self._pa = threading.Lock()  # PortAudio's open/close are not thread-safe: one call at a time
        self._cb_overflows = 0
        self.held_back = 0
        self._t_first: float | None = None
        self._n = 0
        self._last_cb = 0.0
        self._opened_at = 0.0
        self._delivering = False
        self._next_try = 0.0
        self._stopped = False

    @property
    def overflows(self) -> int:
        return self._cb_overflows

    def _callback(self, indata: np.ndarray, frames: int, when: object, status: object) -> None:
        if status.input_overflow:  # type: ignore[attr-defined]
            self._cb_overflows += 1
        now = time.monotonic()
        if self._t_first is None:
            self._t_first, self._n = now, 0
        due = self._t_first + (self._n + frames) / self.rate
        if self.held_back or due - now > max(AHEAD_S, 3 * frames / self.rate):  # no clock of its own
            self.held_back += 1
            if due > now:
                time.sleep(due - now)
            now = time.monotonic()
        elif now - due > GAP_S:  # the device paused: restart the timeline
            self._t_first, self._n = now - frames / self.rate, 0
        self._n += frames
        self._last_cb = now
        assert self.ring is not None
        self.ring.write(indata[:, 0].astype(np.float32) / 32768.0, now)

    def _open(self) -> None:
        from animaface.controller.sound import SoundError, portaudio

        sd = portaudio()
        self._t_first = None
        try:
            # int16: every capture device has it, and a raw file served as a device (ALSA's file PCM)
            # is read in the format the stream asks for
            retired = threading.Event()
            called = [time.monotonic()]  # this stream's last callback (stopping waits only for a live one)

            def callback(indata: np.ndarray, frames: int, when: object, status: object) -> None:
                called[0] = time.monotonic()
                if retired.is_set():  # given up: end the stream from its own thread (see _give_up)
                    raise sd.CallbackAbort
                self._callback(indata, frames, when, status)

            stream = sd.InputStream(device=self.device.index, samplerate=self.rate, channels=1, dtype="int16",
                                    blocksize=self.blocksize, latency="low", callback=callback)
            stream.start()
            stream.retired, stream.called = retired, called
        except sd.PortAudioError as err:
            raise SoundError(f"input {self.name!r} cannot record {self.rate} Hz mono ({err}); pick another with "
                             "--input (see `animaface audio devices`) or give --input-rate") from None
        self._stream = stream
        self._opened_at = self._last_cb = time.monotonic()
        self._delivering = False

    def start(self, ring: Ring) -> None:
        self.ring = ring
        with self._pa:
            self._open()

    def check(self) -> None:
        """Notice a device that stopped (unplugged: the stream ends or goes quiet) and reopen it."""
        with self._pa:
            if self._stopped:
                return
            self._reap()
            now = time.monotonic()
            stream = self._stream
            if stream is not None:
                if self._last_cb > self._opened_at and not self._delivering:
                    self._delivering = True
                    if self.lost:
                        self.notify(f"input {self.name!r} is back")
                if stream.active and now - self._last_cb < STALL_S:
                    return
                self._give_up(stream)
                if self._delivering:
                    self.lost += 1
                    self.notify(f"input {self.name!r} stopped (unplugged?): the mouth goes to neutral; "
                                "it is reopened when it is back")
                self._next_try = now + RETRY_S
                return
            if now < self._next_try:
                return
            self._next_try = now + RETRY_S
            try:
                self._open()
            except AnimafaceError as err:
                log.debug("reopening %s: %s", self.name, err)

    def _give_up(self, stream: Any) -> None:
        """Let a stream go without waiting for it. It is never aborted from here: PortAudio's ALSA
        abort cancels the capture thread, which — were the device to deliver again at that moment —
        may be inside our Python callback (a crash). Instead its callback ends the stream at its next
        block (CallbackAbort) and `_reap` closes it once inactive; a device that never delivers again
        keeps its stalled stream (its thread waits in the driver, not in Python) until exit."""
        self._stream = None
        stream.retired.set()
        self._retiring.append(stream)

    def _reap(self) -> None:
        """Close the given-up streams that have ended (under `_pa`, as every PortAudio call here is:
        an open in one thread beside a close in another corrupted PortAudio's list of streams)."""
        for stream in list(self._retiring):
            try:
                if stream.active:
                    continue
                stream.close()
            except Exception as err:  # a device gone for good may fail to close: nothing left to do
                log.debug("closing %s: %s", self.name, err)
            self._retiring.remove(stream)

    def stop(self) -> None:
        with self._pa:
            self._stopped = True
            if self._stream is not None:
                self._give_up(self._stream)
        deadline = time.monotonic() + STOP_WAIT_S  # a delivering stream ends itself at its next block
        while True:
            with self._pa:
                self._reap()
                now = time.monotonic()
                if now > deadline or not any(now - st.called[0] < STALL_S for st in self._retiring):
                    break
            time.sleep(0.01)
        if self._retiring:
            log.debug("%s: %d stalled stream(s) left to PortAudio's exit", self.name, len(self._retiring))
