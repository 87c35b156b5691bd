"""Reading and writing blendshape tracks: time-column CSV, Live Link Face CSV, BEAT-style JSON.

Every problem in a file is reported with the file, the row (1-based line for CSV, frame index
for JSON) and the column, because users edit these by hand and in spreadsheets.
"""

from __future__ import annotations

import csv
import json
import math
import re
from pathlib import Path
from typing import Literal

import numpy as np

from animaface.controller.arkit import ARKIT_NAMES, LIVELINK_ROTATIONS, canonical_name, suggest, to_pascal
from animaface.controller.errors import TrackError
from animaface.controller.track import Track

TrackFormat = Literal["csv", "livelink", "json"]
FORMATS: tuple[str, ...] = ("csv", "livelink", "json")

#: Values this far outside [0, 1] are float noise from other tools and are clipped, not refused.
_TOLERANCE = 1e-4
_TIMECODE = re.compile(r"^(\d+):(\d{2}):(\d{2})[:;.](\d+(?:\.\d+)?)$")


def _value(text: str, path: Path, row: int, column: str) -> float:
    """One blendshape weight cell, checked."""
    try:
        v = float(text)
    except ValueError:
        raise TrackError(f"{path}: row {row}, column {column}: {text!r} is not a number") from None
    if not math.isfinite(v):
        raise TrackError(f"{path}: row {row}, column {column}: {text} is not a finite number; "
                         "replace it with a weight in [0, 1]")
    if v < -_TOLERANCE or v > 1 + _TOLERANCE:
        raise TrackError(f"{path}: row {row}, column {column}: {v:g} is outside [0, 1]; "
                         "blendshape weights are fractions (divide percentages by 100)")
    return min(max(v, 0.0), 1.0)


def _channel_columns(header: list[str], path: Path, skip: set[str]) -> list[tuple[int, str]]:
    """(column index, canonical name) for each blendshape column; unknown names are errors."""
    out: list[tuple[int, str]] = []
    seen: dict[str, str] = {}
    for i, raw in enumerate(header):
        name = raw.strip()
        if name in skip:
            continue
        canon = canonical_name(name)
        if canon is None:
            raise TrackError(f"{path}: row 1, column {i + 1} ({name!r}): not an ARKit blendshape "
                             f"name{suggest(name)}; rename or remove the column")
        if canon in seen:
            raise TrackError(f"{path}: row 1, column {i + 1} ({name!r}): blendshape {canon} "
                             f"already given by column {seen[canon]!r}")
        seen[canon] = name
        out.append((i, canon))
    if not out:
        raise TrackError(f"{path}: no blendshape columns; the header needs ARKit names such as jawOpen")
    return out


def _read_rows(path: Path) -> list[list[str]]:
    try:
        with path.open(newline="", encoding="utf-8-sig") as f:
            rows = [r for r in csv.reader(f) if any(c.strip() for c in r)]
    except OSError as err:
        raise TrackError(f"{path}: cannot read track ({err.strerror or err})") from None
    except (UnicodeDecodeError, csv.Error) as err:
        raise TrackError(f"{path}: not a readable CSV text file ({err})") from None
    if len(rows) < 2:
        raise TrackError(f"{path}: a track needs a header row and at least one frame")
    return rows


def _check_width(row: list[str], width: int, path: Path, line: int) -> None:
    if len(row) != width:
        raise TrackError(f"{path}: row {line}: has {len(row)} cells but the header has {width}")


def _check_monotonic(times: list[float], lines: list[int], path: Path, column: str) -> None:
    for k in range(1, len(times)):
        if times[k] <= times[k - 1]:
            raise TrackError(f"{path}: row {lines[k]}, column {column}: time {times[k]:g} does not "
                             f"come after the previous row's {times[k - 1]:g}; sort the rows by time "
                             "and remove duplicates")


def read_csv(path: Path) -> Track:
    """CSV with a `time` column in seconds and ARKit-named columns."""
    rows = _read_rows(path)
    header = [h.strip() for h in rows[0]]
    if "time" not in header:
        raise TrackError(f"{path}: row 1: no 'time' column (seconds); add one, or for a Live Link "
                         "Face export use --format livelink")
    t_col = header.index("time")
    channels = _channel_columns(header, path, {"time"})
    times: list[float] = []
    lines: list[int] = []
    values = np.empty((len(rows) - 1, len(channels)), np.float32)
    for k, row in enumerate(rows[1:]):
        line = k + 2
        _check_width(row, len(header), path, line)
        cell = row[t_col].strip()
        if not cell:
            raise TrackError(f"{path}: row {line}, column time: missing time")
        try:
            t = float(cell)
        except ValueError:
            raise TrackError(f"{path}: row {line}, column time: {cell!r} is not a time in seconds") from None
        if not math.isfinite(t):
            raise TrackError(f"{path}: row {line}, column time: {cell} is not a finite time")
        times.append(t)
        lines.append(line)
        for c, (i, _) in enumerate(channels):
            values[k, c] = _value(row[i], path, line, header[i])
    _check_monotonic(times, lines, path, "time")
    return Track(np.array(times), tuple(n for _, n in channels), values)


