"""The controller's commands: retarget, head, track, and the controller's benchmarks; `new_app`
makes the `animaface` Typer app these and every subsystem's commands register into.

Each command module (this one, `bus/cli.py`, `data/cli.py`, `model/cli.py`, `calibration/cli.py`,
`sim/cli.py`) has one `register(app, bench_app)`; the `animaface` entry point (`sim/cli.py`, the
top of the import graph) calls them all. Only typer is imported at module level, so start-up
stays fast; what a command needs is imported when it runs. User mistakes (AnimafaceError) print
one line and exit 2. Option names mean one thing everywhere (`controller/options.py`).
"""


import json
import logging
import os
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

from animaface.controller.errors import AnimafaceError
from animaface.controller.options import BaudOpt, HeadOpt, PortOpt, Protocol, ProtocolOpt, ServoModelOpt


def err_console():  # noqa: ANN201 - rich is imported here, not at start-up
    """Where commands tell the user what they did (stderr; stdout is for data such as JSON)."""
    from rich.console import Console

    return Console(stderr=True, soft_wrap=True)


def tell(text: str) -> None:
    """Print one line for the user on stderr, exactly as `err_console().print(text)` would: rich's
    console costs 0.04 s of start-up to import, so a line that rich would write unchanged (stderr is
    no terminal; no markup, emoji code, tab or control character in it) is written directly."""
    if _plain_stderr() and "[" not in text and text.count(":") < 2 and text.isprintable():
        sys.stderr.write(text + "\n")
        sys.stderr.flush()
    else:
        err_console().print(text)


def stderr_is_terminal() -> bool:
    """Whether rich takes stderr for a terminal (colours, live views): False without importing rich
    where it could not."""
    return False if _plain_stderr() else err_console().is_terminal


def _plain_stderr() -> bool:
    """True where rich would certainly treat stderr as a plain file: it is not a terminal, and no
    variable that makes rich treat it as one is set (nor is this IDLE or IPython)."""
    stream = sys.stderr
    if stream is None or "idlelib" in sys.modules or "IPython" in sys.modules:
        return False
    if any(os.environ.get(name) is not None for name in ("FORCE_COLOR", "TTY_COMPATIBLE")):
        return False
    try:
        return not stream.isatty()
    except (AttributeError, ValueError):  # no isatty, or a closed stream: rich decides
        return False


