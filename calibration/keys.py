"""Keys from a plain terminal: one keypress at a time, arrows and page keys decoded, no echo.

On a tty the reader puts the terminal in cbreak mode (no line buffering, no echo, Ctrl-C still
interrupts) and restores it on exit, whatever happens. Without a tty (input piped in, a script)
it reads lines instead: an empty line is Enter, otherwise each word is a key name ("up",
"right", "enter", "q"), so an interactive screen can also be driven from a file.
"""

from __future__ import annotations

import os
import select
import signal
import sys
import termios
import tty
from collections import deque
from types import TracebackType
from typing import IO, Self

from animaface.controller.stopping import Stopped

ESCAPES: dict[bytes, str] = {
    b"\x1b[A": "up", b"\x1b[B": "down", b"\x1b[C": "right", b"\x1b[D": "left",
    b"\x1bOA": "up", b"\x1bOB": "down", b"\x1bOC": "right", b"\x1bOD": "left",
    b"\x1b[5~": "pgup", b"\x1b[6~": "pgdn", b"\x1b[H": "home", b"\x1b[F": "end",
    b"\x1b[1~": "home", b"\x1b[4~": "end", b"\x1b[Z": "shift-tab",
}
SINGLE: dict[bytes, str] = {b"\r": "enter", b"\n": "enter", b"\t": "tab", b"\x7f": "backspace",
                            b"\x08": "backspace", b" ": "space"}


def decode(data: bytes) -> list[str]:
    """Bytes typed at a terminal → key names (arrows etc.) and characters."""
    keys: list[str] = []
    i = 0
    while i < len(data):
        if data[i:i + 1] == b"\x1b":
            for seq, name in ESCAPES.items():
                if data.startswith(seq, i):
                    keys.append(name)
                    i += len(seq)
                    break
            else:
                keys.append("esc")
                i += 1
                if data[i:i + 1] == b"[":  # an unknown CSI sequence: skip to its final byte
                    i += 1
                    while i < len(data) and not 0x40 <= data[i] <= 0x7E:
                        i += 1
                    i += 1
            continue
        ch = data[i:i + 1]
        if ch in SINGLE:
            keys.append(SINGLE[ch])
            if ch == b"\r" and data[i + 1:i + 2] == b"\n":
                i += 1
        elif ch == b"\x03":
            raise Stopped(signal.SIGINT)  # raw mode: Ctrl-C is a key, not a signal; stop as for one
        elif ch == b"\x04":
            keys.append("eof")
        else:
            # one UTF-8 character
            n = 1
            while i + n < len(data) and (data[i + n] & 0xC0) == 0x80:
                n += 1
            keys.append(data[i:i + n].decode("utf-8", "replace"))
            i += n - 1
        i += 1
    return keys


class KeyReader:
    """Context manager: `read(timeout)` returns the next key name, or None when none came in time."""

    def __init__(self, stream: IO[str] | None = None) -> None:
        self.stream = stream if stream is not None else sys.stdin
        self.fd = self.stream.fileno()
        self.tty = os.isatty(self.fd)
        self._saved: list | None = None
        self._pending: deque[str] = deque()
        self.closed = False  # the input ended (EOF)

    def __enter__(self) -> Self:
        if self.tty:
            self._saved = termios.tcgetattr(self.fd)
            tty.setcbreak(self.fd, termios.TCSANOW)
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if self._saved is not None:
            termios.tcsetattr(self.fd, termios.TCSADRAIN, self._saved)
            self._saved = None

    def read(self, timeout_s: float | None = None) -> str | None:
        """The next key, waiting at most `timeout_s` (None: forever)."""
        if self._pending:
            return self._pending.popleft()
        if self.closed:
            return "eof"
        ready, _, _ = select.select([self.fd], [], [], timeout_s)
        if not ready:
            return None
        if self.tty:
            data = os.read(self.fd, 64)
            if not data:
                self.closed = True
                return "eof"
            self._pending.extend(decode(data))
        else:
            line = self.stream.readline()
            if not line:
                self.closed = True
                return "eof"
            words = line.split()
            self._pending.extend(words if words else ["enter"])
        return self._pending.popleft() if self._pending else None