def _parse_timecode(text: str, path: Path, line: int) -> tuple[float, float]:
    """HH:MM:SS:FF.fff → (whole seconds, frame number with its fraction)."""
    m = _TIMECODE.match(text.strip())
    if not m:
        raise TrackError(f"{path}: row {line}, column Timecode: {text!r} is not HH:MM:SS:FF.fff")
    h, mi, s, ff = m.groups()
    return int(h) * 3600 + int(mi) * 60 + int(s), float(ff)


def detect_livelink_fps(seconds: list[float], frames: list[float]) -> float:
    """60 or 30: a 60 fps take numbers frames up to 59 and fits more than 30 rows in a second."""
    if max(frames) >= 30.0:
        return 60.0
    per_second: dict[float, int] = {}
    for s in seconds:
        per_second[s] = per_second.get(s, 0) + 1
    return 60.0 if max(per_second.values()) > 31 else 30.0


def read_livelink(path: Path, fps: float | None = None) -> Track:
    """Live Link Face CSV: Timecode, BlendShapeCount, PascalCase blendshapes, head/eye rotations.

    Columns are matched by name, never by position. `fps` (60 or 30) is detected when not given.
    """
    rows = _read_rows(path)
    header = [h.strip() for h in rows[0]]
    if "Timecode" not in header:
        raise TrackError(f"{path}: row 1: no 'Timecode' column, so this is not a Live Link Face CSV; "
                         "for a CSV with a 'time' column use --format csv")
    tc_col = header.index("Timecode")
    channels = _channel_columns(header, path, {"Timecode", "BlendShapeCount", *LIVELINK_ROTATIONS})
    seconds: list[float] = []
    frames: list[float] = []
    lines: list[int] = []
    values = np.empty((len(rows) - 1, len(channels)), np.float32)
    for k, row in enumerate(rows[1:]):
        line = k + 2
        _check_width(row, len(header), path, line)
        s, ff = _parse_timecode(row[tc_col], path, line)
        seconds.append(s)
        frames.append(ff)
        lines.append(line)
        for c, (i, _) in enumerate(channels):
            values[k, c] = _value(row[i], path, line, header[i])
    rate = fps if fps is not None else detect_livelink_fps(seconds, frames)
    for line, ff in zip(lines, frames):
        if ff >= rate:
            raise TrackError(f"{path}: row {line}, column Timecode: frame {ff:g} does not exist at "
                             f"{rate:g} fps; pass the take's frame rate with --fps")
    times = [s + ff / rate for s, ff in zip(seconds, frames)]
    _check_monotonic(times, lines, path, "Timecode")
    t = np.array(times)
    return Track(t - t[0], tuple(n for _, n in channels), values)


