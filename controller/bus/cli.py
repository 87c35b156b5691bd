"""`animaface bus scan|monitor` and `animaface emulate`: find, watch and stand in for servo buses.

`bus_app` is a Typer sub-app and `emulate` a plain command function; controller/cli.py registers
them (`app.add_typer(bus_app, name="bus")`, `app.command()(emulate)`). Errors are AnimafaceError
(BusError, ProfileError), which the main entry point prints as one line.
"""

from __future__ import annotations

import math
import time
from enum import Enum
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.console import Console
from rich.live import Live
from rich.table import Table

from animaface.controller.bus.base import ServoState
from animaface.controller.bus.ids import parse_ids
from animaface.controller.errors import AnimafaceError, BusError

bus_app = typer.Typer(help="Find and watch the servos on a Dynamixel or Feetech bus.", no_args_is_help=True)
err_console = Console(stderr=True, soft_wrap=True)


class BusProtocol(str, Enum):
    dynamixel = "dynamixel"
    feetech = "feetech"


DEFAULT_MODEL = {BusProtocol.dynamixel: "XL330-M288", BusProtocol.feetech: "STS3215"}

PortOpt = Annotated[str, typer.Option("--port", help="Serial device: /dev/ttyUSB0, /dev/ttyACM0, or an emulator's pty.")]


def parse_id_option(spec: str) -> list[int]:
    """An --ids option (1-8, 1,2,5, 0-252) as IDs; a one-line error when it does not parse."""
    try:
        return parse_ids(spec)
    except ValueError as err:
        raise AnimafaceError(f"--ids {err}") from None


@bus_app.command("scan")
def scan(
    port: PortOpt,
    protocol: Annotated[Optional[BusProtocol], typer.Option("--protocol", help="Only this protocol (default: both).")] = None,
    baud: Annotated[Optional[list[int]], typer.Option("--baud", help="Baud rate to try (repeatable; default: the usual ones).")] = None,
    ids: Annotated[str, typer.Option("--ids", help="IDs to ping, e.g. 0-252 or 1-20,100.")] = "0-252",
    timeout_ms: Annotated[float, typer.Option("--timeout-ms", help="Wait beyond wire time per PING.")] = 3.0,
) -> None:
    """PING every ID at every baud rate and list the servos that answer (any ID, any baud)."""
    from animaface.controller.bus import dynamixel, feetech

    id_list = parse_id_option(ids)
    found = []
    if protocol in (None, BusProtocol.dynamixel):
        found += dynamixel.scan(port, id_list, baud or dynamixel.DYNAMIXEL_SCAN_BAUDS, timeout_ms)
    if protocol in (None, BusProtocol.feetech):
        found += feetech.scan(port, id_list, baud or feetech.FEETECH_SCAN_BAUDS, timeout_ms)
    if not found:
        raise BusError(f"{port}: no servo answered; check power (servos need their own supply), the adapter's "
                       "TTL/RS-485 setting, and try --baud with the rate you set")
    table = Table(title=f"servos on {port}")
    for col in ("protocol", "baud", "id", "model number", "model"):
        table.add_column(col, no_wrap=True)
    for f in found:
        table.add_row(f.protocol, str(f.baud), str(f.id), str(f.model_number), f.model or "unknown")
    Console().print(table)


def _state_table(title: str, states: dict[str, ServoState], ids: dict[str, int]) -> Table:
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


