"""Baking a show: every cue resolved ahead into one plan — the servo commands of every control
cycle and the sound — so nothing slow (the model, a TTS engine) runs at show time.

Cues are laid on the show's timeline (t = 0: the show's first sound), each cue's mouth track
placed at its start with the mouth at rest between cues; the whole is retargeted, each servo led
by its latency L_i, and passed through the safety stage (`playback.iter_plan`), so the plan starts
max L_i before the sound. The plan file (`.plan`, format in docs/playback.md) is a zip of
`plan.json` (format version, head profile, timing, cues, what the safety stage did), `commands.npy`,
`intended.npy` and `sound.npy`; loading checks every command against the head's limits again.
Bakes are cached by content (script, every file it names, head, model, voices) so playing an
unchanged show a second time starts at once.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import math
import os
import zipfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path

import numpy as np

from animaface.controller.arkit import ARKIT_NAMES
from animaface.controller.errors import AnimafaceError
from animaface.controller.files import output_file
from animaface.controller.playback import intended_angles, iter_plan
from animaface.controller.profile import HeadProfile, dump_profile, parse_profile
from animaface.controller.safety import SafetyLimiter
from animaface.controller.show import Cue, Show, ShowError
from animaface.controller.track import Track

log = logging.getLogger(__name__)

PLAN_FORMAT = 1
PLAN_SUFFIX = ".plan"
REST_S = 0.12
"""The mouth goes to rest this long after a cue ends, and leaves rest this long before the next."""
TAIL_S = 0.3
"""The plan goes on this long after the last sound, so the last movement completes."""
CACHE_ENTRIES = 32
"""Baked plans kept in the cache (the oldest go first)."""

Progress = Callable[[int, int, str], None]


class PlanError(AnimafaceError):
    """A plan file that cannot be played."""


@dataclass(frozen=True)
class CueSpan:
    """Where one cue lies on the show's timeline."""

    label: str
    kind: str
    start_s: float
    end_s: float


@dataclass(frozen=True, eq=False)
class Plan:
    """A baked show: commands per control cycle (row k at t0_s + k·period_s on the show clock) and
    the sound (sample 0 at t = 0)."""

    head: HeadProfile
    t0_s: float
    commands: np.ndarray  # (T, S) float32 degrees: led by L_i, through the safety stage
    intended: np.ndarray  # (T, S) float32 degrees: where each servo should be at each row's time
    sound: np.ndarray  # (N,) int16 mono; empty for a silent show
    sound_rate: int
    cues: tuple[CueSpan, ...]
    source: str = ""
    audio_device: str | None = None
    gain_db: float = 0.0
    safety: dict[str, dict[str, int]] = field(default_factory=dict)

    @property
    def period_s(self) -> float:
        return self.head.control_period_s

    @property
    def names(self) -> tuple[str, ...]:
        return self.head.servo_names

    @property
    def times(self) -> np.ndarray:
        return self.t0_s + np.arange(self.commands.shape[0]) * self.period_s

    @property
    def end_s(self) -> float:
        return self.t0_s + (self.commands.shape[0] - 1) * self.period_s

    @property
    def sound_s(self) -> float:
        return self.sound.size / self.sound_rate

    def sound_float(self) -> np.ndarray:
        """The sound as float32 in [-1, 1]."""
        return self.sound.astype(np.float32) / 32767.0

    def cue_at(self, t: float) -> CueSpan | None:
        """The cue playing at show time t, if any."""
        for c in self.cues:
            if c.start_s <= t < c.end_s:
                return c
        return None

    def safety_lines(self) -> list[str]:
        """What the safety stage did while baking, one line per servo it acted on."""
        out = []
        for name, r in self.safety.items():
            parts = []
            if r.get("held_at_limit"):
                parts.append(f"held at its calibrated limit in {r['held_at_limit']} cycles")
            if r.get("slowed"):
                parts.append(f"slowed to its speed/acceleration limit in {r['slowed']} cycles")
            out.append(f"safety: {name} {' and '.join(parts)} (the show asked for more)")
        return out


