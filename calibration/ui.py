"""The interactive calibration screens: rich Live tables redrawn in place, keys from `keys.KeyReader`.

Each screen only shows state and turns keys into actions; the work (bus reads, solving,
writing) is in the step modules, which the non-interactive flags call directly. The screens
need nothing but a terminal that understands ANSI cursor movement (any xterm, the Linux
console, tmux, a serial console), and they tolerate a narrow one.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from rich.console import Console, Group
from rich.live import Live
from rich.table import Table
from rich.text import Text

from animaface.calibration.keys import KeyReader
from animaface.calibration.poses import Poser
from animaface.calibration.ranges import Recorder
from animaface.controller.bus.tables import model as lookup_model
from animaface.controller.errors import BusError

log = logging.getLogger(__name__)

REFRESH_HZ = 12.0


class Aborted(Exception):
    """The user left a screen without saving (Esc, q, or end of input)."""


# --- set-up ---------------------------------------------------------------------------------------

def ask(keys: KeyReader, console: Console, prompt: str, choices: dict[str, str]) -> str:
    """Show `prompt` and the choices (key → label); returns the chosen key ('enter' for Enter)."""
    legend = "  ".join(f"[bold]{'Enter' if k == 'enter' else k}[/] {label}" for k, label in choices.items())
    console.print(f"{prompt}\n  {legend}")
    while True:
        k = keys.read(None)
        if k == "eof":
            raise Aborted("input ended")
        if k in choices:
            return k
        if k == "esc" and "q" in choices:
            return "q"


# --- range ----------------------------------------------------------------------------------------

def _bar(lo: float, hi: float, now: float, width: int = 20, full: float = 4096.0) -> str:
    """A one-line picture of the recorded range inside the servo's turn."""
    if not math.isfinite(lo):
        return "·" * width
    cells = []
    for i in range(width):
        a, b = i * full / width, (i + 1) * full / width
        mod_lo, mod_hi, mod_now = lo % full, hi % full, now % full
        inside = (hi - lo >= full) or (mod_lo <= mod_hi and mod_lo < b and mod_hi >= a) or \
                 (mod_lo > mod_hi and (mod_hi >= a or mod_lo < b))
        cells.append("┃" if a <= mod_now < b else ("━" if inside else "·"))
    return "".join(cells)


def range_table(recorder: Recorder, title: str) -> Table:
    table = Table(title=title, title_justify="left")
    for col in ("servo", "id", "now", "min", "max", "span °", "recorded range in the turn"):
        table.add_column(col, no_wrap=True, justify="left" if col in ("servo", "recorded range in the turn") else "right")
    for name in recorder.names:
        t = recorder.tracks[name]
        s = recorder.bus.profile.servo(name)
        m = lookup_model(s.model)
        if t.samples == 0:
            table.add_row(name, str(s.id), "—", "—", "—", "—", _bar(math.inf, -math.inf, 0, full=m.resolution))
            continue
        span = recorder.span_deg(name)
        style = "green" if span >= 5 else "yellow"
        table.add_row(name, str(s.id), f"{t.current:.0f}", f"{t.lo:.0f}", f"{t.hi:.0f}",
                      Text(f"{span:.1f}", style=style), _bar(t.lo, t.hi, t.current, full=m.resolution))
    return table


def range_screen(recorder: Recorder, keys: KeyReader, console: Console, *, poll_hz: float = 60.0,
                 duration_s: float | None = None) -> None:
    """Poll and show the ranges until Enter (or `duration_s`); the readings at that moment are neutral.

    Raises Aborted on Esc/q.
    """
    help_text = Text.from_markup("Move every joint by hand through its whole safe range, then let it rest at "
                                 "neutral and press [bold]Enter[/].  [bold]Esc[/]/[bold]q[/] cancels.")
    title = "range of motion (ticks, torque off)"
    start = time.monotonic()
    last_draw = 0.0
    with Live(Group(help_text, range_table(recorder, title)), console=console, auto_refresh=False,
              transient=False) as live:
        while True:
            try:
                recorder.poll()
            except BusError as err:
                live.update(Group(help_text, Text(str(err), style="red")), refresh=True)
            now = time.monotonic()
            if now - last_draw >= 1.0 / REFRESH_HZ:
                live.update(Group(help_text, range_table(recorder, title)), refresh=True)
                last_draw = now
            if duration_s is not None and now - start >= duration_s:
                break
            k = keys.read(1.0 / poll_hz)
            if k in ("enter",):
                break
            if k in ("esc", "q", "eof"):
                raise Aborted("range recording cancelled")
        recorder.poll()
        live.update(Group(help_text, range_table(recorder, title)), refresh=True)


# --- poses ----------------------------------------------------------------------------------------

@dataclass
class PoseScreenState:
    """What the pose screen shows besides the servos: the checklist and a status line."""

    checklist: list[str]
    current: int = 0
    saved: dict[str, dict[str, float]] | None = None
    status: str = ""

    @property
    def pose(self) -> str:
        return self.checklist[self.current]


