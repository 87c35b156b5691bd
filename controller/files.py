"""Outputs written safely: whole or not at all, never over an input, with one-line errors.

Every file a command writes goes through `output_file`: the data goes to a temporary file beside
the target (same folder, so the final rename is atomic), which is checked (by the caller's
`check`, e.g. an MP4's structure), flushed to disk and only then renamed over the target. A
failure or a stop at any moment leaves the previous file as it was and no temporary behind.
Disk full, permission denied, a folder given as a file, or an output that is one of the
command's inputs are `OutputError`s naming the path and the fix.
"""

from __future__ import annotations

import errno
import os
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path

from animaface.controller.errors import OutputError

_FIXES = {
    errno.ENOSPC: "the disk is full; free some space or write to another disk",
    errno.EDQUOT: "the disk quota is used up; free some space or write elsewhere",
    errno.EACCES: "permission denied; write to a folder you own",
    errno.EPERM: "permission denied; write to a folder you own",
    errno.EROFS: "the file system is read-only; write elsewhere",
    errno.EISDIR: "it is a folder; give a file name",
    errno.ENOTDIR: "a part of the path is a file, not a folder; check the path",
    errno.ENAMETOOLONG: "the name is too long; choose a shorter one",
}


def describe(path: Path, err: OSError) -> str:
    """`path: what went wrong; what to do` for an OSError while writing `path`."""
    fix = _FIXES.get(err.errno or 0, f"{err.strerror or err}; check the path and the disk")
    return f"{path}: cannot write ({fix})"


def check_output(path: str | Path, inputs: Iterable[str | Path | None] = ()) -> Path:
    """Refuse an output path that is a folder or the same file as one of `inputs`."""
    target = Path(path)
    if target.is_dir():
        raise OutputError(f"{target}: is a folder; give a file name to write")
    for src in inputs:
        if src is None:
            continue
        s = Path(src)
        same = (target.exists() and s.exists() and os.path.samefile(target, s)) or target.resolve() == s.resolve()
        if same:
            raise OutputError(f"{target}: is also an input of this command; write the output to another file")
    return target


@contextmanager
def output_file(path: str | Path, *, inputs: Iterable[str | Path | None] = (),
                check: Callable[[Path], None] | None = None) -> Iterator[Path]:
    """A temporary path to write the output to; renamed to `path` when the block ends without error
    (and `check(temporary)` passes). The temporary keeps the target's suffix (ffmpeg and soundfile
    choose the format by it). Parent folders are made as needed."""
    target = check_output(path, inputs)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise OutputError(describe(target.parent, err)) from None
    tmp = target.with_name(f".{target.stem}-{os.urandom(4).hex()}.partial{target.suffix}")
    try:
        yield tmp
        if not tmp.exists():
            raise OutputError(f"{target}: nothing was written")
        if check is not None:
            check(tmp)
        with tmp.open("rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, target)
        sync_folder(target.parent)
    except OSError as err:
        raise OutputError(describe(target, err)) from None
    finally:
        try:
            tmp.unlink()
        except FileNotFoundError:
            pass
        except OSError:
            pass


def sync_folder(folder: Path) -> None:
    """Make the rename durable (no-op where a folder cannot be opened)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
