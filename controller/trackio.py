"""Reading and writing blendshape tracks: time-column CSV, Live Link Face CSV, BEAT-style JSON.

Every problem in a file is reported with the file, the row (1-based line for CSV, frame index
for JSON) and the column, because users edit these by hand and in spreadsheets.
"""

from __future__ import annotations

import csv
import json
import math
import re
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Literal

import numpy as np

from animaface.controller.arkit import ARKIT_NAMES, LIVELINK_ROTATIONS, canonical_name, suggest, to_pascal
from animaface.controller.errors import TrackError
from animaface.controller.files import output_file
from animaface.controller.track import Track, iter_resample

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


CHUNK_ROWS = 4096
"""Frames a reader holds at a time: a track of any length is read in constant memory."""
MAX_TIME_S = 86_400.0
"""A track's times lie within a day of zero (longer is a typo, such as 1e308)."""
MAX_GAP_S = 60.0
"""Frames more than a minute apart are a typo in a time, not a take (split the take instead)."""
MAX_JSON_DEPTH = 4
"""{"frames": [{"weights": [...]}]} is four levels deep; deeper nesting is refused, not recursed into."""


class _Times:
    """Frame times as they are read: finite, within MAX_TIME_S, increasing, no gap over MAX_GAP_S."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.prev: float | None = None

    def check(self, t: float, where: str) -> float:
        """`t` if plausible; `where` names the cell ("row 5, column time", "frames[4].time")."""
        if not math.isfinite(t) or abs(t) > MAX_TIME_S:
            raise TrackError(f"{self.path}: {where}: {t:g} is not a time within a day ({MAX_TIME_S:g} s) of zero; "
                             "fix the time")
        if self.prev is not None:
            if t <= self.prev:
                raise TrackError(f"{self.path}: {where}: {t:g} does not come after the previous frame's "
                                 f"{self.prev:g}; sort the frames by time and remove duplicates")
            if t - self.prev > MAX_GAP_S:
                raise TrackError(f"{self.path}: {where}: {t:g} is {t - self.prev:g} s "
                                 f"after the previous frame's {self.prev:g} (more than {MAX_GAP_S:g} s); fix the "
                                 "time, or split the take")
        self.prev = t
        return t


class _Chunks:
    """Frames gathered into Track chunks of `rows` frames."""

    def __init__(self, names: tuple[str, ...], rows: int) -> None:
        self.names, self.rows = names, rows
        self.times = np.empty(rows, np.float64)
        self.values = np.empty((rows, len(names)), np.float32)
        self.n = 0
        self.total = 0

    def add(self, t: float, values: list[float] | np.ndarray) -> Track | None:
        self.times[self.n] = t
        self.values[self.n] = values
        self.n += 1
        self.total += 1
        return self.flush() if self.n == self.rows else None

    def flush(self) -> Track | None:
        if self.n == 0:
            return None
        chunk = Track(self.times[:self.n].copy(), self.names, self.values[:self.n].copy())
        self.n = 0
        return chunk

    def finish(self, empty: TrackError) -> Iterator[Track]:
        """The last chunk, at the end of the file; `empty` is raised when there were no frames at all."""
        last = self.flush()
        if self.total == 0:
            raise empty
        if last is not None:
            yield last


def _csv_rows(path: Path) -> Iterator[tuple[int, list[str]]]:
    """(line number, cells) of each row with something in it."""
    try:
        with path.open(newline="", encoding="utf-8-sig") as f:
            reader = csv.reader(f)
            for row in reader:
                if any(c.strip() for c in row):
                    yield reader.line_num, row
    except OSError as err:
        raise TrackError(f"{path}: cannot read track ({err.strerror or err})") from None
    except (UnicodeDecodeError, csv.Error) as err:
        raise TrackError(f"{path}: not a readable CSV text file ({err})") from None


def _header(rows: Iterator[tuple[int, list[str]]], path: Path) -> list[str]:
    first = next(rows, None)
    if first is None:
        raise TrackError(f"{path}: a track needs a header row and at least one frame")
    return [h.strip() for h in first[1]]


def _check_width(row: list[str], width: int, path: Path, line: int) -> None:
    if len(row) != width:
        raise TrackError(f"{path}: row {line}: has {len(row)} cells but the header has {width}")


def _no_frames(path: Path) -> TrackError:
    return TrackError(f"{path}: a track needs a header row and at least one frame")


def iter_csv(path: Path, rows: int = CHUNK_ROWS) -> Iterator[Track]:
    """CSV with a `time` column in seconds and ARKit-named columns, `rows` frames at a time."""
    lines = _csv_rows(path)
    header = _header(lines, path)
    if "time" not in header:
        raise TrackError(f"{path}: row 1: no 'time' column (seconds); add one (a Live Link Face export "
                         "has 'Timecode' first, and is read as one)")
    t_col = header.index("time")
    channels = _channel_columns(header, path, {"time"})
    times = _Times(path)
    chunks = _Chunks(tuple(n for _, n in channels), rows)
    for line, row in lines:
        _check_width(row, len(header), path, line)
        cell = row[t_col].strip()
        if not cell:
            raise TrackError(f"{path}: row {line}, column time: missing time")
        try:
            t = float(cell)
        except ValueError:
            raise TrackError(f"{path}: row {line}, column time: {cell!r} is not a time in seconds") from None
        times.check(t, f"row {line}, column time")
        chunk = chunks.add(t, [_value(row[i], path, line, header[i]) for i, _ in channels])
        if chunk is not None:
            yield chunk
    yield from chunks.finish(_no_frames(path))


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


LIVELINK_DETECT_ROWS = 150
"""Rows the frame rate is told from when it is not given: over two seconds even at 60 fps."""


def iter_livelink(path: Path, fps: float | None = None, rows: int = CHUNK_ROWS) -> Iterator[Track]:
    """Live Link Face CSV: Timecode, BlendShapeCount, PascalCase blendshapes, head/eye rotations.

    Columns are matched by name, never by position. `fps` (60 or 30) is told from the first rows
    when not given. The track starts at 0 (its first Timecode).
    """
    lines = _csv_rows(path)
    header = _header(lines, path)
    if "Timecode" not in header:
        raise TrackError(f"{path}: row 1: no 'Timecode' column, so this is not a Live Link Face CSV; "
                         "a track CSV has a 'time' column (seconds) first")
    tc_col = header.index("Timecode")
    channels = _channel_columns(header, path, {"Timecode", "BlendShapeCount", *LIVELINK_ROTATIONS})
    chunks = _Chunks(tuple(n for _, n in channels), rows)
    times = _Times(path)
    pending: list[tuple[int, float, float, list[float]]] = []  # rows read before the rate is known
    rate = fps
    start: float | None = None

    def frame(line: int, s: float, ff: float, values: list[float]) -> Track | None:
        nonlocal start
        assert rate is not None
        if ff >= rate:
            raise TrackError(f"{path}: row {line}, column Timecode: frame {ff:g} does not exist at "
                             f"{rate:g} fps (the rate its first rows show); a take keeps one frame rate: "
                             "check the Timecode column")
        t = s + ff / rate
        if start is None:
            start = t
        times.check(t - start, f"row {line}, column Timecode")
        return chunks.add(t - start, values)

    for line, row in lines:
        _check_width(row, len(header), path, line)
        s, ff = _parse_timecode(row[tc_col], path, line)
        values = [_value(row[i], path, line, header[i]) for i, _ in channels]
        if rate is None:
            pending.append((line, s, ff, values))
            if len(pending) < LIVELINK_DETECT_ROWS:
                continue
            rate = detect_livelink_fps([p[1] for p in pending], [p[2] for p in pending])
            for p in pending:
                if (chunk := frame(*p)) is not None:
                    yield chunk
            pending = []
            continue
        if (chunk := frame(line, s, ff, values)) is not None:
            yield chunk
    if pending:
        rate = detect_livelink_fps([p[1] for p in pending], [p[2] for p in pending])
        for p in pending:
            if (chunk := frame(*p)) is not None:
                yield chunk
    yield from chunks.finish(_no_frames(path))


def iter_json(path: Path, rows: int = CHUNK_ROWS) -> Iterator[Track]:
    """BEAT-style JSON: {"names": [...], "frames": [{"time": s, "weights": [...]}, ...]}, read as a
    stream of parser events (ijson), so neither its size nor its nesting can exhaust memory or the stack."""
    import ijson

    names: list[str] | None = None
    raw_names: list[str] = []
    early: list[tuple[int, float, list[float]]] = []  # frames before 'names' (an unusual key order)
    chunks: _Chunks | None = None
    times = _Times(path)
    k = -1
    t: float | None = None
    weights: list[float] = []
    seen_names = seen_frames = False

    def finish_names() -> None:
        nonlocal names, chunks
        names = []
        for i, raw in enumerate(raw_names):
            canon = canonical_name(str(raw))
            if canon is None:
                raise TrackError(f"{path}: names[{i}] ({raw!r}): not an ARKit blendshape name{suggest(str(raw))}")
            if canon in names:
                raise TrackError(f"{path}: names[{i}] ({raw!r}): blendshape {canon} is listed twice")
            names.append(canon)
        chunks = _Chunks(tuple(names), rows)

    def frame(index: int, time: float | None, ws: list[float]) -> Track | None:
        assert names is not None and chunks is not None
        where = f"frames[{index}]"
        if time is None:
            raise TrackError(f"{path}: {where}: missing 'time' (seconds)")
        if len(ws) != len(names):
            raise TrackError(f"{path}: {where}.weights: needs a list of {len(names)} numbers, one per name")
        times.check(time, f"{where}.time")
        return chunks.add(time, [_value(str(w), path, index, f"{names[c]} ({where}.weights[{c}])")
                                 for c, w in enumerate(ws)])

    try:
        with path.open("rb") as f:
            for prefix, event, value in _json_events(f, path):
                if prefix == "" and event == "map_key":
                    seen_names |= value == "names"
                    seen_frames |= value == "frames"
                if prefix == "names" and event == "end_array":
                    finish_names()
                    for early_frame in early:
                        if (chunk := frame(*early_frame)) is not None:
                            yield chunk
                    early = []
                elif prefix == "names.item":
                    raw_names.append(value)
                elif prefix == "frames.item" and event == "start_map":
                    k, t, weights = k + 1, None, []
                elif prefix == "frames.item" and event not in ("map_key", "end_map"):
                    raise TrackError(f"{path}: frames[{k + 1}]: a frame is an object {{'time': s, 'weights': [...]}}")
                elif prefix == "frames.item.time":
                    if event != "number" or isinstance(value, bool):
                        raise TrackError(f"{path}: frames[{k}].time: {value!r} is not a finite time in seconds")
                    t = float(value)
                elif prefix == "frames.item.weights.item":
                    if event != "number":
                        raise TrackError(f"{path}: frames[{k}].weights[{len(weights)}]: {value!r} is not a number")
                    weights.append(float(value))
                elif prefix == "frames.item" and event == "end_map":
                    if names is None:
                        early.append((k, t, weights))
                    elif (chunk := frame(k, t, weights)) is not None:
                        yield chunk
    except OSError as err:
        raise TrackError(f"{path}: cannot read track ({err.strerror or err})") from None
    except ijson.JSONError as err:
        raise TrackError(f"{path}: not valid JSON ({str(err).splitlines()[0] if str(err) else err}); NaN and "
                         "Infinity are not JSON numbers: write weights in [0, 1]") from None
    if not (seen_names and seen_frames) or names is None:
        raise TrackError(f"{path}: expected an object with 'names' (list) and 'frames' (list of "
                         "{time, weights})")
    assert chunks is not None
    yield from chunks.finish(TrackError(f"{path}: 'frames' is empty; a track needs at least one frame"))


def _json_events(f: object, path: Path) -> Iterator[tuple[str, str, object]]:
    """(prefix, event, value) as ijson.parse gives them ("frames.item.time", "number", 0.1), with
    the nesting kept to a track's depth: ijson.parse itself spells out every level's prefix, which
    a deeply nested file turns into hours of string building."""
    import ijson

    stack: list[str] = []  # per open container: its current key (maps) or "item" (arrays)
    for event, value in ijson.basic_parse(f, use_float=True):
        if event == "map_key":
            yield ".".join(k for k in stack[:-1] if k), event, value
            stack[-1] = value
            continue
        if event in ("end_map", "end_array"):
            stack.pop()
            yield ".".join(k for k in stack if k), event, value
            continue
        prefix = ".".join(k for k in stack if k)
        yield prefix, event, value
        if event in ("start_map", "start_array"):
            if len(stack) >= MAX_JSON_DEPTH:
                raise TrackError(f"{path}: nested deeper than a track is ({MAX_JSON_DEPTH} levels) at "
                                 f"{prefix or 'the top'}; expected {{'names': [...], 'frames': [...]}}")
            stack.append("" if event == "start_map" else "item")


def concat(chunks: Iterable[Track]) -> Track:
    """One track from consecutive chunks (as the readers give them)."""
    parts = list(chunks)
    if len(parts) == 1:
        return parts[0]
    return Track(np.concatenate([c.times for c in parts]), parts[0].names,
                 np.concatenate([c.values for c in parts]))


def read_csv(path: Path) -> Track:
    """A whole time-column CSV track (see `iter_csv`)."""
    return concat(iter_csv(path))


def read_livelink(path: Path, fps: float | None = None) -> Track:
    """A whole Live Link Face CSV take, starting at 0 (see `iter_livelink`)."""
    return concat(iter_livelink(path, fps))


def read_json(path: Path) -> Track:
    """A whole BEAT-style JSON track (see `iter_json`)."""
    return concat(iter_json(path))


def detect_format(path: Path) -> TrackFormat:
    """Guess a track file's format from its extension and, for CSV, its header."""
    suffix = path.suffix.lower()
    if suffix == ".json":
        return "json"
    if suffix != ".csv":
        raise TrackError(f"{path}: unknown track file type {suffix or '(none)'}; name it .csv (time column "
                         "or Live Link Face) or .json")
    try:
        with path.open(newline="", encoding="utf-8-sig") as f:
            first = f.readline()
    except OSError as err:
        raise TrackError(f"{path}: cannot read track ({err.strerror or err})") from None
    return "livelink" if first.split(",")[0].strip() == "Timecode" else "csv"