# --- cues → one mouth track and one sound ---------------------------------------------------------

@dataclass
class _Resolved:
    track: Track | None  # on the cue's own clock (t = 0 at the cue's start)
    sound: np.ndarray | None  # float32 mono
    rate: int
    duration_s: float


class _Resolver:
    """Turns cues into tracks and sounds; the model and the TTS engines are loaded once, when needed."""

    def __init__(self, show: Show) -> None:
        self.show = show
        self._model = None
        self._engines = None

    def model_path(self) -> Path | None:
        m = self.show.script.defaults.model
        return self.show.resolve(m) if m else None

    def _speech_model(self):  # noqa: ANN202 - onnxruntime loads here
        if self._model is None:
            from animaface.controller.model.runtime import SpeechModel

            self._model = SpeechModel(self.model_path())
        return self._model

    def engines(self):  # noqa: ANN202
        if self._engines is None:
            from animaface.controller.data.engines import Engines

            self._engines = Engines()
        return self._engines

    def voice_id(self, cue: Cue) -> str:
        v = cue.voice or self.show.script.defaults.voice
        if v:
            return v
        from animaface.controller.data.engines import default_voice

        return default_voice(self.engines()).id

    def resolve(self, cue: Cue) -> _Resolved:
        from animaface.controller.audio import SAMPLE_RATE, to_mono_16k
        from animaface.controller.sound import read_sound

        if cue.kind == "pause":
            assert cue.pause is not None
            return _Resolved(None, None, SAMPLE_RATE, cue.pause)
        if cue.kind == "say":
            from animaface.controller.data.engines import EngineError
            from animaface.controller.data.teacher import teacher_track

            assert cue.say is not None
            try:
                syn = self.engines().synthesize(cue.say, self.engines().voice(self.voice_id(cue)))
            except EngineError as err:
                raise AnimafaceError(str(err)) from None
            track = teacher_track(syn.segments, syn.duration)
            return _Resolved(track, syn.audio.astype(np.float32), syn.sample_rate, max(syn.duration, track.times[-1]))
        sound, rate = (read_sound(self.show.resolve(cue.audio)) if cue.audio else (None, SAMPLE_RATE))
        if cue.kind == "track":
            from animaface.controller.trackio import read_track

            assert cue.track is not None
            track = read_track(self.show.resolve(cue.track))
            keep = track.times >= 0
            if not keep.any():
                raise ShowError(f"{cue.track}: every frame has a negative time; a cue's track starts at 0")
            track = Track(track.times[keep], track.names, track.values[keep])
        else:  # audio: the model animates it
            from animaface.controller.model.runtime import infer

            assert sound is not None
            track = infer(to_mono_16k(sound, rate), self._speech_model())
        duration = max(float(track.times[-1]), sound.size / rate if sound is not None else 0.0)
        return _Resolved(track, sound, rate, duration)


def _resample(x: np.ndarray, rate: int, to: int) -> np.ndarray:
    if rate == to:
        return x
    from scipy.signal import resample_poly

    r = Fraction(to, rate).limit_denominator(1000)
    return resample_poly(x, r.numerator, r.denominator).astype(np.float32)


def _timeline(show: Show, resolved: list[_Resolved]) -> list[CueSpan]:
    spans: list[CueSpan] = []
    cursor = 0.0
    for i, (cue, r) in enumerate(zip(show.script.cues, resolved)):
        start = cursor if cue.start is None else float(cue.start)
        if start < cursor - 1e-6:
            where = f"{show.path}: " if show.path else ""
            raise ShowError(f"{where}{show.cue_label(i)} is pinned at start: {start:g} s, but the cue before it "
                            f"ends at {cursor:.2f} s; move it later or shorten what comes before")
        spans.append(CueSpan(show.cue_label(i), cue.kind, start, start + r.duration_s))
        cursor = start + r.duration_s
    return spans