def _verbosity(verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Log debug detail.")] = False) -> None:
    logging.basicConfig(level=logging.DEBUG if verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")


def new_app(with_commands: bool = True) -> tuple[typer.Typer, typer.Typer]:
    """A fresh `animaface` app and its `bench` group, with the controller's own commands unless
    `with_commands` is False (an app for one command of another module: sim/cli.py SOLO_COMMANDS)."""
    app = typer.Typer(
        name="animaface",
        help="Make a robot face speak: speech or blendshape tracks → servo angles → Dynamixel, Feetech, the "
             "PWM bridge or a MuJoCo face.",
        no_args_is_help=True, pretty_exceptions_enable=False, add_completion=False,
        rich_markup_mode=None)  # plain help: rendering it with rich costs more start-up than the target allows
    app.callback()(_verbosity)
    bench_app = typer.Typer(help="Benchmarks that print JSON (record them in docs/benchmarks.md).", no_args_is_help=True)
    app.add_typer(bench_app, name="bench")
    if with_commands:
        register(app, bench_app)
    return app, bench_app


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    """The controller's commands, and those of the controller's subsystems (bus, data, model)."""
    from animaface.controller.bus.cli import register as register_bus
    from animaface.controller.data.cli import register as register_data
    from animaface.controller.model.cli import register as register_model

    app.command("retarget")(retarget)
    head_app = typer.Typer(help="Inspect and validate head profiles.", no_args_is_help=True)
    head_app.command("check")(head_check)
    head_app.command("list")(head_list)
    app.add_typer(head_app, name="head")
    track_app = typer.Typer(help="Convert and inspect blendshape tracks.", no_args_is_help=True)
    track_app.command("convert")(track_convert)
    app.add_typer(track_app, name="track")
    audio_app = typer.Typer(help="Sound devices (PortAudio) for play and live.", no_args_is_help=True)
    audio_app.command("devices")(audio_devices)
    app.add_typer(audio_app, name="audio")
    bench_app.command("memory")(bench_memory)
    bench_app.command("bus")(bench_bus)
    for subsystem in (register_bus, register_data, register_model):
        subsystem(app, bench_app)


def audio_devices(
    as_json: Annotated[bool, typer.Option("--json", help="Print the list as JSON.")] = False,
) -> None:
    """The sound inputs and outputs PortAudio sees: what --audio-device, --input and --speaker take."""
    from dataclasses import asdict

    from animaface.controller.sound import devices

    found = devices()
    if as_json:
        typer.echo(json.dumps([asdict(d) for d in found], indent=2))
        return
    from rich.table import Table

    console = err_console()
    if not found:
        console.print("PortAudio lists no sound devices (no sound card?): play with --no-audio")
        return
    table = Table(title="sound devices")
    for col in ("#", "name", "host API", "in", "out", "rate Hz", "default"):
        table.add_column(col, justify="right" if col in ("#", "in", "out", "rate Hz") else "left")
    for d in found:
        default = " ".join(w for w, on in (("input", d.default_input), ("output", d.default_output)) if on)
        table.add_row(str(d.index), d.name, d.hostapi, str(d.inputs), str(d.outputs), f"{d.default_rate:g}", default)
    console.print(table)


def retarget(
    track: Annotated[Path, typer.Argument(help="Blendshape track (.csv with a time column, Live Link Face .csv, or .json).")],
    out: Annotated[Path, typer.Option("--out", help="Servo angles CSV to write: time, then one column per servo (degrees).")],
    head: HeadOpt = "sim",
    no_compensation: Annotated[bool, typer.Option("--no-compensation", help="Send each target at its own time instead of L_i early.")] = False,
) -> None:
    """Turn a blendshape track into the servo commands a head would be sent, cycle by cycle."""
    from animaface.controller.playback import iter_plan, write_plan_csv
    from animaface.controller.profile import load_profile
    from animaface.controller.trackio import iter_track

    profile = load_profile(head)
    plan = iter_plan(iter_track(track), profile, compensate=not no_compensation)  # constant memory, any length
    cycles, first, names = write_plan_csv(plan, out, inputs=[track, Path(head)])
    err_console().print(f"wrote {out}: {cycles} cycles at {profile.control_rate_hz:g} Hz for "
                        f"{len(names)} servos ({', '.join(names)}), starting at {first:+.3f} s")


def head_check(profile: Annotated[str, typer.Argument(help="Head profile: a shipped name or a YAML file.")]) -> None:
    """Validate a head profile and show its servos."""
    from rich.console import Console
    from rich.table import Table

    from animaface.controller.profile import load_profile

    p = load_profile(profile)
    table = Table(title=f"{p.name} ({p.bus.kind} bus, {p.control_rate_hz:g} Hz)")
    for col in ("servo", "id", "model", "neutral°", "min°", "max°", "speed°/s", "latency ms"):
        table.add_column(col, no_wrap=True)
    table.add_column("mapped from", overflow="fold")
    for s in p.servos:
        mapped = " ".join(f"{k}{w:+g}" for k, w in s.mapping.weights.items()) if s.mapping else "—"
        table.add_row(s.name, str(s.id), s.model, f"{s.neutral_deg:g}", f"{s.min_deg:g}", f"{s.max_deg:g}",
                      f"{s.max_speed_dps:g}", f"{s.latency.dead_time_s * 1e3:.0f}+{s.latency.time_constant_s * 1e3:.0f}", mapped)
    Console().print(table)


def head_list() -> None:
    """List the head profiles that ship with animaface."""
    from animaface.controller.profile import shipped_profiles

    for name, path in sorted(shipped_profiles().items()):
        typer.echo(f"{name}\t{path}")


def track_convert(
    src: Annotated[Path, typer.Argument(help="Track to read (format detected).")],
    dst: Annotated[Path, typer.Argument(help="Track to write.")],
    to: Annotated[str, typer.Option("--to", help="csv, livelink or json.")] = "csv",
    fps: Annotated[Optional[float], typer.Option("--fps", help="Resample to this rate (Live Link: 30 or 60).")] = None,
) -> None:
    """Convert a track between CSV, Live Link Face CSV and JSON, optionally resampling (any length:
    it is read, resampled and written chunk by chunk)."""
    from animaface.controller.track import check_fps, iter_resample
    from animaface.controller.trackio import FORMATS, iter_track, write_track

    if to not in FORMATS:
        raise AnimafaceError(f"--to {to!r}: use one of {', '.join(FORMATS)}")
    if fps is not None:
        check_fps(fps, "--fps")
    chunks = iter_track(src)
    if fps is not None and to != "livelink":
        chunks = iter_resample(chunks, fps)
    frames = write_track(chunks, dst, to, fps=fps or 60.0, inputs=[src])  # type: ignore[arg-type]
    err_console().print(f"wrote {dst} ({to}, {frames} frames)")


def bench_memory(
    hours: Annotated[float, typer.Option("--hours", help="Hours of speech for infer.")] = 2.0,
    track_mb: Annotated[float, typer.Option("--track-mb", help="Size of the track for retarget and convert, MB.")] = 100.0,
) -> None:
    """Peak memory of infer, retarget and track convert on long inputs (each its own process)."""
    from animaface.controller.bench import memory

    if not (0 < hours <= 24 and 0 < track_mb <= 10_000):
        raise AnimafaceError("--hours must be in (0, 24] and --track-mb in (0, 10000]")
    typer.echo(json.dumps(memory(hours, track_mb), indent=2))


def bench_bus(
    protocol: ProtocolOpt = Protocol.dynamixel,
    servos: Annotated[str, typer.Option("--servos", help="Servo counts to run, comma-separated.")] = "8,16",
    baud: BaudOpt = 1_000_000,
    rate: Annotated[float, typer.Option("--rate", help="Control rate, Hz.")] = 100.0,
    seconds: Annotated[float, typer.Option("--seconds", help="Duration of each run.")] = 60.0,
    port: PortOpt = None,
    servo_model: ServoModelOpt = None,
    latency_timer_ms: Annotated[float, typer.Option("--latency-timer-ms", help="The adapter's USB latency timer "
                                                    "(a pty has none: 1).")] = 1.0,
    timeout_ms: Annotated[float, typer.Option("--timeout-ms", help="Longest wait for a servo's answer, ms (a slow "
                                              "board or a busy machine needs more).")] = 10.0,
) -> None:
    """The control loop against the emulator (or servos already on --port, IDs 1..N: a board such as
    the PWM bridge): achieved rate, cycle p50/p99/max, misses, wire bound."""
    from animaface.controller.bus.bench import bench_bus as run

    try:
        counts = [int(x) for x in servos.split(",")]
    except ValueError:
        raise AnimafaceError(f"--servos {servos!r}: give servo counts such as 8,16") from None
    if not counts or min(counts) < 1 or max(counts) > 253:
        raise AnimafaceError(f"--servos {servos!r}: each count must be 1..253")
    if not (0 < rate <= 1000 and 0 < seconds <= 86_400 and 0 < latency_timer_ms <= 500 and 0 < timeout_ms <= 1000):
        raise AnimafaceError("--rate must be in (0, 1000] Hz, --seconds in (0, 86400], --latency-timer-ms in (0, 500], "
                             "--timeout-ms in (0, 1000]")
    results = []
    for n in counts:
        where = port or "the emulator"
        err_console().print(f"bench bus: {protocol.value}, {n} servos on {where}, {baud} baud, {rate:g} Hz for "
                            f"{seconds:g} s")
        results.append(run(protocol.value, n, baud, rate, seconds, port=port, model=servo_model,
                           latency_timer_ms=latency_timer_ms, timeout_ms=timeout_ms))
    typer.echo(json.dumps(results, indent=2))
