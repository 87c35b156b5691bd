"""Real PortAudio without a sound card: ALSA devices made of plugins, for tests (no mocks).

`alsa_config(folder, mic_samples=..., rate=...)` writes an ALSA configuration with

* `animaface_null` — a `null` PCM: plays anything (infinitely fast: it has no clock) and records
  silence;
* `animaface_mic` (when `mic_samples` is given) — a `file` PCM whose capture side reads exactly
  those samples (raw s16 little-endian mono in `mic.raw`; open it at `rate`, 1 channel), then
  silence once they run out. It has no clock either: the input code holds it to real time;
* `animaface_fifo_mic` (when `fifo=True`) — a `file` PCM reading a named pipe (`mic.fifo`): it
  delivers only what the test writes into the pipe and stalls when the test stops — a microphone
  that is unplugged and plugged back (`FifoMic` drives it),

and returns the environment that selects it (`ALSA_CONFIG_PATH`). Give that env to a subprocess
(the most robust: sounddevice reads the configuration when PortAudio starts), or call `use(env)`
to apply it in this process (sets os.environ and restarts PortAudio; streams open then are closed).
"""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

import numpy as np

NULL = "animaface_null"
MIC = "animaface_mic"
FIFO_MIC = "animaface_fifo_mic"
SYSTEM_CONF = "/usr/share/alsa/alsa.conf"


def _s16(samples: np.ndarray) -> np.ndarray:
    x = np.asarray(samples)
    if x.dtype.kind == "f":
        return np.round(np.clip(x, -1.0, 1.0) * 32767.0).astype("<i2")
    return x.astype("<i2")


def alsa_config(folder: Path, mic_samples: np.ndarray | None = None, rate: int = 16_000, *,
                fifo: bool = False) -> dict[str, str]:
    """Write `folder/asound.conf` (and `mic.raw`, `mic.fifo`); the env to use it (os.environ + ALSA_CONFIG_PATH).

    `mic_samples`: float in [-1, 1] or int16; `rate` is only the rate the samples are meant at (a
    `file` PCM records whatever rate it is opened at: open it at `rate`)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    conf = [f'pcm.{NULL} {{\n  type null\n  hint {{ show on description "animaface test output (null)" }}\n}}\n']
    if mic_samples is not None:
        raw = folder / "mic.raw"
        _s16(mic_samples).tofile(raw)
        conf.append(_file_pcm(MIC, raw, f"animaface test microphone ({rate} Hz recording)"))
    if fifo:
        pipe = folder / "mic.fifo"
        if not pipe.exists():
            os.mkfifo(pipe)
        conf.append(_file_pcm(FIFO_MIC, pipe, "animaface test microphone (a pipe)"))
    path = folder / "asound.conf"
    path.write_text("\n".join(conf))
    env = dict(os.environ)
    env["ALSA_CONFIG_PATH"] = f"{SYSTEM_CONF}:{path}"
    return env


def _file_pcm(name: str, infile: Path, description: str) -> str:
    return (f'pcm.{name} {{\n  type file\n  slave.pcm "null"\n  file "/dev/null"\n  infile "{infile}"\n'
            f'  format "raw"\n  hint {{ show on description "{description}" }}\n}}\n')


def use(env: dict[str, str]) -> None:
    """Apply `env`'s ALSA configuration in this process: PortAudio restarts and lists its devices."""
    os.environ["ALSA_CONFIG_PATH"] = env["ALSA_CONFIG_PATH"]
    import sounddevice as sd

    sd._terminate()  # noqa: SLF001 - sounddevice's own way to re-read the host's devices
    sd._initialize()  # noqa: SLF001


class FifoMic:
    """The writer of `animaface_fifo_mic`'s pipe: `play(samples)` feeds it (blocking as the pipe
    fills), `unplug()` stops feeding (the device stalls), `play` again plugs it back.

    The pipe is held open read-write, so opening the device never blocks and reads wait for data
    (never end of file) while nothing is written."""

    def __init__(self, folder: Path) -> None:
        self.path = Path(folder) / "mic.fifo"
        self.fd = os.open(self.path, os.O_RDWR)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def play(self, samples: np.ndarray, loop: bool = True) -> None:
        """Feed `samples` (again and again while `loop`) from a thread, until `unplug()`."""
        self.unplug()
        data = _s16(samples).tobytes()
        self._stop = threading.Event()
        stop = self._stop

        def feed() -> None:
            while not stop.is_set():
                for i in range(0, len(data), 3200):
                    if stop.is_set():
                        return
                    try:
                        os.write(self.fd, data[i:i + 3200])
                    except OSError:
                        return
                if not loop:
                    return

        self._thread = threading.Thread(target=feed, daemon=True)
        self._thread.start()

    def unplug(self) -> None:
        """Stop feeding: once the pipe is drained, the device delivers nothing."""
        self._stop.set()
        if self._thread is not None:
            os.set_blocking(self.fd, False)
            self._thread.join(timeout=2.0)
            os.set_blocking(self.fd, True)
            self._thread = None

    def close(self) -> None:
        self.unplug()
        os.close(self.fd)


def wait_for(what: str, done: "callable[[], bool]", timeout_s: float = 60.0) -> None:
    """Until `done()`, failing after `timeout_s` (generous: a busy machine is slow, not wrong)."""
    deadline = time.monotonic() + timeout_s
    while not done():
        assert time.monotonic() < deadline, f"no {what} within {timeout_s:g} s"
        time.sleep(0.02)