def _show_track(spans: list[CueSpan], resolved: list[_Resolved]) -> Track:
    """Every cue's mouth on the show clock, resting in between."""
    rest = np.zeros(len(ARKIT_NAMES), np.float32)
    times: list[np.ndarray] = [np.array([0.0])]
    values: list[np.ndarray] = [rest[None]]
    last = 0.0

    def add_rest(t: float) -> None:
        nonlocal last
        if t > last + 1e-6:
            times.append(np.array([t]))
            values.append(rest[None])
            last = t

    for span, r in zip(spans, resolved):
        if r.track is None:
            continue
        tr = r.track.to_arkit52()
        t = tr.times + span.start_s
        if t[0] - last > 2 * REST_S:
            add_rest(t[0] - REST_S)
        keep = t > last + 1e-6
        if keep.any():
            times.append(t[keep])
            values.append(tr.values[keep])
            last = float(t[keep][-1])
        add_rest(last + REST_S)
    return Track(np.concatenate(times), ARKIT_NAMES, np.concatenate(values))


def _show_sound(spans: list[CueSpan], resolved: list[_Resolved], show: Show) -> tuple[np.ndarray, int, int]:
    """The show's sound as int16 at the highest rate among its cues; and how many samples clipped."""
    rates = [r.rate for r in resolved if r.sound is not None]
    if not rates:
        return np.zeros(0, np.int16), 16_000, 0
    rate = max(rates)
    end = max(s.end_s for s, r in zip(spans, resolved) if r.sound is not None)
    mix = np.zeros(int(math.ceil(end * rate)) + 1, np.float32)
    for i, (span, r) in enumerate(zip(spans, resolved)):
        if r.sound is None:
            continue
        gain_db = show.script.cues[i].gain_db
        gain = 10 ** ((gain_db if gain_db is not None else show.script.defaults.gain_db) / 20)
        x = _resample(r.sound, r.rate, rate) * gain
        at = int(round(span.start_s * rate))
        n = min(x.size, mix.size - at)
        mix[at:at + n] += x[:n]
    clipped = int(np.count_nonzero(np.abs(mix) > 1.0))
    return (np.clip(mix, -1.0, 1.0) * 32767.0).round().astype(np.int16), rate, clipped


def bake(show: Show, profile: HeadProfile, progress: Progress | None = None) -> Plan:
    """Resolve every cue and make the plan (slow: the model and TTS run here)."""
    resolver = _Resolver(show)
    resolved = []
    n = len(show.script.cues)
    for i, cue in enumerate(show.script.cues):
        if progress is not None:
            progress(i, n, show.cue_label(i))
        resolved.append(resolver.resolve(cue))
    if progress is not None:
        progress(n, n, "plan")
    spans = _timeline(show, resolved)
    track = _show_track(spans, resolved)
    sound, rate, clipped = _show_sound(spans, resolved, show)
    if clipped:
        log.warning("%d sound samples clipped at full scale; lower gain_db", clipped)
    end = max(spans[-1].end_s, sound.size / rate)
    limiter = SafetyLimiter(profile, profile.control_period_s)
    parts = list(iter_plan([track], profile, compensate=True, tail_s=end - float(track.times[-1]) + TAIL_S,
                           limiter=limiter))
    times = np.concatenate([p.times for p in parts])
    commands = np.concatenate([p.angles for p in parts]).astype(np.float32)
    intended = intended_angles(track, profile, times).astype(np.float32)
    d = show.script.defaults
    return Plan(profile, float(times[0]), commands, intended, sound, rate, tuple(spans),
                str(show.path) if show.path else spans[0].label, d.audio_device, d.gain_db, limiter.report())


# --- the plan file ------------------------------------------------------------------------------

def _npy(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a, allow_pickle=False)
    return buf.getvalue()


