"""The sim's commands (`sim`, `demo`, `emulate`, `calibrate bench`, `bench sim`, `bench calibration`;
`play`/`bake` and `live` from play_cli.py and live_cli.py) and `main`, the `animaface` entry point.

sim/ is the top of the import graph: the simulated face, the emulator and the virtual workbench
use the controller and calibration, and nothing below imports the sim. So the whole `animaface`
app is put together here: the controller's commands (with its bus, data and model subsystems),
calibration's, then the sim's, each module through its `register` — or, for a command line that runs
one of SOLO_COMMANDS, only that command's module, which starts faster.
"""


import atexit
import importlib
import json
import os
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, NoReturn, Optional

import typer

from animaface.controller.cli import err_console
from animaface.controller.errors import AnimafaceError
from animaface.controller.model.cli import ClosureBias, ClosureGain, closure_option
from animaface.controller.options import (
    AudioOpt,
    BaudOpt,
    HeadOpt,
    HeightOpt,
    IdsOpt,
    ModelOpt,
    Protocol,
    ServoModelOpt,
    TrackOpt,
    WidthOpt,
    check_video_size,
    head_option,
)

if TYPE_CHECKING:
    import numpy as np

    from animaface.controller.model.closure import ClosureDecision
    from animaface.controller.stopping import Stopped
    from animaface.controller.track import Track

DEFAULT_SERVO_MODEL = {Protocol.dynamixel: "XL330-M288", Protocol.feetech: "STS3215"}


def register(app: typer.Typer, bench_app: typer.Typer, calibrate_app: typer.Typer) -> None:
    """The sim's commands; the workbench joins calibration's group (`calibrate bench`)."""
    from animaface.sim.live_cli import register as register_live
    from animaface.sim.play_cli import register as register_play

    register_play(app, bench_app)
    register_live(app, bench_app)
    app.command("sim")(sim)
    app.command("demo")(demo)
    app.command("emulate")(emulate)
    calibrate_app.command("bench")(workbench)
    bench_app.command("sim")(bench_sim)
    bench_app.command("calibration")(bench_calibration)


SOLO_COMMANDS: dict[str, str] = {
    "infer": "animaface.controller.model.cli", "train": "animaface.controller.model.cli",
    "export": "animaface.controller.model.cli", "evaluate": "animaface.controller.model.cli",
    "play": "animaface.sim.play_cli", "bake": "animaface.sim.play_cli",
    "live": "animaface.sim.live_cli",
}
"""Top-level commands (not groups) and the module whose `register(app, bench_app)` adds them: a command
line that runs one of these gets an app of that module's commands alone, the same command as in the
whole app (tests/test_cli.py checks both), because typer makes a click command of every registered
command at each start (0.02 s for all of them) and their modules must be imported first."""


def build_app(command: str | None = None) -> typer.Typer:
    """The whole `animaface` app; or, for a `command` of SOLO_COMMANDS, the app that runs just it."""
    from animaface.controller.cli import new_app

    if command in SOLO_COMMANDS:
        app, bench_app = new_app(with_commands=False)
        importlib.import_module(SOLO_COMMANDS[command]).register(app, bench_app)
        return app
    from animaface.calibration.cli import register as register_calibration

    app, bench_app = new_app()
    register(app, bench_app, register_calibration(app, bench_app))
    return app


def command_named(args: list[str]) -> str | None:
    """The command a command line runs: its first word after the app's own flags (-v)."""
    words = [a for a in args if a not in ("-v", "--verbose")]
    return words[0] if words else None


def main() -> None:
    """Console-script entry point, the end of the process: run the app, turning user mistakes into
    one-line errors and SIGINT/SIGTERM into an orderly stop (every `finally` runs: servos safe, files
    cleaned up), then exit (`_exit`)."""
    try:
        _run(command_named(sys.argv[1:]))
    except SystemExit as end:
        _exit(end)


