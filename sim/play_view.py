"""The terminal view while a show plays: cue, time, per-servo goal / position / alarms, deadline
misses and how late commands go out against the sound."""

from __future__ import annotations

from types import TracebackType

from rich.console import Console, Group
from rich.live import Live
from rich.table import Table
from rich.text import Text

from animaface.controller.bake import Plan
from animaface.controller.player import Cycle


class PlayView:
    """A rich Live view, refreshed a few times a second from the last cycle (`update` is cheap)."""

    def __init__(self, plan: Plan, console: Console) -> None:
        self.plan = plan
        self.console = console
        self.last: Cycle | None = None
        self.cycles = 0
        self.late_max_ms = 0.0
        self._live = Live(get_renderable=self._render, console=console, refresh_per_second=4, transient=True)

    def update(self, cycle: Cycle) -> None:
        self.last = cycle
        self.cycles += 1
        self.late_max_ms = max(self.late_max_ms, cycle.late_s * 1e3)

    def _render(self) -> Group:
        c = self.last
        if c is None:
            return Group(Text("starting…"))
        cue = self.plan.cue_at(c.show_s)
        head = Text(f"{cue.label if cue else '(rest)'}   {max(c.show_s, 0):6.1f} / {self.plan.end_s:.1f} s   "
                    f"late {c.late_s * 1e3:4.1f} ms (max {self.late_max_ms:.1f})")
        table = Table(box=None, pad_edge=False)
        for col in ("servo", "goal °", "at °", "alarms"):
            table.add_column(col, justify="left" if col in ("servo", "alarms") else "right")
        for name, goal in zip(self.plan.names, c.goals):
            st = c.state.get(name)
            at = "—" if st is None or st.faulted else f"{st.position_deg:6.1f}"
            alarms = "not answering" if st is not None and st.faulted else ", ".join(st.alarms) if st else ""
            table.add_row(name, f"{goal:6.1f}", at, alarms)
        return Group(head, table)

    def __enter__(self) -> "PlayView":
        self._live.start()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self._live.stop()