def save_plan(plan: Plan, path: str | Path) -> Path:
    """Write the plan file whole or not at all."""
    meta = {
        "format": PLAN_FORMAT,
        "head": dump_profile(plan.head),
        "t0_s": plan.t0_s,
        "period_s": plan.period_s,
        "servos": list(plan.names),
        "cycles": int(plan.commands.shape[0]),
        "sound_rate": plan.sound_rate,
        "cues": [c.__dict__ for c in plan.cues],
        "source": plan.source,
        "audio_device": plan.audio_device,
        "gain_db": plan.gain_db,
        "safety": plan.safety,
    }
    with output_file(path) as tmp:
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_STORED) as z:
            z.writestr("plan.json", json.dumps(meta, indent=1))
            z.writestr("commands.npy", _npy(plan.commands))
            z.writestr("intended.npy", _npy(plan.intended))
            z.writestr("sound.npy", _npy(plan.sound))
    return Path(path)


def load_plan(path: str | Path) -> Plan:
    """Read a plan file, checking its format and that every command keeps the head's limits."""
    p = Path(path)
    try:
        with zipfile.ZipFile(p) as z:
            meta = json.loads(z.read("plan.json"))
            if not isinstance(meta, dict) or meta.get("format") != PLAN_FORMAT:
                raise PlanError(f"{p}: plan format {meta.get('format') if isinstance(meta, dict) else '?'}; this "
                                f"animaface plays format {PLAN_FORMAT}: bake the show again")
            arrays = {k: np.load(io.BytesIO(z.read(f"{k}.npy")), allow_pickle=False)
                      for k in ("commands", "intended", "sound")}
    except FileNotFoundError:
        raise PlanError(f"{p}: plan file not found") from None
    except (zipfile.BadZipFile, KeyError, ValueError, OSError) as err:
        raise PlanError(f"{p}: not a whole animaface plan ({err}); bake it again with `animaface bake`") from None
    try:
        head = parse_profile(_read_head(meta["head"]), f"{p} (its head)")
        plan = Plan(head, float(meta["t0_s"]), arrays["commands"].astype(np.float32),
                    arrays["intended"].astype(np.float32), arrays["sound"].astype(np.int16), int(meta["sound_rate"]),
                    tuple(CueSpan(**c) for c in meta["cues"]), str(meta.get("source", "")), meta.get("audio_device"),
                    float(meta.get("gain_db", 0.0)), dict(meta.get("safety", {})))
    except (KeyError, TypeError, ValueError) as err:
        raise PlanError(f"{p}: the plan's description is damaged ({err}); bake it again") from None
    check_plan(plan, str(p))
    return plan


def _read_head(text: str) -> object:
    """The plan's head profile, as `yaml.safe_load` reads it: through libyaml where PyYAML has it, which
    is 8× faster (safe_load's pure-Python parser takes 12 ms of `play`'s start on a 7-servo head). The
    text is `dump_profile`'s; one libyaml refuses is read by safe_load, so its error is as it was."""
    import yaml

    loader = getattr(yaml, "CSafeLoader", None)
    if loader is not None:
        try:
            return yaml.load(text, Loader=loader)  # CSafeLoader: the safe loader, in C
        except yaml.YAMLError:
            pass
    return yaml.safe_load(text)


def check_plan(plan: Plan, source: str) -> None:
    """Refuse a plan whose commands leave its head's calibrated limits or speed (a damaged or edited
    file: a baked plan never does)."""
    c = plan.commands
    if c.ndim != 2 or c.shape[1] != len(plan.names) or c.shape[0] < 1 or plan.intended.shape != c.shape:
        raise PlanError(f"{source}: commands of shape {c.shape} do not fit its {len(plan.names)} servos; bake it again")
    if not np.all(np.isfinite(c)):
        raise PlanError(f"{source}: the plan holds non-finite commands; bake it again")
    for j, s in enumerate(plan.head.servos):
        col = c[:, j].astype(np.float64)
        if col.min() < s.min_deg - 1e-3 or col.max() > s.max_deg + 1e-3:
            raise PlanError(f"{source}: servo {s.name} would leave its calibrated range {s.min_deg:g}..{s.max_deg:g}°; "
                            "this plan was not baked for this head's limits: bake it again")
        if col.size > 1 and np.abs(np.diff(col)).max() > s.max_speed_dps * plan.period_s * 1.001 + 1e-3:
            raise PlanError(f"{source}: servo {s.name} would move faster than its {s.max_speed_dps:g}°/s; bake it again")


