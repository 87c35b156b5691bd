"""Show scripts: a head, a few defaults and cues in order, as a YAML file (docs/playback.md).

A cue is one of: `audio:` (speech the model animates), `say:` (a TTS line with its exact mouth
track), `track:` (a capture, with an optional `audio:` to go with it) or `pause:` (seconds of
rest). Cues follow one another; `start:` pins a cue to the show's timeline (seconds from the
show's start) and leaves the mouth at rest until then. Paths are relative to the script. Every
mistake is one line naming the file, the line and the field.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from animaface.controller.errors import AnimafaceError

SHOW_SUFFIXES = (".yaml", ".yml")


class ShowError(AnimafaceError):
    """A show script that cannot be played as written."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Defaults(_Strict):
    """What every cue uses unless it says otherwise."""

    voice: str | None = None  # ENGINE:NAME, e.g. mbrola:us1 (`animaface data voices`)
    audio_device: str | None = None  # a PortAudio output, by name or number (`animaface audio devices`)
    gain_db: float = Field(default=0.0, ge=-60.0, le=20.0)
    model: str | None = None  # a speech model (.onnx) for `audio:` cues; default: the shipped one


class Cue(_Strict):
    """One step of a show. Exactly one of audio (alone), say, track, pause."""

    name: str | None = None
    audio: str | None = None
    say: str | None = Field(default=None, min_length=1)
    voice: str | None = None
    track: str | None = None
    pause: float | None = Field(default=None, gt=0.0, le=24 * 3600.0)
    start: float | None = Field(default=None, ge=0.0, le=24 * 3600.0)
    gain_db: float | None = Field(default=None, ge=-60.0, le=20.0)

    @model_validator(mode="after")
    def _one_kind(self) -> "Cue":
        kinds = [k for k, v in (("say", self.say), ("track", self.track), ("pause", self.pause)) if v is not None]
        if len(kinds) > 1:
            raise ValueError(f"a cue is one of say, track, pause or audio; this one has {' and '.join(kinds)}: "
                             "split it into two cues")
        if not kinds and self.audio is None:
            raise ValueError("a cue needs one of audio: (speech the model animates), say: (a TTS line), "
                             "track: (a capture) or pause: (seconds)")
        if self.voice is not None and self.say is None:
            raise ValueError("voice: belongs to a say: cue")
        if self.audio is not None and (self.say is not None or self.pause is not None):
            raise ValueError("audio: goes alone (the model animates it) or with track: (the capture's sound)")
        return self

    @property
    def kind(self) -> Literal["audio", "say", "track", "pause"]:
        if self.say is not None:
            return "say"
        if self.track is not None:
            return "track"
        if self.pause is not None:
            return "pause"
        return "audio"


class ShowScript(_Strict):
    """A whole show as written."""

    head: str | None = None  # a shipped head name or a profile YAML (relative to the script)
    defaults: Defaults = Defaults()
    cues: list[Cue] = Field(min_length=1)


@dataclass(frozen=True)
class Show:
    """A validated script with its paths resolved against the script's folder."""

    path: Path | None  # None for a show made from the command line (one file, one line)
    script: ShowScript

    @property
    def folder(self) -> Path:
        return self.path.parent if self.path is not None else Path.cwd()

    def resolve(self, name: str) -> Path:
        """A path as written in the script, relative to the script's folder."""
        p = Path(name).expanduser()
        return p if p.is_absolute() else self.folder / p

    def head(self) -> str | None:
        """The script's head as `load_profile` takes it: a shipped name stays a name."""
        h = self.script.head
        if h is None:
            return None
        looks_like_file = Path(h).suffix.lower() in SHOW_SUFFIXES or len(Path(h).parts) > 1
        return str(self.resolve(h)) if looks_like_file else h

    def cue_label(self, index: int) -> str:
        cue = self.script.cues[index]
        return f"cue {index + 1}" + (f" ({cue.name})" if cue.name else "")

    def check_files(self) -> None:
        """Every file a cue names exists (before any slow work starts)."""
        for i, cue in enumerate(self.script.cues):
            for field in ("audio", "track"):
                name = getattr(cue, field)
                if name is not None and not self.resolve(name).is_file():
                    where = f"{self.path}: " if self.path else ""
                    raise ShowError(f"{where}{self.cue_label(i)}: {field}: {self.resolve(name)} not found; "
                                    "paths are relative to the script's folder")


def _lines(node: yaml.Node, path: tuple[object, ...] = (), out: dict[tuple[object, ...], int] | None = None
           ) -> dict[tuple[object, ...], int]:
    """Each key path in the YAML document → its 1-based line."""
    out = {} if out is None else out
    out[path] = node.start_mark.line + 1
    if isinstance(node, yaml.MappingNode):
        for key, value in node.value:
            k = key.value
            out[path + (k,)] = key.start_mark.line + 1
            _lines(value, path + (k,), out)
            out[path + (k,)] = key.start_mark.line + 1
    elif isinstance(node, yaml.SequenceNode):
        for i, item in enumerate(node.value):
            _lines(item, path + (i,), out)
    return out


def _where(loc: tuple[object, ...], lines: dict[tuple[object, ...], int]) -> tuple[int | None, str]:
    """(line, readable field) for a pydantic error location."""
    for n in range(len(loc), -1, -1):
        if loc[:n] in lines:
            line = lines[loc[:n]]
            break
    else:
        line = None
    parts: list[str] = []
    for key in loc:
        if isinstance(key, int) and parts and parts[-1] == "cues":
            parts[-1] = f"cue {key + 1}"
        elif isinstance(key, int):
            parts[-1] += f"[{key}]"
        else:
            parts.append(str(key))
    return line, ".".join(parts) or "(top level)"


def parse_show(text: str, source: str, path: Path | None = None) -> Show:
    """A show from YAML text; errors are `SOURCE:LINE: FIELD: what is wrong`."""
    try:
        node = yaml.compose(text)
        raw = yaml.safe_load(text)
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f"{source}:{mark.line + 1}" if mark else source
        raise ShowError(f"{where}: not valid YAML ({getattr(err, 'problem', err)}); fix the syntax") from None
    if not isinstance(raw, dict):
        raise ShowError(f"{source}: a show script is a YAML mapping with cues: (and optionally head:, defaults:); "
                        "see docs/playback.md")
    lines = _lines(node) if node is not None else {}
    try:
        script = ShowScript.model_validate(raw)
    except ValidationError as err:
        e = err.errors()[0]
        line, field = _where(tuple(e["loc"]), lines)
        msg = e["msg"].removeprefix("Value error, ")
        if e["type"] == "extra_forbidden":
            msg = "unknown field; check its spelling in docs/playback.md"
        elif e["type"] == "missing":
            msg = "required field is missing (see docs/playback.md)"
        more = f" (and {len(err.errors()) - 1} more)" if len(err.errors()) > 1 else ""
        raise ShowError(f"{source}:{line if line else '?'}: {field}: {msg}{more}") from None
    show = Show(path, script)
    show.check_files()
    return show


def load_show(path: str | Path) -> Show:
    """Read and validate a show script."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise ShowError(f"{p}: cannot read the show script ({err})") from None
    return parse_show(text, str(p), p.resolve())


def single_cue_show(cue: Cue, head: str | None, defaults: Defaults = Defaults()) -> Show:
    """A one-cue show: what `play take.csv`, `play hello.wav` and `play --say` make."""
    return Show(None, ShowScript(head=head, defaults=defaults, cues=[cue]))
