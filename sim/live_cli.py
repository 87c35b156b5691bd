"""`animaface live` (live lip-sync from a microphone, a pipe or a file) and `animaface bench live`.

Only typer at module level: the engine, sounddevice and the sim are imported when a command runs.
"""


import json
import sys
from enum import Enum
from pathlib import Path
from typing import Annotated, Any, Optional

import typer

from animaface.controller.errors import AnimafaceError
from animaface.controller.options import (
    HeadOpt,
    HeightOpt,
    ModelOpt,
    PortOpt,
    WidthOpt,
    check_video_size,
    head_option,
    seconds_option,
)


class Format(str, Enum):
    """Raw PCM sample formats on stdin."""

    s16 = "s16"
    f32 = "f32"


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    """The live commands."""
    app.command("live")(live)
    bench_app.command("live")(bench_live)


def live(
    head: HeadOpt,
    port: PortOpt = None,
    input_device: Annotated[Optional[str], typer.Option("--input", help="Capture device: number or (part of) its name "
                                                        "(see `animaface audio devices`). Default: the default input.")] = None,
    input_rate: Annotated[Optional[int], typer.Option("--input-rate", help="Capture rate, Hz (default: the device's).")] = None,
    stdin: Annotated[bool, typer.Option("--stdin", help="Read raw mono PCM from stdin (--rate, --sample-format).")] = False,
    rate: Annotated[int, typer.Option("--rate", help="Sample rate of the PCM on stdin, Hz.")] = 16_000,
    fmt: Annotated[Format, typer.Option("--sample-format", help="Sample format of the PCM on stdin (little-endian).")] = Format.s16,
    file: Annotated[Optional[Path], typer.Option("--file", help="A sound file, played in real time as if spoken now.")] = None,
    speaker: Annotated[Optional[str], typer.Option("--speaker", help="Replay the voice through this output device, "
                                                   "delayed so that lips and sound meet.")] = None,
    model: ModelOpt = None,
    seconds: Annotated[Optional[float], seconds_option("Stop after this many seconds (default: until the input ends, "
                                                       "or Ctrl-C).")] = None,
    render: Annotated[Optional[Path], typer.Option("--render", help="Also write the run as an MP4 of the sim face, "
                                                   "with the sound as heard.")] = None,
    width: WidthOpt = 640,
    height: HeightOpt = 480,
    view: Annotated[Optional[bool], typer.Option("--view/--no-view", help="The live terminal view (default: on a "
                                                 "terminal).")] = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print the end report as JSON on stdout.")] = False,
) -> None:
    """Live lip-sync: sound as it happens (microphone, pipe, file) moves the head, at the head's rate."""
    from animaface.controller.cli import err_console
    from animaface.controller.profile import load_profile
    from animaface.controller.stopping import driving

    chosen = [name for name, on in (("--input", input_device is not None), ("--stdin", stdin), ("--file", file is not None))
              if on]
    if len(chosen) > 1:
        raise AnimafaceError(f"{' and '.join(chosen)}: give one input (a device with --input, a pipe with --stdin, "
                             "or --file)")
    if seconds is not None and not 0 < seconds <= 7 * 24 * 3600:
        raise AnimafaceError("--seconds must be positive (and at most a week)")
    if render is not None:
        from animaface.controller.files import check_output

        if render.suffix.lower() != ".mp4":
            raise AnimafaceError(f"--render {render}: give a name ending in .mp4")
        check_video_size(width, height)
        check_output(render, inputs=[file, model])
    console = err_console()
    profile = load_profile(head)
    source = _source(input_device, input_rate, stdin, rate, fmt.value, file)
    bus = _open_bus(profile, port)
    recording = None
    if render is not None:
        from animaface.sim.live_render import LiveRecording

        recording = LiveRecording(profile.servo_names, source.rate)
    from animaface.controller.live import LiveEngine

    engine = LiveEngine(profile, bus, source, model=model, speaker=speaker, notify=lambda m: console.print(m),
                        on_cycle=recording.on_cycle if recording else None,
                        on_sound=recording.on_sound if recording else None)
    show = sys.stderr.isatty() if view is None else view
    finished = False
    with driving(bus, connect=False):
        _intro(console, engine, profile)
        try:
            if show:
                with _view(console, engine):
                    engine.run(seconds)
            else:
                engine.run(seconds)
            finished = True
        finally:
            report = engine.report()
            for line in _report_lines(report):
                console.print(line, highlight=False)
            for line in bus.report().lines() if hasattr(bus, "report") else []:
                console.print(line, highlight=False)
    if json_out:
        typer.echo(json.dumps(report, indent=2))
    if render is not None and finished and recording is not None:
        from animaface.sim.live_render import render_live

        n = render_live(recording, profile, render, sound_delay_s=engine.plan.speaker_delay_s if speaker else 0.0,
                        width=width, height=height)
        console.print(f"wrote {render}: {n} frames")