def motion_fingerprint(profile: HeadProfile) -> str:
    """What a plan's commands depend on in a head (servos, mappings, limits, latency, rate) — not its port
    or baud, which may differ between the bench and the show."""
    data = profile.model_dump(mode="json", exclude_none=True)
    data.pop("bus", None)
    data.pop("description", None)
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:16]


def for_head(plan: Plan, profile: HeadProfile, source: str) -> Plan:
    """The plan to be played on `profile` (its port, its bus): refused when the head moves differently
    from the one it was baked for."""
    if motion_fingerprint(profile) != motion_fingerprint(plan.head):
        raise PlanError(f"{source} was baked for head {plan.head.name!r}; head {profile.name!r} has other servos, "
                        "limits, mappings or latencies: bake the show again for it (animaface bake SHOW --head HEAD)")
    return Plan(profile, plan.t0_s, plan.commands, plan.intended, plan.sound, plan.sound_rate, plan.cues, plan.source,
                plan.audio_device, plan.gain_db, plan.safety)


# --- the cache ----------------------------------------------------------------------------------

def cache_dir() -> Path:
    """Where baked plans are kept: $ANIMAFACE_CACHE, else $XDG_CACHE_HOME/animaface, else ~/.cache/animaface."""
    env = os.environ.get("ANIMAFACE_CACHE")
    if env:
        return Path(env).expanduser() / "plans"
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "animaface" / "plans"


def _file_hash(path: Path) -> str:
    h = hashlib.sha256()
    try:
        with path.open("rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    except OSError as err:
        raise ShowError(f"{path}: cannot read ({err})") from None
    return h.hexdigest()


def _inputs(show: Show) -> Iterator[tuple[str, str]]:
    resolver = _Resolver(show)
    for cue in show.script.cues:
        for name in (cue.audio, cue.track):
            if name:
                yield name, _file_hash(show.resolve(name))
        if cue.kind == "say":
            yield "voice", resolver.voice_id(cue)
    if any(c.kind == "audio" for c in show.script.cues):
        from animaface.controller.model.runtime import default_model_path

        model = resolver.model_path() or default_model_path()
        if model.is_file():  # baking runs the offline graph only
            yield "model", _file_hash(model)


def cache_key(show: Show, profile: HeadProfile) -> str:
    """A hash of everything a bake depends on."""
    h = hashlib.sha256()
    h.update(json.dumps({"format": PLAN_FORMAT, "script": show.script.model_dump(mode="json"),
                         "head": dump_profile(profile)}, sort_keys=True).encode())
    for name, digest in _inputs(show):
        h.update(f"\0{name}\0{digest}".encode())
    return h.hexdigest()[:32]


def baked(show: Show, profile: HeadProfile, progress: Progress | None = None, use_cache: bool = True) -> tuple[Plan, bool]:
    """The show's plan from the cache when nothing it depends on changed, else baked (and cached);
    also whether it came from the cache."""
    if not use_cache:
        return bake(show, profile, progress), False
    path = cache_dir() / f"{cache_key(show, profile)}{PLAN_SUFFIX}"
    if path.is_file():
        try:
            plan = load_plan(path)
            os.utime(path)
            return for_head(plan, profile, str(path)), True
        except PlanError as err:
            log.warning("cached plan unusable, baking again: %s", err)
    plan = bake(show, profile, progress)
    try:
        save_plan(plan, path)
        _prune(path.parent)
    except AnimafaceError as err:  # a read-only or full cache only costs the next start
        log.warning("could not cache the plan: %s", err)
    return plan, False


def _prune(folder: Path) -> None:
    entries = sorted(folder.glob(f"*{PLAN_SUFFIX}"), key=lambda p: p.stat().st_mtime, reverse=True)
    for old in entries[CACHE_ENTRIES:]:
        try:
            old.unlink()
        except OSError:
            pass