def read_json(path: Path) -> Track:
    """BEAT-style JSON: {"names": [...], "frames": [{"time": s, "weights": [...]}, ...]}."""
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except OSError as err:
        raise TrackError(f"{path}: cannot read track ({err.strerror or err})") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise TrackError(f"{path}: not valid JSON ({err})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("names"), list) or not isinstance(doc.get("frames"), list):
        raise TrackError(f"{path}: expected an object with 'names' (list) and 'frames' (list of "
                         "{time, weights})")
    names: list[str] = []
    for i, raw in enumerate(doc["names"]):
        canon = canonical_name(str(raw))
        if canon is None:
            raise TrackError(f"{path}: names[{i}] ({raw!r}): not an ARKit blendshape name{suggest(str(raw))}")
        if canon in names:
            raise TrackError(f"{path}: names[{i}] ({raw!r}): blendshape {canon} is listed twice")
        names.append(canon)
    if not doc["frames"]:
        raise TrackError(f"{path}: 'frames' is empty; a track needs at least one frame")
    times: list[float] = []
    values = np.empty((len(doc["frames"]), len(names)), np.float32)
    for k, frame in enumerate(doc["frames"]):
        where = f"frames[{k}]"
        if not isinstance(frame, dict) or "time" not in frame:
            raise TrackError(f"{path}: {where}: missing 'time' (seconds)")
        t = frame["time"]
        if not isinstance(t, (int, float)) or isinstance(t, bool) or not math.isfinite(t):
            raise TrackError(f"{path}: {where}.time: {t!r} is not a finite time in seconds")
        weights = frame.get("weights")
        if not isinstance(weights, list) or len(weights) != len(names):
            raise TrackError(f"{path}: {where}.weights: needs a list of {len(names)} numbers, one per name")
        for c, w in enumerate(weights):
            values[k, c] = _value(str(w), path, k, f"{names[c]} ({where}.weights[{c}])")
        if times and t <= times[-1]:
            raise TrackError(f"{path}: {where}.time: {t:g} does not come after the previous frame's "
                             f"{times[-1]:g}; sort frames by time")
        times.append(float(t))
    return Track(np.array(times), tuple(names), values)


def detect_format(path: Path) -> TrackFormat:
    """Guess a track file's format from its extension and, for CSV, its header."""
    suffix = path.suffix.lower()
    if suffix == ".json":
        return "json"
    if suffix != ".csv":
        raise TrackError(f"{path}: unknown track file type {suffix or '(none)'}; use .csv or .json, "
                         "or name the format with --format")
    try:
        with path.open(newline="", encoding="utf-8-sig") as f:
            first = f.readline()
    except OSError as err:
        raise TrackError(f"{path}: cannot read track ({err.strerror or err})") from None
    return "livelink" if first.split(",")[0].strip() == "Timecode" else "csv"


def read_track(path: str | Path, fmt: TrackFormat | None = None, fps: float | None = None) -> Track:
    """Read a track in any supported format (detected when `fmt` is None)."""
    p = Path(path)
    if not p.is_file():
        raise TrackError(f"{p}: track file not found")
    kind = fmt or detect_format(p)
    if kind == "csv":
        return read_csv(p)
    if kind == "livelink":
        return read_livelink(p, fps)
    if kind == "json":
        return read_json(p)
    raise TrackError(f"unknown track format {kind!r}; use one of {', '.join(FORMATS)}")


def _timecode(t: float, fps: float) -> str:
    frames_total = t * fps
    whole = int(math.floor(frames_total + 1e-6))
    frac = max(frames_total - whole, 0.0)
    s, ff = divmod(whole, int(fps))
    h, rem = divmod(s, 3600)
    m, s = divmod(rem, 60)
    return f"{h:02d}:{m:02d}:{s:02d}:{ff:02d}.{int(round(frac * 1000)) % 1000:03d}"


def write_track(track: Track, path: str | Path, fmt: TrackFormat = "csv", fps: float = 60.0) -> None:
    """Write `track`: `csv` (time + ARKit columns), `livelink` (at `fps`, 60 or 30), or `json`."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    if fmt == "csv":
        with p.open("w", newline="", encoding="utf-8") as f:
            w = csv.writer(f)
            w.writerow(["time", *track.names])
            for t, row in zip(track.times, track.values):
                w.writerow([f"{t:.6f}", *(f"{v:.6f}" for v in row)])
    elif fmt == "livelink":
        if fps not in (30.0, 60.0):
            raise TrackError(f"Live Link Face runs at 30 or 60 fps, not {fps:g}")
        full = track.to_arkit52().shifted(-track.times[0])
        if full.fps is None or abs(full.fps - fps) > 1e-6 * fps:
            full = full.resample(fps)
        with p.open("w", newline="", encoding="utf-8") as f:
            w = csv.writer(f)
            w.writerow(["Timecode", "BlendShapeCount", *(to_pascal(n) for n in ARKIT_NAMES), *LIVELINK_ROTATIONS])
            count = len(ARKIT_NAMES) + len(LIVELINK_ROTATIONS)
            for t, row in zip(full.times, full.values):
                w.writerow([_timecode(t, fps), count, *(f"{v:.6f}" for v in row),
                            *("0" for _ in LIVELINK_ROTATIONS)])
    elif fmt == "json":
        doc = {"names": list(track.names),
               "frames": [{"time": round(float(t), 6), "weights": [round(float(v), 6) for v in row]}
                          for t, row in zip(track.times, track.values)]}
        p.write_text(json.dumps(doc), encoding="utf-8")
    else:
        raise TrackError(f"unknown track format {fmt!r}; use one of {', '.join(FORMATS)}")