def iter_track(path: str | Path, fmt: TrackFormat | None = None, fps: float | None = None,
               rows: int = CHUNK_ROWS) -> Iterator[Track]:
    """A track in any supported format (detected when `fmt` is None), `rows` frames at a time."""
    p = Path(path)
    if not p.is_file():
        raise TrackError(f"{p}: track file not found")
    kind = fmt or detect_format(p)
    if kind == "csv":
        return iter_csv(p, rows)
    if kind == "livelink":
        return iter_livelink(p, fps, rows)
    if kind == "json":
        return iter_json(p, rows)
    raise TrackError(f"unknown track format {kind!r}; use one of {', '.join(FORMATS)}")


def read_track(path: str | Path, fmt: TrackFormat | None = None, fps: float | None = None) -> Track:
    """A whole track in any supported format (detected when `fmt` is None)."""
    return concat(iter_track(path, fmt, fps))


def _timecode(t: float, fps: float) -> str:
    frames_total = t * fps
    whole = int(math.floor(frames_total + 1e-6))
    frac = max(frames_total - whole, 0.0)
    s, ff = divmod(whole, int(fps))
    h, rem = divmod(s, 3600)
    m, s = divmod(rem, 60)
    return f"{h:02d}:{m:02d}:{s:02d}:{ff:02d}.{int(round(frac * 1000)) % 1000:03d}"