def _run(command: str | None) -> None:
    from animaface.controller.stopping import stop_behind, stop_on_signals

    try:
        with stop_on_signals():
            build_app(command)()
    except KeyboardInterrupt:  # before the handlers were in place
        err_console().print("stopped (SIGINT)")
        sys.exit(130)
    except BaseException as err:  # a stop (even one a failing clean-up hid), a user mistake, or not ours
        stop = stop_behind(err)
        if stop is not None:
            _stopped(stop, err)
        if not isinstance(err, AnimafaceError):
            raise
        err_console().print(f"[bold red]error:[/] {err}", highlight=False, markup=True)
        sys.exit(2)


def _exit(end: SystemExit) -> NoReturn:
    """End the process with `end`'s status, without the interpreter's teardown where nothing waits
    for it: unloading onnxruntime, numpy and the rest takes 0.05–0.1 s after every command. What a
    normal exit does for the program is done first: atexit handlers (logging, PortAudio, temporary
    folders), then Python's and C's output buffers flushed. The normal exit is kept wherever this
    could miss something: another thread still running, a status that is not a number, a tracer or
    profiler that writes at the end, `python -i`, a stream that cannot be flushed."""
    quick = ((end.code is None or isinstance(end.code, int)) and not sys.flags.inspect
             and sys.gettrace() is None and sys.getprofile() is None
             and all(t.daemon for t in threading.enumerate() if t is not threading.main_thread()))
    if not quick:
        raise end
    _flush_c()  # C's buffers, then Python's: the order an ordinary exit leaves them in (tests/test_cli.py)
    if not _flushed():  # a closed pipe, say: Python's own exit reports it, as before
        raise end
    atexit._run_exitfuncs()  # the atexit handlers, as the ordinary exit runs them (CPython's function for it)
    _flush_c()
    _flushed()
    os._exit(end.code or 0)


def _flush_c() -> None:
    """Flush C's stdio buffers (a library's printf), as exit() would."""
    try:
        import ctypes

        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError, TypeError):  # no C library to ask (not a POSIX system)
        pass


def _flushed() -> bool:
    """Flush Python's stdout and stderr; False when one cannot be."""
    try:
        for stream in (sys.stdout, sys.stderr):
            if stream is not None:
                stream.flush()
    except (OSError, ValueError):
        return False
    return True


def _stopped(stop: "Stopped", during: BaseException) -> NoReturn:
    """End as the stop says (128 + its signal), naming a clean-up that failed while stopping."""
    line = f"stopped ({stop.name})"
    if during is not stop:
        line += f"; while stopping: {during}" if isinstance(during, AnimafaceError) else (
            f"; while stopping: {type(during).__name__}: {during}")
    err_console().print(line, highlight=False, markup=False)
    sys.exit(stop.exit_code)


# --- sim, demo -----------------------------------------------------------------------------------

def sim(
    out: Annotated[Path, typer.Option("--out", help="MP4 to write.")],
    track: TrackOpt = None,
    audio: AudioOpt = None,
    head: HeadOpt = "sim",
    model: ModelOpt = None,
    no_compensation: Annotated[bool, typer.Option("--no-compensation", help="Do not lead each servo by its latency.")] = False,
    width: WidthOpt = 640,
    height: HeightOpt = 480,
    fps: Annotated[int, typer.Option("--fps", help="Video frame rate.")] = 30,
    closure_gain: ClosureGain = None,
    closure_bias: ClosureBias = None,
) -> None:
    """Play a track — or speech, which the model animates — into the simulated face through retargeting,
    rendered with the sound (without --track, --audio is animated; with both, the track plays to it)."""
    from animaface.controller.audio import SAMPLE_RATE, load_audio
    from animaface.controller.files import check_output
    from animaface.controller.profile import load_profile
    from animaface.controller.trackio import read_track
    from animaface.sim.session import print_summary, run_sim

    if track is None and audio is None:
        raise AnimafaceError("give --audio SPEECH.wav (the speech model animates it) or --track TRACK.csv, or both")
    check_video_size(width, height, fps)
    check_output(out, inputs=[track, audio, model])  # before the work, not after it
    profile = load_profile(head)
    sound = load_audio(audio) if audio is not None else None  # read once: the model and the video hear the same
    if track is not None:
        played = read_track(track)
    else:
        assert sound is not None and audio is not None
        played = speech_track(sound, audio.name, model, closure_option(closure_gain, closure_bias))
    summary = run_sim(played, profile, out, audio=sound, audio_rate=SAMPLE_RATE, compensate=not no_compensation,
                      width=width, height=height, fps=fps)
    print_summary(summary, err_console())


