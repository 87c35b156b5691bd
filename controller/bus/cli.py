"""`animaface bus scan|monitor`: find and watch the servos on a bus (the emulator that stands in
for one is a sim command, sim/cli.py). Errors are AnimafaceError (BusError, ProfileError), which
the entry point prints as one line.
"""


import math
import time
from typing import TYPE_CHECKING, Annotated, Optional

import typer

from animaface.controller.bus.ids import parse_ids
from animaface.controller.errors import AnimafaceError, BusError
from animaface.controller.options import HeadOpt, IdsOpt, PortOpt, PortRequired, Protocol, seconds_option

if TYPE_CHECKING:
    from rich.table import Table

    from animaface.controller.bus.base import ServoState

DEFAULT_MODEL = {Protocol.dynamixel: "XL330-M288", Protocol.feetech: "STS3215"}


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    """`animaface bus scan|monitor`."""
    bus_app = typer.Typer(help="Find and watch the servos on a Dynamixel or Feetech bus.", no_args_is_help=True)
    bus_app.command("scan")(scan)
    bus_app.command("monitor")(monitor)
    app.add_typer(bus_app, name="bus")


def parse_id_option(spec: str) -> list[int]:
    """An --ids option (1-8, 1,2,5, 0-252) as IDs; a one-line error when it does not parse."""
    try:
        return parse_ids(spec)
    except ValueError as err:
        raise AnimafaceError(f"--ids {err}") from None


def scan(
    port: PortRequired,
    protocol: Annotated[Optional[Protocol], typer.Option("--protocol", help="Bus protocol family (default: both).")] = None,
    baud: Annotated[Optional[list[int]], typer.Option("--baud", help="Baud rate to try, bits per second (repeatable; "
                                                      "default: the usual ones).")] = None,
    ids: IdsOpt = "0-252",
    timeout_ms: Annotated[float, typer.Option("--timeout-ms", help="Wait beyond wire time per PING.")] = 3.0,
) -> None:
    """PING every ID at every baud rate and list the servos that answer (any ID, any baud)."""
    from animaface.controller.bus import dynamixel, feetech

    id_list = parse_id_option(ids)
    found = []
    if protocol in (None, Protocol.dynamixel):
        found += dynamixel.scan(port, id_list, baud or dynamixel.DYNAMIXEL_SCAN_BAUDS, timeout_ms)
    if protocol in (None, Protocol.feetech):
        found += feetech.scan(port, id_list, baud or feetech.FEETECH_SCAN_BAUDS, timeout_ms)
    if not found:
        raise BusError(f"{port}: no servo answered; check power (servos need their own supply), the adapter's "
                       "TTL/RS-485 setting, and try --baud with the rate you set")
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"servos on {port}")
    for col in ("protocol", "baud", "id", "model number", "model"):
        table.add_column(col, no_wrap=True)
    for f in found:
        table.add_row(f.protocol, str(f.baud), str(f.id), str(f.model_number), f.model or "unknown")
    Console().print(table)


def _state_table(title: str, states: "dict[str, ServoState]", ids: dict[str, int]) -> "Table":
    from rich.table import Table

    table = Table(title=title)
    for col in ("servo", "id", "pos °", "vel °/s", "load %", "V", "°C", "alarms", "status"):
        table.add_column(col, no_wrap=True, justify="left" if col in ("servo", "alarms", "status") else "right")

    def num(v: float, fmt: str) -> str:
        return "—" if math.isnan(v) else format(v, fmt)

    for name, s in states.items():
        status = "[bold red]NO ANSWER[/]" if s.faulted else ("[yellow]ALARM[/]" if s.alarms else "[green]ok[/]")
        table.add_row(name, str(ids[name]), num(s.position_deg, "+.2f"), num(s.velocity_dps, "+.1f"),
                      num(100 * s.load, "+.1f"), num(s.voltage_v, ".1f"), num(s.temperature_c, ".0f"),
                      ", ".join(s.alarms) or "—", status)
    return table


def monitor(
    head: HeadOpt,
    port: PortOpt = None,
    rate: Annotated[float, typer.Option("--rate", help="Refreshes per second.")] = 10.0,
    seconds: Annotated[Optional[float], seconds_option("Stop after this long (default: Ctrl-C).")] = None,
) -> None:
    """A live table of every servo's state, refreshing in place. Torque is left as it is."""
    from rich.console import Console
    from rich.live import Live
    from rich.table import Table

    from animaface.controller.bus import open_bus
    from animaface.controller.profile import load_profile

    profile = load_profile(head)
    if not (0 < rate <= 100):
        raise AnimafaceError("--rate must be in (0, 100] refreshes per second")
    bus = open_bus(profile, port, prepare=False)  # look, do not touch: no register is written
    ids = {s.name: s.id for s in profile.servos}
    title = f"{profile.name} on {bus.port_name} at {bus.baud} baud"
    end = time.monotonic() + seconds if seconds is not None else math.inf
    try:
        with Live(_state_table(title, bus.sync_read_state(), ids), console=Console(), auto_refresh=False) as live:
            while time.monotonic() < end:
                time.sleep(min(1.0 / rate, max(0.0, end - time.monotonic())))
                try:
                    live.update(_state_table(title, bus.sync_read_state(), ids), refresh=True)
                except BusError as err:
                    live.update(Table(title=f"{title}: {err}"), refresh=True)
    finally:  # Ctrl-C or SIGTERM (controller.stopping.Stopped) ends it too
        bus.close()