@bus_app.command("monitor")
def monitor(
    head: Annotated[str, typer.Option("--head", help="Head profile: shipped name (dynamixel_xl330, feetech_sts3215) or YAML path.")],
    port: Annotated[Optional[str], typer.Option("--port", help="Serial device (default: the profile's bus.port).")] = None,
    rate: Annotated[float, typer.Option("--rate", help="Refreshes per second.")] = 10.0,
    seconds: Annotated[Optional[float], typer.Option("--seconds", help="Stop after this long (default: Ctrl-C).")] = None,
) -> None:
    """A live table of every servo's state, refreshing in place. Torque is left as it is."""
    from animaface.controller.profile import load_profile
    from animaface.controller.bus.dynamixel import DynamixelBus
    from animaface.controller.bus.feetech import FeetechBus

    profile = load_profile(head)
    if profile.bus.kind not in ("dynamixel", "feetech"):
        raise AnimafaceError(f"head {profile.name!r} has a {profile.bus.kind} bus; monitor needs a dynamixel or "
                             "feetech head")
    if rate <= 0:
        raise AnimafaceError("--rate must be positive")
    driver = DynamixelBus if profile.bus.kind == "dynamixel" else FeetechBus
    bus = driver(profile, port=port, prepare=False)  # look, do not touch: no register is written
    ids = {s.name: s.id for s in profile.servos}
    bus.connect()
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


def emulate(
    protocol: Annotated[BusProtocol, typer.Argument(help="dynamixel (Protocol 2.0) or feetech (STS/SCS).")],
    ids: Annotated[str, typer.Option("--ids", help="Servo IDs, e.g. 1-8 or 1,2,5.")] = "1-8",
    model: Annotated[Optional[str], typer.Option("--model", help="XL330-M288, XL430-W250, XM430-W350, STS3215, SCS0009, SCS15 (default: XL330-M288 / STS3215).")] = None,
    baud: Annotated[int, typer.Option("--baud", help="Baud rate the servos listen at.")] = 1_000_000,
    link: Annotated[Optional[Path], typer.Option("--link", help="Also make this symlink to the pty (a stable path).")] = None,
    silent: Annotated[Optional[list[int]], typer.Option("--silent", help="Servo ID that never answers (repeatable).")] = None,
    alarm: Annotated[Optional[list[str]], typer.Option("--alarm", help="ID:ALARM raised at start, e.g. 3:overload (repeatable).")] = None,
    head: Annotated[Optional[str], typer.Option("--head", help="Emulate this head profile's servos (IDs, models) and link them to the MuJoCo face.")] = None,
) -> None:
    """Emulated servos on a pseudo-terminal: prints the device path, serves until Ctrl-C."""
    from animaface.controller.bus.tables import model as lookup_model
    from animaface.sim.emulator import EmulatedServo, Emulator

    face = None
    try:
        if head is not None:
            from animaface.controller.profile import load_profile
            from animaface.sim.facelink import FaceLink

            profile = load_profile(head)
            if profile.bus.kind != protocol.value:
                raise AnimafaceError(f"--head {head}: a {profile.bus.kind} head; emulate {profile.bus.kind} for it")
            face = FaceLink(profile)
            emu = Emulator(protocol.value, [EmulatedServo(lookup_model(s.model), s.id, baud=baud) for s in profile.servos],
                           link_path=link)
            emu.link(face, rate_hz=200.0)
            m = lookup_model(profile.servos[0].model)
            ids = ",".join(str(s.id) for s in profile.servos)
        else:
            m = lookup_model(model or DEFAULT_MODEL[protocol])
            emu = Emulator.with_servos(protocol.value, parse_id_option(ids), m.name, baud=baud, link_path=link)
    except (KeyError, ValueError) as err:
        raise AnimafaceError(str(err.args[0] if err.args else err)) from None
    try:
        for sid in silent or []:
            emu.set_silent(sid)
        for spec in alarm or []:
            alarm_id, _, alarm_name = spec.partition(":")
            emu.raise_alarm(int(alarm_id), alarm_name)
    except (KeyError, ValueError) as err:
        raise AnimafaceError(f"--silent/--alarm: {err.args[0] if err.args else err}") from None

    try:  # until Ctrl-C or SIGTERM (controller.stopping.Stopped)
        emu.start()
        linked = f", moving the MuJoCo face as {head}" if face is not None else ""
        err_console.print(f"{len(emu.ids)} emulated {m.name} ({protocol.value}) at {baud} baud, IDs "
                          f"{ids}{linked}; open {emu.port}. Ctrl-C stops.")
        typer.echo(emu.port)  # last, so nothing here competes with the serving thread once it is read
        while True:
            time.sleep(0.2)
    finally:
        emu.stop()