def speech_track(samples: "np.ndarray", name: str, model: Path | None,
                 closure: "ClosureDecision | None" = None) -> "Track":
    """The speech model's (offline, smoothed) track of 16 kHz samples (`closure`: a run-time closure
    decision on top of the model's, or None)."""
    from animaface.controller.model.runtime import SpeechModel, infer

    m = SpeechModel(model, closure=closure)
    track = infer(samples, m)
    err_console().print(f"animated {name} with {m.path.name}: {track.n_frames} frames")
    return track


def demo(
    out: Annotated[Path, typer.Option("--out", help="MP4 to write; the speech and its track go beside it.")] = Path("out/demo.mp4"),
    width: WidthOpt = 640,
    height: HeightOpt = 480,
) -> None:
    """The main job: the simulated face speaks a real recording, animated by the shipped model, as an MP4."""
    import soundfile as sf

    from animaface.controller.audio import SAMPLE_RATE, load_audio
    from animaface.controller.files import output_file
    from animaface.controller.model.runtime import default_model_path
    from animaface.controller.profile import load_profile
    from animaface.controller.samples import ARCTIC_A0007_TEXT, arctic_a0007
    from animaface.controller.trackio import write_track
    from animaface.sim.session import print_summary, run_sim

    check_video_size(width, height)
    if out.suffix.lower() != ".mp4":
        raise AnimafaceError(f"--out {out}: the demo writes an MP4 (its sound and track go beside it); "
                             "give a name ending in .mp4")
    wav, csv_path = out.with_suffix(".wav"), out.with_suffix(".csv")
    console = err_console()
    if default_model_path().is_file():
        sound, rate = load_audio(arctic_a0007()), SAMPLE_RATE
        played = speech_track(sound, "CMU ARCTIC a0007", None)
        console.print(f"speech: {wav} (CMU ARCTIC a0007, a real recording: \"{ARCTIC_A0007_TEXT}\"); "
                      f"the model's track: {csv_path}")
    else:
        from animaface.controller.sample import demo_sample

        sound, rate, played = demo_sample()
        console.print(f"no speech model installed: playing the synthesised babble {wav} and its exact track {csv_path}")
    with output_file(wav) as tmp:
        sf.write(tmp, sound, rate)
    write_track(played, csv_path)
    summary = run_sim(played, load_profile("sim"), out, audio=sound, audio_rate=rate, width=width, height=height)
    print_summary(summary, console)


# --- the emulator and the workbench -----------------------------------------------------------------

def emulate(
    protocol: Annotated[Protocol, typer.Argument(help="dynamixel (Protocol 2.0) or feetech (STS/SCS).")],
    ids: IdsOpt = "1-8",
    servo_model: ServoModelOpt = None,
    baud: BaudOpt = 1_000_000,
    link: Annotated[Optional[Path], typer.Option("--link", help="Also make this symlink to the pty (a stable path).")] = None,
    silent: Annotated[Optional[list[int]], typer.Option("--silent", help="Servo ID that never answers (repeatable).")] = None,
    alarm: Annotated[Optional[list[str]], typer.Option("--alarm", help="ID:ALARM raised at start, e.g. 3:overload (repeatable).")] = None,
    head: Annotated[Optional[str], head_option(" Its servos (IDs, models) are emulated, linked to the MuJoCo "
                                               "face.")] = None,
) -> None:
    """Emulated servos on a pseudo-terminal: prints the device path, serves until Ctrl-C or SIGTERM."""
    from animaface.controller.bus.cli import parse_id_option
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
            m = lookup_model(servo_model or DEFAULT_SERVO_MODEL[protocol])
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
        err_console().print(f"{len(emu.ids)} emulated {m.name} ({protocol.value}) at {baud} baud, IDs "
                            f"{ids}{linked}; open {emu.port}. Ctrl-C stops.")
        typer.echo(emu.port)  # last, so nothing here competes with the serving thread once it is read
        while True:
            time.sleep(0.2)
    finally:
        emu.stop()


