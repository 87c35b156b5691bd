"""The `animaface` command: one Typer app, one subcommand per job.

User mistakes (AnimafaceError) print one line and exit 2; nothing here prints a traceback for
them. Heavy modules (MuJoCo, rendering) are imported inside the commands that need them.
"""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Optional

import typer
from rich.console import Console
from rich.table import Table

from animaface.controller.errors import AnimafaceError
from animaface.controller.model.cli import ClosureBias, ClosureGain, closure_option

if TYPE_CHECKING:
    from animaface.controller.model.closure import ClosureDecision
    from animaface.controller.track import Track

app = typer.Typer(
    name="animaface",
    help="Make a robot face speak: blendshape tracks → servo angles → Dynamixel, Feetech or a MuJoCo face.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
head_app = typer.Typer(help="Inspect and validate head profiles.", no_args_is_help=True)
track_app = typer.Typer(help="Convert and inspect blendshape tracks.", no_args_is_help=True)
bench_app = typer.Typer(help="Benchmarks that print JSON (record them in docs/benchmarks.md).", no_args_is_help=True)
app.add_typer(head_app, name="head")
app.add_typer(track_app, name="track")
app.add_typer(bench_app, name="bench")


console = Console(stderr=True, soft_wrap=True)

HeadOpt = Annotated[str, typer.Option("--head", help="Head profile: a shipped name (sim, dynamixel_xl330, feetech_sts3215) or a YAML path.")]


@app.callback()
def _root(verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Log debug detail.")] = False) -> None:
    logging.basicConfig(level=logging.DEBUG if verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")


@app.command()
def retarget(
    track: Annotated[Path, typer.Argument(help="Blendshape track (.csv with a time column, Live Link Face .csv, or .json).")],
    out: Annotated[Path, typer.Option("--out", help="Servo angles CSV to write: time, then one column per servo (degrees).")],
    head: HeadOpt = "sim",
    no_compensation: Annotated[bool, typer.Option("--no-compensation", help="Send each target at its own time instead of L_i early.")] = False,
) -> None:
    """Turn a blendshape track into the servo commands a head would be sent, cycle by cycle."""
    from animaface.controller.profile import load_profile
    from animaface.controller.playback import iter_plan, write_plan_csv
    from animaface.controller.trackio import iter_track

    profile = load_profile(head)
    plan = iter_plan(iter_track(track), profile, compensate=not no_compensation)  # constant memory, any length
    cycles, first, names = write_plan_csv(plan, out, inputs=[track, Path(head)])
    console.print(f"wrote {out}: {cycles} cycles at {profile.control_rate_hz:g} Hz for "
                  f"{len(names)} servos ({', '.join(names)}), starting at {first:+.3f} s")


@app.command()
def sim(
    out: Annotated[Path, typer.Option("--out", help="MP4 to write.")],
    track: Annotated[Optional[Path], typer.Option("--track", help="Blendshape track to play (default: the speech model on --audio).")] = None,
    audio: Annotated[Optional[Path], typer.Option("--audio", help="Sound to mux into the video (wav, flac, mp3...); without --track the model animates it.")] = None,
    head: HeadOpt = "sim",
    model: Annotated[Optional[Path], typer.Option("--model", help="Speech model (.onnx) used when no --track is given (default: the shipped one).")] = None,
    no_compensation: Annotated[bool, typer.Option("--no-compensation", help="Do not lead each servo by its latency.")] = False,
    width: Annotated[int, typer.Option(help="Video width in pixels.")] = 640,
    height: Annotated[int, typer.Option(help="Video height in pixels.")] = 480,
    fps: Annotated[int, typer.Option(help="Video frame rate.")] = 30,
    closure_gain: ClosureGain = None,
    closure_bias: ClosureBias = None,
) -> None:
    """Play a track (or speech through the model) via retargeting into the simulated face, rendered with its audio."""
    from animaface.controller.profile import load_profile
    from animaface.controller.files import check_output
    from animaface.controller.trackio import read_track
    from animaface.sim.session import print_summary, run_sim

    if track is None and audio is None:
        raise AnimafaceError("give --audio SPEECH.wav (the speech model animates it) or --track TRACK.csv, or both")
    if not (16 <= width <= 7680 and 16 <= height <= 4320) or not 1 <= fps <= 240:
        raise AnimafaceError("--width/--height must be 16..7680 × 16..4320 pixels and --fps 1..240")
    if audio is not None and not audio.is_file():
        raise AnimafaceError(f"{audio}: audio file not found")
    check_output(out, inputs=[track, audio, model])  # before the work, not after it
    profile = load_profile(head)
    closure = closure_option(closure_gain, closure_bias)
    played = read_track(track) if track is not None else _speech_track(audio, model, closure)  # type: ignore[arg-type]
    summary = run_sim(played, profile, out, audio=audio, compensate=not no_compensation,
                      width=width, height=height, fps=fps)
    print_summary(summary, Console())


def _speech_track(audio: Path, model: Path | None, closure: ClosureDecision | None = None) -> Track:
    """The speech model's (offline, smoothed) track for an audio file (`closure`: a run-time
    closure decision on top of the model's, or None)."""
    from animaface.controller.audio import load_audio
    from animaface.controller.model.runtime import SpeechModel, infer

    m = SpeechModel(model, closure=closure)
    track = infer(load_audio(audio), m)
    console.print(f"animated {audio} with {m.path.name}: {track.n_frames} frames")
    return track


@app.command()
def demo(
    out: Annotated[Path, typer.Option("--out", help="MP4 to write; the speech and its track go beside it.")] = Path("out/demo.mp4"),
    width: Annotated[int, typer.Option(help="Video width in pixels.")] = 640,
    height: Annotated[int, typer.Option(help="Video height in pixels.")] = 480,
) -> None:
    """The main job: the simulated face speaks a real recording, animated by the shipped model, as an MP4."""
    import shutil

    from animaface.controller.profile import load_profile
    from animaface.controller.files import output_file
    from animaface.controller.model.runtime import default_model_path
    from animaface.controller.samples import ARCTIC_A0007_TEXT, arctic_a0007
    from animaface.controller.trackio import write_track
    from animaface.sim.session import print_summary, run_sim

    if out.suffix.lower() != ".mp4":
        raise AnimafaceError(f"--out {out}: the demo writes an MP4 (its sound and track go beside it); "
                             "give a name ending in .mp4")
    wav, csv_path = out.with_suffix(".wav"), out.with_suffix(".csv")
    if default_model_path().is_file():
        with output_file(wav) as tmp:
            shutil.copyfile(arctic_a0007(), tmp)
        played = _speech_track(wav, None)
        console.print(f"speech: {wav} (CMU ARCTIC a0007, a real recording: \"{ARCTIC_A0007_TEXT}\"); "
                      f"the model's track: {csv_path}")
    else:
        import soundfile as sf

        from animaface.controller.sample import demo_sample

        audio, rate, played = demo_sample()
        with output_file(wav) as tmp:
            sf.write(tmp, audio, rate)
        console.print(f"no speech model installed: playing the synthesised babble {wav} and its exact track {csv_path}")
    write_track(played, csv_path)
    summary = run_sim(played, load_profile("sim"), out, audio=wav, width=width, height=height)
    print_summary(summary, Console())


@head_app.command("check")
def head_check(profile: Annotated[str, typer.Argument(help="Shipped name or YAML path.")]) -> None:
    """Validate a head profile and show its servos."""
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


@head_app.command("list")
def head_list() -> None:
    """List the head profiles that ship with animaface."""
    from animaface.controller.profile import shipped_profiles

    for name, path in sorted(shipped_profiles().items()):
        typer.echo(f"{name}\t{path}")


@track_app.command("convert")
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
    console.print(f"wrote {dst} ({to}, {frames} frames)")


@bench_app.command("sim")
def bench_sim(seconds: Annotated[float, typer.Option(help="Time per measurement, seconds.")] = 2.0) -> None:
    """Physics steps/s, render fps at 320×240 and 640×480, retargeting cost per frame."""
    from animaface.sim.bench import run_bench

    typer.echo(json.dumps(run_bench(seconds), indent=2))


@bench_app.command("memory")
def bench_memory(
    hours: Annotated[float, typer.Option("--hours", help="Hours of speech for infer.")] = 2.0,
    track_mb: Annotated[float, typer.Option("--track-mb", help="Size of the track for retarget and convert, MB.")] = 100.0,
) -> None:
    """Peak memory of infer, retarget and track convert on long inputs (each its own process)."""
    from animaface.controller.bench import memory

    if not (0 < hours <= 24 and 0 < track_mb <= 10_000):
        raise AnimafaceError("--hours must be in (0, 24] and --track-mb in (0, 10000]")
    typer.echo(json.dumps(memory(hours, track_mb), indent=2))


@bench_app.command("calibration")
def bench_calibration() -> None:
    """Latency calibration through the real SDKs on the virtual bench: measured vs true dead time,
    time constant and top speed (the real-time chain, so a busy machine shows in it)."""
    from animaface.sim.workbench import latency_accuracy

    typer.echo(json.dumps(latency_accuracy(), indent=2))


@bench_app.command("bus")
def bench_bus(
    protocol: Annotated[str, typer.Option("--protocol", help="dynamixel or feetech.")] = "dynamixel",
    servos: Annotated[str, typer.Option("--servos", help="Servo counts to run, comma-separated.")] = "8,16",
    baud: Annotated[int, typer.Option("--baud", help="Bus baud rate.")] = 1_000_000,
    rate: Annotated[float, typer.Option("--rate", help="Control rate, Hz.")] = 100.0,
    seconds: Annotated[float, typer.Option("--seconds", help="Duration of each run.")] = 60.0,
    port: Annotated[Optional[str], typer.Option("--port", help="Drive servos already on this port (IDs 1..N: a "
                                                "board such as the PWM bridge) instead of starting an emulator.")] = None,
    model: Annotated[Optional[str], typer.Option("--model", help="Servo model on the bus (default: XL330-M288 / "
                                                 "STS3215; PWM-BRIDGE for the bridge).")] = None,
    latency_timer_ms: Annotated[float, typer.Option("--latency-timer-ms", help="The adapter's USB latency timer "
                                                    "(a pty has none: 1).")] = 1.0,
) -> None:
    """The control loop against the emulator (or a board on --port): achieved rate, cycle p50/p99/max,
    misses, wire bound."""
    from animaface.controller.bus.bench import MODELS
    from animaface.controller.bus.bench import bench_bus as run

    if protocol not in MODELS:
        raise AnimafaceError(f"--protocol {protocol!r}: use dynamixel or feetech")
    try:
        counts = [int(x) for x in servos.split(",")]
    except ValueError:
        raise AnimafaceError(f"--servos {servos!r}: give servo counts such as 8,16") from None
    if not counts or min(counts) < 1 or max(counts) > 253:
        raise AnimafaceError(f"--servos {servos!r}: each count must be 1..253")
    if not (0 < rate <= 1000 and 0 < seconds <= 86_400 and 0 < latency_timer_ms <= 500):
        raise AnimafaceError("--rate must be in (0, 1000] Hz, --seconds in (0, 86400], --latency-timer-ms in (0, 500]")
    results = []
    for n in counts:
        where = port or "the emulator"
        console.print(f"bench bus: {protocol}, {n} servos on {where}, {baud} baud, {rate:g} Hz for {seconds:g} s")
        results.append(run(protocol, n, baud, rate, seconds, port=port, model=model,
                           latency_timer_ms=latency_timer_ms))
    typer.echo(json.dumps(results, indent=2))


def _register_subcommands() -> None:
    """Commands that live with their subsystems: only their Typer objects are imported here."""
    from animaface.calibration.cli import calibrate_app
    from animaface.controller.bus.cli import bus_app, emulate
    from animaface.controller.data.cli import bench_data, data_app, say
    from animaface.controller.model.cli import register as register_model

    app.add_typer(bus_app, name="bus")
    app.command("emulate")(emulate)
    app.add_typer(data_app, name="data")
    app.command("say")(say)
    bench_app.command("data")(bench_data)
    register_model(app, bench_app)  # train, export, evaluate, infer, bench infer
    app.add_typer(calibrate_app, name="calibrate")


_register_subcommands()


def main() -> None:
    """Console-script entry point: run the app, turning user mistakes into one-line errors and
    SIGINT/SIGTERM into an orderly stop (every `finally` runs: servos safe, files cleaned up)."""
    from animaface.controller.stopping import Stopped, stop_on_signals

    try:
        with stop_on_signals():
            app()
    except AnimafaceError as err:
        console.print(f"[bold red]error:[/] {err}", highlight=False, markup=True)
        sys.exit(2)
    except Stopped as stop:
        console.print(f"stopped ({stop.name})")
        sys.exit(stop.exit_code)
    except KeyboardInterrupt:  # before the handlers were in place
        console.print("stopped (SIGINT)")
        sys.exit(130)
