"""Head profile files that survive crashes: atomic writes, a backup of the previous version.

A profile is written to a temporary file in the same folder, flushed and fsync'ed, then renamed
over the old one (rename is atomic on POSIX and Windows), and the folder is fsync'ed so the
rename itself is durable. A crash at any moment leaves either the old file or the new one,
never half of either. Before the rename, the previous version is kept as `NAME.yaml.bak`
(itself written the same way). What is written is validated first by reading it back, so a
profile on disk always loads.
"""

from __future__ import annotations

import contextlib
import logging
import os
import tempfile
from datetime import datetime, timezone
from pathlib import Path

import yaml

from animaface.controller.profile import HeadProfile, dump_profile, load_profile, parse_profile
from animaface.controller.errors import ProfileError
from animaface.controller.files import sync_folder

log = logging.getLogger(__name__)

BACKUP_SUFFIX = ".bak"
TEMP_SUFFIX = ".tmp"


def backup_path(path: Path) -> Path:
    """Where the previous version of `path` is kept."""
    return path.with_name(path.name + BACKUP_SUFFIX)


def atomic_write(path: Path, data: bytes) -> None:
    """Replace `path` by `data` so that a crash leaves the old content or the new, nothing else."""
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    folder.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{path.name}.", suffix=TEMP_SUFFIX)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        with contextlib.suppress(OSError):
            if path.exists():
                os.chmod(tmp, path.stat().st_mode & 0o7777)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    sync_folder(folder)


def stale_temps(path: Path) -> list[Path]:
    """Temporary files a crashed write of `path` left behind (harmless; removed on the next save)."""
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    return sorted(folder.glob(f".{path.name}.*{TEMP_SUFFIX}"))


def save_profile(profile: HeadProfile, path: Path | str, *, backup: bool = True, note: str = "") -> Path:
    """Write `profile` to `path` atomically, keeping the previous file as `path.bak`.

    The YAML is parsed and validated again before anything on disk changes, so a profile file
    that save_profile wrote always loads. `note` becomes a comment line at the top.
    """
    path = Path(path)
    text = dump_profile(profile)
    again = parse_profile(yaml.safe_load(text), str(path))
    if again != profile:
        raise ProfileError(f"{path}: the profile does not survive a YAML round trip; not written")
    stamp = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    header = f"# head profile written by animaface calibrate ({stamp}){': ' + note if note else ''}\n"
    for old in stale_temps(path):
        with contextlib.suppress(OSError):
            old.unlink()
    if backup and path.exists():
        atomic_write(backup_path(path), path.read_bytes())
    atomic_write(path, (header + text).encode("utf-8"))
    log.info("wrote %s%s", path, f" (previous version in {backup_path(path).name})" if backup else "")
    return path


def read_profile(path: Path | str) -> HeadProfile:
    """Load and validate a profile (schema version included); a broken file names its backup."""
    try:
        return load_profile(path)
    except ProfileError as err:
        bak = backup_path(Path(path))
        hint = f"\n{path}: the previous version is in {bak}; copy it back if this file is damaged" if bak.exists() else ""
        raise ProfileError(f"{err}{hint}") from None