def workbench(
    head: HeadOpt = "dynamixel_xl330",
    link: Annotated[Optional[Path], typer.Option("--link", help="Also make this symlink to the pty (a stable path).")] = None,
    ready: Annotated[bool, typer.Option("--ready", help="Servos already set up (IDs, baud), all plugged in.")] = False,
    seed: Annotated[int, typer.Option("--seed", help="Where the linkages put the shafts (random, repeatable).")] = 7,
    sweep_seconds: Annotated[float, typer.Option("--sweep-seconds", help="Seconds one hand sweep takes.")] = 4.0,
) -> None:
    """A virtual workbench: the head's servos out of the box on an emulator, with hands and the MuJoCo face.

    Keys in its terminal: Enter = unplug this servo, plug the next from the box; a = plug all;
    h = hands move every limp joint through its range and back to rest; q = quit.
    """
    from rich.console import Console

    from animaface.calibration.keys import KeyReader
    from animaface.controller.profile import load_profile
    from animaface.sim.workbench import VirtualHead

    if not 0.2 <= sweep_seconds <= 60:
        raise AnimafaceError("--sweep-seconds must be 0.2..60")
    console = Console(stderr=True, soft_wrap=True, highlight=False)
    profile = load_profile(head)
    vh = VirtualHead(profile, factory=not ready, seed=seed, link_path=str(link) if link else None)
    order = list(profile.servo_names)
    # until q, or Ctrl-C / SIGTERM (controller.stopping.Stopped): the bench is stopped either way
    try:
        vh.start()
        if ready:
            vh.plug_all()
        else:
            vh.plug(order[0])
        console.print(f"bench: {profile.name}, {len(order)} servos ({'set up' if ready else 'out of the box'}); "
                      f"open {vh.port}")
        typer.echo(vh.port)
        console.print("keys: Enter next servo · a plug all · h hands sweep · q quit")
        console.print(f"plugged: {', '.join(vh.plugged)}")
        interactive = sys.stdin.isatty()
        with KeyReader() as keys:
            while True:
                k = keys.read(0.2)
                if k is None:
                    continue
                if k == "eof" and not interactive:
                    while True:  # input closed (a script started us): serve until signalled
                        time.sleep(0.2)
                if k in ("q", "esc", "eof"):
                    break
                try:
                    if k == "enter":
                        current = vh.plugged[-1] if vh.plugged else None
                        nxt = order[(order.index(current) + 1) % len(order)] if current else order[0]
                        vh.plug_only(nxt)
                    elif k == "a":
                        vh.plug_all()
                    elif k == "h":
                        console.print(f"hands: sweeping {', '.join(vh.plugged)} ({sweep_seconds:g} s)")
                        vh.sweep_in_background(duration_s=sweep_seconds)
                        continue
                    else:
                        continue
                except ValueError as err:
                    console.print(f"[red]{err}[/]")
                    continue
                console.print(f"plugged: {', '.join(vh.plugged)}")
    finally:
        vh.stop()


# --- benchmarks ----------------------------------------------------------------------------------

def bench_sim(seconds: Annotated[float, typer.Option("--seconds", help="Time per measurement, seconds.")] = 2.0) -> None:
    """Physics steps/s, render fps at 320×240 and 640×480, retargeting cost per frame."""
    from animaface.sim.bench import run_bench

    if not 0 < seconds <= 600:
        raise AnimafaceError("--seconds must be in (0, 600]")
    typer.echo(json.dumps(run_bench(seconds), indent=2))


def bench_calibration() -> None:
    """Latency calibration through the real SDKs on the virtual bench: measured vs true dead time,
    time constant and top speed (the real-time chain, so a busy machine shows in it)."""
    from animaface.sim.workbench import latency_accuracy

    typer.echo(json.dumps(latency_accuracy(), indent=2))