def write_track(track: Track | Iterable[Track], path: str | Path, fmt: TrackFormat = "csv", fps: float = 60.0, *,
                inputs: Iterable[str | Path | None] = ()) -> int:
    """Write a track — whole, or as consecutive chunks written as they come (constant memory): `csv`
    (time + ARKit columns), `livelink` (at `fps`, 60 or 30), or `json`. Returns the frames written.

    Written whole or not at all (`files.output_file`); refused when `path` is one of `inputs`."""
    if fmt not in FORMATS:
        raise TrackError(f"unknown track format {fmt!r}; use one of {', '.join(FORMATS)}")
    if fmt == "livelink" and fps not in (30.0, 60.0):
        raise TrackError(f"Live Link Face runs at 30 or 60 fps, not {fps:g}")
    chunks: Iterable[Track] = [track] if isinstance(track, Track) else track
    frames = 0
    with output_file(path, inputs=inputs) as tmp, tmp.open("w", newline="", encoding="utf-8") as f:
        if fmt == "livelink":
            w = csv.writer(f)
            w.writerow(["Timecode", "BlendShapeCount", *(to_pascal(n) for n in ARKIT_NAMES), *LIVELINK_ROTATIONS])
            count = len(ARKIT_NAMES) + len(LIVELINK_ROTATIONS)
            for part in _livelink_frames(chunks, fps):
                tail = f",{count}" + ",%.6f" * part.values.shape[1] + ",0" * len(LIVELINK_ROTATIONS) + "\r\n"
                f.write("".join(_timecode(t, fps) + tail % tuple(row)
                                for t, row in zip(part.times.tolist(), part.values.tolist())))
                frames += part.n_frames
        elif fmt == "csv":
            w = csv.writer(f)
            for part in chunks:
                if frames == 0:
                    w.writerow(["time", *part.names])
                line = ",".join(["%.6f"] * (1 + part.values.shape[1])) + "\r\n"  # as csv.writer ends rows
                f.write("".join(line % (t, *row) for t, row in zip(part.times.tolist(), part.values.tolist())))
                frames += part.n_frames
        else:
            for part in chunks:
                if frames == 0:
                    f.write('{"names": ' + json.dumps(list(part.names)) + ', "frames": [')
                for t, row in zip(part.times, part.values):
                    item = {"time": round(float(t), 6), "weights": [round(float(v), 6) for v in row]}
                    f.write(("," if frames else "") + json.dumps(item))
                    frames += 1
            f.write("]}")
        if frames == 0:
            raise TrackError(f"{path}: no frames to write")
    return frames


def _livelink_frames(chunks: Iterable[Track], fps: float) -> Iterator[Track]:
    """The chunks as a Live Link take: all 52 channels, starting at 0, at `fps` (resampled unless
    the first chunk already is at that rate)."""
    it = iter(chunks)
    first = next(it, None)
    if first is None:
        return
    start = float(first.times[0])

    def shifted() -> Iterator[Track]:
        yield first.to_arkit52().shifted(-start)
        for part in it:
            yield part.to_arkit52().shifted(-start)

    if first.fps is not None and abs(first.fps - fps) <= 1e-6 * fps:
        yield from shifted()
    else:
        yield from iter_resample(shifted(), fps)