POSE_HELP = ("[bold]↑↓[/] servo  [bold]←→[/] nudge {fine:g}°  [bold]PgUp/PgDn[/] or [bold]+/-[/] {coarse:g}°  "
             "[bold]Tab[/]/[bold]n[/] next pose  [bold]p[/] previous  [bold]Enter[/] save pose  "
             "[bold]t[/] torque on/off (pose by hand)  [bold]0[/] back to neutral  [bold]q[/] done  [bold]Esc[/] cancel")


def pose_view(poser: Poser, st: PoseScreenState, present: dict[str, float], limp: set[str]) -> Group:
    table = Table(title=f"pose: [bold]{st.pose}[/]", title_justify="left")
    for col in ("", "servo", "goal °", "now °", "min °", "max °", "torque"):
        table.add_column(col, no_wrap=True, justify="left" if col in ("", "servo", "torque") else "right")
    for i, s in enumerate(poser.profile.servos):
        mark = "▶" if i == poser.selected else ""
        now = present.get(s.name, math.nan)
        table.add_row(mark, s.name, f"{poser.goals[s.name]:+.1f}", "—" if math.isnan(now) else f"{now:+.1f}",
                      f"{s.min_deg:g}", f"{s.max_deg:g}", "off (by hand)" if s.name in limp else "on",
                      style="bold" if i == poser.selected else None)
    saved = st.saved or {}
    items = [f"[green]✓ {p}[/]" if p in saved else (f"[bold reverse]{p}[/]" if p == st.pose else p)
             for p in st.checklist]
    lines = [Text.from_markup("poses: " + "  ".join(items)),
             Text.from_markup(POSE_HELP.format(fine=poser.fine_deg, coarse=poser.coarse_deg))]
    if st.status:
        lines.append(Text(st.status, style="cyan"))
    return Group(table, *lines)


def pose_screen(poser: Poser, checklist: Sequence[str], keys: KeyReader, console: Console, *,
                send: Callable[[dict[str, float]], None], read: Callable[[], dict[str, float]],
                set_limp: Callable[[str, bool], None],
                recorded: dict[str, dict[str, float]] | None = None) -> dict[str, dict[str, float]]:
    """Pose the face with the keyboard; returns the poses saved (name → servo → degrees).

    `send` drives the goals, `read` returns present positions, `set_limp(name, True)` releases a
    servo so it can be posed by hand (its present position is then what gets saved).
    """
    st = PoseScreenState(list(checklist), saved=dict(recorded or {}))
    limp: set[str] = set()
    send(dict(poser.goals))
    with Live(pose_view(poser, st, read(), limp), console=console, auto_refresh=False) as live:
        while True:
            k = keys.read(1.0 / REFRESH_HZ)
            if k is not None:
                st.status = ""
            if k in ("up", "k"):
                poser.select(-1)
            elif k in ("down", "j"):
                poser.select(1)
            elif k in ("right", "l"):
                poser.nudge(1)
            elif k in ("left", "h"):
                poser.nudge(-1)
            elif k in ("pgup", "+", "="):
                poser.nudge(1, coarse=True)
            elif k in ("pgdn", "-", "_"):
                poser.nudge(-1, coarse=True)
            elif k in ("tab", "n"):
                st.current = (st.current + 1) % len(st.checklist)
            elif k in ("shift-tab", "p"):
                st.current = (st.current - 1) % len(st.checklist)
            elif k == "0":
                poser.load({s.name: s.neutral_deg for s in poser.profile.servos})
                if st.saved and "neutral" in st.saved:
                    poser.load(st.saved["neutral"])
                st.status = "back to neutral"
            elif k == "t":
                name = poser.name
                if name in limp:
                    here = read().get(name)
                    if here is not None and math.isfinite(here):
                        poser.load({name: here})
                    send(dict(poser.goals))
                    set_limp(name, False)
                    limp.discard(name)
                    st.status = f"{name}: torque on, holding {poser.goals[name]:+.1f}°"
                else:
                    set_limp(name, True)
                    limp.add(name)
                    st.status = f"{name}: torque off; move it by hand"
            elif k == "enter":
                here = read()
                pose = {n: (here[n] if n in limp and math.isfinite(here.get(n, math.nan)) else v)
                        for n, v in poser.goals.items()}
                assert st.saved is not None
                st.saved[st.pose] = {n: round(v, 2) for n, v in pose.items()}
                st.status = f"saved {st.pose}"
                if st.current + 1 < len(st.checklist):
                    st.current += 1
                    if st.pose in st.saved:
                        poser.load(st.saved[st.pose])
            elif k in ("q",):
                break
            elif k in ("esc", "eof"):
                raise Aborted("posing cancelled")
            if k is not None:
                send(dict(poser.goals))
            live.update(pose_view(poser, st, read(), limp), refresh=True)
    return st.saved or {}