def _source(device: Optional[str], device_rate: Optional[int], stdin: bool, rate: int, fmt: str,
            file: Optional[Path]) -> Any:
    from animaface.controller.listen import DeviceInput, FileInput, StdinInput

    if stdin:
        if sys.stdin.isatty():
            raise AnimafaceError("--stdin: stdin is a terminal; pipe raw PCM in (e.g. piper --output-raw | animaface "
                                 "live --stdin --rate 22050)")
        return StdinInput(rate, fmt)  # type: ignore[arg-type]
    if file is not None:
        return FileInput(file)
    return DeviceInput(device, device_rate)


def _open_bus(profile: Any, port: Optional[str]) -> Any:
    if profile.bus.kind == "sim":
        from animaface.sim.live_render import LiveSimBus

        bus = LiveSimBus(profile)
        bus.connect()
        return bus
    from animaface.controller.bus import open_bus

    return open_bus(profile, port)


def _intro(console: Any, engine: Any, profile: Any) -> None:
    plan = engine.plan
    if engine.replay:
        console.print(f"live: {engine.source.name} → {profile.name}; speaker delayed {plan.speaker_delay_s * 1e3:.0f} ms "
                      "so the mouth and the sound meet. Ctrl-C stops.", highlight=False)
    else:
        late = max(engine.model_latency_s + s.latency.total_s for s in profile.servos)
        console.print(f"live: {engine.source.name} → {profile.name}; the mouth follows the voice by up to "
                      f"{late * 1e3:.0f} ms (model {engine.model_latency_s * 1e3:.0f} ms + servo). Ctrl-C stops.",
                      highlight=False)


def _report_lines(r: dict[str, Any]) -> list[str]:
    lines = [f"live: {r['seconds_of_sound']:.1f} s of sound from {r['input']}, {r['frames']} frames, latency "
             f"p50 {r['latency_ms_p50']:.0f} ms / p99 {r['latency_ms_p99']:.0f} ms (sample in → bus write), "
             f"{r['deadline_misses']} deadline misses in {r['cycles']} cycles"]
    counts = [(r["input_overflows"], "input overflows"), (r["input_underflows"], "input underflows (gaps)"),
              (r["input_lost"], "times the input was lost"), (r["frames_dropped"], "frames dropped (late)"),
              (r["bus_errors"], "bus errors"), (r.get("speaker_underflows", 0), "speaker underflows")]
    said = [f"{n} {what}" for n, what in counts if n]
    if said:
        lines.append("; ".join(said))
    return lines


def _view(console: Any, engine: Any) -> Any:
    """A rich Live view on stderr, refreshed 4× a second from its own thread."""
    from rich.live import Live
    from rich.table import Table

    class View:
        def __rich__(self) -> Table:
            st = engine.stats
            loop = engine._loop.stats if engine._loop is not None else None  # noqa: SLF001
            t = Table.grid(padding=(0, 2))
            t.add_column()
            t.add_column()
            level = max(-80.0, st.level_dbfs)
            bar = "█" * int((level + 80) / 4)
            t.add_row("input", f"{engine.source.name}  {level:5.0f} dBFS {bar}")
            t.add_row("voice", "yes" if st.voice else "-")
            t.add_row("latency", f"p50 {st.latency_ms(50):.0f} ms  p99 {st.latency_ms(99):.0f} ms")
            t.add_row("deadline misses", str(loop.deadline_misses if loop is not None else 0))
            t.add_row("goals °", "  ".join(f"{n} {v:+.1f}" for n, v in st.goals.items()))
            return t

    return Live(View(), console=console, refresh_per_second=4, transient=True)


def bench_live(
    seconds: Annotated[float, seconds_option("Seconds per run (the issue's figure: 600).")] = 30.0,
    speaker: Annotated[Optional[str], typer.Option("--speaker", help="Output device for the run with a speaker "
                                                   "(default: the default output).")] = None,
    no_speaker_run: Annotated[bool, typer.Option("--no-speaker-run", help="Only the run without a speaker.")] = False,
    head: Annotated[str, head_option(" A Dynamixel head, emulated.")] = "dynamixel_xl330",
    audio: Annotated[Optional[Path], typer.Option("--audio", help="The recording to feed (default: CMU ARCTIC "
                                                  "a0007, repeated).")] = None,
    model: ModelOpt = None,
) -> None:
    """Live path on the emulated servos linked to the MuJoCo face: latency, jaw offset, CPU, misses, memory."""
    from animaface.sim.live_bench import run_bench

    if not 3 <= seconds <= 7200:
        raise AnimafaceError("--seconds must be 3..7200")
    typer.echo(json.dumps(run_bench(seconds, speaker, head, audio, model, both=not no_speaker_run), indent=2))
