"""`animaface play` and `animaface bake`: tracks, speech files, TTS lines and show scripts on a
head (any bus), or rendered on the sim face; `animaface bench play`.

They live beside the sim's commands because `--render` plays a show into the MuJoCo face; the
work itself is the controller's (controller/show.py, bake.py, player.py, sound.py).
"""


import json
import sys
from contextlib import nullcontext
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Optional

import typer

from animaface.controller.cli import err_console, stderr_is_terminal, tell
from animaface.controller.errors import AnimafaceError
from animaface.controller.options import (
    AudioOpt,
    BridgeBoard,
    HeightOpt,
    ModelOpt,
    PortOpt,
    WidthOpt,
    check_video_size,
    head_option,
)

if TYPE_CHECKING:
    from animaface.controller.bake import Plan
    from animaface.controller.player import PlayResult
    from animaface.controller.profile import HeadProfile
    from animaface.controller.show import Show

TRACK_SUFFIXES = (".csv", ".json")

HeadPlayOpt = Annotated[Optional[str], head_option(" Default: the script's head:, the plan's head, else sim.")]
VoiceOpt = Annotated[Optional[str], typer.Option("--voice", help="TTS voice ENGINE:NAME for --say, e.g. mbrola:us1 "
                                                 "(see `animaface data voices`).")]


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    app.command("play")(play)
    app.command("bake")(bake)
    bench_app.command("play")(bench_play)


def _show_from_args(what: Path | None, audio: Path | None, say: str | None, voice: str | None,
                    head: str | None, model: Path | None) -> "Show":
    """The show to play: a script as written, or one cue made from the command line."""
    from animaface.controller.show import Cue, Defaults, ShowError, load_show, single_cue_show

    if say is not None:
        if what is not None or audio is not None:
            raise AnimafaceError("--say speaks a line by itself; give either --say TEXT or a file to play, not both")
        return single_cue_show(Cue(say=say, voice=voice), head)
    if what is None:
        raise AnimafaceError("give something to play: a show script (.yaml), a plan (.plan), a track (.csv/.json, "
                             "with --audio for its sound), a speech file (.wav, …), or --say TEXT")
    if voice is not None:
        raise AnimafaceError("--voice goes with --say")
    suffix = what.suffix.lower()
    if suffix in (".yaml", ".yml"):
        if audio is not None:
            raise AnimafaceError(f"{what}: a show script names its own sounds; --audio goes with a track")
        show = load_show(what)
        if model is not None:
            show = type(show)(show.path, show.script.model_copy(
                update={"defaults": show.script.defaults.model_copy(update={"model": str(model.resolve())})}))
        return show
    if not what.is_file():
        raise AnimafaceError(f"{what}: file not found")
    defaults = Defaults(model=str(model.resolve()) if model else None)
    try:
        if suffix in TRACK_SUFFIXES:
            return single_cue_show(Cue(track=str(what.resolve()), audio=str(audio.resolve()) if audio else None),
                                   head, defaults)
        if audio is not None:
            raise AnimafaceError(f"--audio goes with a track; {what} is itself the sound (the model animates it)")
        return single_cue_show(Cue(audio=str(what.resolve())), head, defaults)
    except ValueError as err:  # pydantic, for a cue the flags made
        raise ShowError(str(err)) from None


def _head(head: str | None, show: "Show | None", plan: "Plan | None") -> "HeadProfile":
    from animaface.controller.profile import load_profile

    if head is not None:
        return load_profile(head)
    script_head = show.head() if show is not None else None
    if script_head is not None:
        return load_profile(script_head)
    if plan is not None:
        return plan.head
    return load_profile("sim")


def _bake(show: "Show", profile: "HeadProfile", use_cache: bool) -> tuple["Plan", bool]:
    """Bake with a progress bar, or take the cached plan (`use_cache`); also whether it was cached."""
    from rich.progress import BarColumn, Progress, TextColumn

    from animaface.controller.bake import baked

    with Progress(TextColumn("baking {task.fields[cue]}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                  console=err_console(), transient=True) as bar:
        task = bar.add_task("bake", total=len(show.script.cues), cue="")

        def progress(i: int, n: int, label: str) -> None:
            bar.update(task, completed=i, cue=label)

        return baked(show, profile, progress, use_cache=use_cache)


def play(
    what: Annotated[Optional[Path], typer.Argument(help="A show script (.yaml), a baked plan (.plan), a track (.csv, "
                                                   "Live Link .csv, .json) or speech (.wav, .flac, …).")] = None,
    audio: AudioOpt = None,
    say: Annotated[Optional[str], typer.Option("--say", help="Speak this line with a TTS voice and move the mouth to it.")] = None,
    voice: VoiceOpt = None,
    head: HeadPlayOpt = None,
    port: PortOpt = None,
    model: ModelOpt = None,
    render: Annotated[Optional[Path], typer.Option("--render", help="Play into the simulated face instead and write "
                                                   "this MP4, with the sound.")] = None,
    width: WidthOpt = 640,
    height: HeightOpt = 480,
    no_audio: Annotated[bool, typer.Option("--no-audio", help="Servos alone, paced by the system clock.")] = False,
    audio_device: Annotated[Optional[str], typer.Option("--audio-device", help="Sound output, by number or name "
                                                        "(`animaface audio devices`).")] = None,
    loop: Annotated[bool, typer.Option("--loop", help="Play again and again until stopped (a museum loop).")] = False,
    no_cache: Annotated[bool, typer.Option("--no-cache", help="Bake again even if the show is unchanged.")] = False,
    report: Annotated[Optional[Path], typer.Option("--report", help="Also write the end report here, as JSON.")] = None,
    no_timed_frames: Annotated[bool, typer.Option("--no-timed-frames", help="On a PWM-bridge head: plain goals each "
                                                  "cycle instead of timed frames on the board's clock.")] = False,
) -> None:
    """Play a show, a take, speech or a TTS line on a head — or render it on the sim face (--render).

    The sound card's clock paces every servo command, each servo sent its command its latency ahead.
    Ctrl-C or SIGTERM: sound off, head to neutral, torque off.
    """
    from animaface.controller.bake import PLAN_SUFFIX, for_head, load_plan

    plan = None
    if what is not None and what.suffix.lower() == PLAN_SUFFIX:
        if audio is not None or say is not None or model is not None:
            raise AnimafaceError(f"{what}: a baked plan holds its sound and motion; --audio, --say and --model do not apply")
        plan = load_plan(what)
        profile = _head(head, None, plan)
        plan = for_head(plan, profile, str(what))
    else:
        show = _show_from_args(what, audio, say, voice, head, model)
        profile = _head(head, show, None)
    if render is not None:
        if port is not None:
            raise AnimafaceError("--render plays into the simulated face; --port is for a real bus: give one of them")
        from animaface.controller.files import check_output

        check_video_size(width, height)
        check_output(render, inputs=[what, audio])
    elif profile.bus.kind == "sim":
        raise AnimafaceError(f"head {profile.name!r} is the simulated face, which has no servo bus: render the show with "
                             "--render show.mp4, or play it on an emulator (`animaface emulate dynamixel --head "
                             "dynamixel_xl330`, then --head dynamixel_xl330 --port PTY)")
    if plan is None:
        plan, cached = _bake(show, profile, not no_cache)
        console = err_console()
        console.print(f"{'cached plan' if cached else 'baked'}: {len(plan.cues)} cue(s), {plan.end_s:.1f} s, "
                      f"{len(plan.names)} servos at {plan.head.control_rate_hz:g} Hz")
        for line in plan.safety_lines():
            console.print(line)
    if render is not None:
        from animaface.sim.session import print_summary, render_plan

        print_summary(render_plan(plan, render, width, height), err_console())
        return
    _play_on_bus(plan, profile, port, not no_audio, audio_device, 0 if loop else 1, report, not no_timed_frames)


def _play_on_bus(plan: "Plan", profile: "HeadProfile", port: str | None, audio: bool, audio_device: str | None,
                 loops: int, report: Path | None, timed_frames: bool = True) -> None:
    from animaface.controller.bus import open_bus
    from animaface.controller.player import PlayResult, play_plan
    from animaface.controller.stopping import driving

    if audio and plan.sound.size:
        from animaface.controller.sound import find_device

        find_device(audio_device if audio_device is not None else plan.audio_device, "output")  # before the bus moves
    result = PlayResult()
    bus = open_bus(profile, port)
    view = None
    if stderr_is_terminal():  # the live view (rich: 0.05 s to import, before the first sound) only if watched
        from animaface.sim.play_view import PlayView

        view = PlayView(plan, err_console())
    stopped = None
    try:
        with driving(bus, connect=False), (view if view is not None else nullcontext()):
            play_plan(plan, bus, audio=audio, audio_device=audio_device, loops=loops,
                      on_cycle=view.update if view is not None else None, result=result, timed_frames=timed_frames)
    except BaseException as err:  # noqa: BLE001 - the end report is printed however the play ended
        stopped = err
        raise
    finally:
        result.bus_lines = bus.report().lines()
        _end_report(result, plan, stopped, report)


def _end_report(r: "PlayResult", plan: "Plan", stopped: BaseException | None, report: Path | None) -> None:
    """What the play did, for the user (and as JSON with --report)."""
    from animaface.controller.stopping import Stopped

    how = (f"stopped ({stopped.name})" if isinstance(stopped, Stopped) else
           "ended by an error" if stopped is not None else "done")
    cycles = sum(int(s["cycles"]) for s in r.loop_stats)
    late = max((s["start_lateness_ms_p99"] for s in r.loop_stats), default=0.0)
    tell(f"play {how}: {r.loops} loop(s), {cycles} cycles, {r.deadline_misses} deadline misses, "
         f"commands late p99 {late:.1f} ms")
    if r.sound:
        s = r.sound
        tell(f"sound: {s['device']} at {s['rate_hz']} Hz, output latency {s['latency_ms']:.1f} ms, "
             f"{s['underflows']} underflows" + (" (a device with no clock of its own, held to real time)"
                                                if s["held_to_real_time"] else ""))
    for line in r.goal_lines() + r.fault_lines() + r.bus_lines + plan.safety_lines():
        tell(line)
    if report is not None:
        from animaface.controller.files import output_file

        data = {"result": how, "loops": r.loops, "cycles": cycles, "deadline_misses": r.deadline_misses,
                "loop": r.loop_stats, "sound": r.sound, "first_sound_monotonic": r.first_sound_monotonic,
                "sound_closed_monotonic": r.sound_closed_monotonic, "bus": r.bus_lines, "faults": r.fault_lines(),
                "safety": plan.safety, "goals": r.goals_report()}
        with output_file(report) as tmp:
            tmp.write_text(json.dumps(data, indent=2), encoding="utf-8")


def bake(
    show_path: Annotated[Path, typer.Argument(metavar="SHOW", help="Show script (.yaml); with --board also a "
                                                                   "baked plan (.plan).")],
    out: Annotated[Path, typer.Option("--out", help="Plan file to write (.plan); with --board, the board's "
                                                    "show image (.hex).")],
    head: HeadPlayOpt = None,
    model: ModelOpt = None,
    board: Annotated[Optional[BridgeBoard], typer.Option(
        "--board", help="A standalone show for a PWM-bridge head: the board whose flash takes it (mega, uno); "
                        "flash it with `make -C firmware flash-show-mega SHOW=FILE.hex` (docs/firmware.md).")] = None,
    loop: Annotated[bool, typer.Option("--loop", help="With --board: the board plays the show again and again "
                                                      "until the trigger is pressed (a museum loop).")] = False,
) -> None:
    """Resolve a show ahead (model, TTS, retargeting, latency leads, safety) into one plan file that
    plays without the model or a TTS engine — or, with --board, into a show the PWM bridge board plays
    from its own flash on a button, with no computer."""
    from animaface.controller.bake import PLAN_SUFFIX, for_head, load_plan, save_plan
    from animaface.controller.files import check_output

    want = ".hex" if board is not None else PLAN_SUFFIX
    if out.suffix.lower() != want:
        raise AnimafaceError(f"--out {out}: " + ("a board's show image is an Intel HEX file: give a name ending in .hex"
                                                 if board is not None else f"a plan file's name ends in {PLAN_SUFFIX}"
                                                 " (or give --board for a board's .hex)"))
    if loop and board is None:
        raise AnimafaceError("--loop is for a board's standalone show (--board); a plan loops when played: "
                             "`animaface play show.plan --loop`")
    kinds = (".yaml", ".yml") + ((PLAN_SUFFIX,) if board is not None else ())
    if show_path.suffix.lower() not in kinds:
        raise AnimafaceError(f"{show_path}: bake takes a show script (.yaml)" +
                             (" or a plan (.plan)" if board is not None else "; `play` takes a single file as it is"))
    check_output(out, inputs=[show_path])
    if show_path.suffix.lower() == PLAN_SUFFIX:
        plan = load_plan(show_path)
        if head is not None:
            from animaface.controller.profile import load_profile

            plan = for_head(plan, load_profile(head), str(show_path))
    else:
        show = _show_from_args(show_path, None, None, None, head, model)
        plan, _ = _bake(show, _head(head, show, None), use_cache=False)
    if board is not None:
        _write_board_show(plan, board, loop, out, show_path)
        return
    save_plan(plan, out)
    tell(f"wrote {out}: {len(plan.cues)} cues, {plan.end_s:.1f} s, head {plan.head.name}, "
         f"{plan.commands.shape[0]} cycles × {len(plan.names)} servos, sound {plan.sound_s:.1f} s at "
         f"{plan.sound_rate} Hz ({out.stat().st_size / 1e6:.1f} MB)")
    for line in plan.safety_lines():
        tell(line)


def _write_board_show(plan: "Plan", board: BridgeBoard, loop: bool, out: Path, source: Path) -> None:
    """The board's show image, and its sound beside it (OUT.wav) for the player the cue output starts."""
    from animaface.controller.bus.board_show import BOARDS, show_image, write_show_hex
    from animaface.controller.files import check_output, output_file

    image = show_image(plan, BOARDS[board.value], loop=loop)
    wav = out.with_suffix(".wav")
    if plan.sound.size:
        check_output(wav, inputs=[source])
    write_show_hex(image, out, inputs=(source,))
    if plan.sound.size:
        import soundfile as sf

        with output_file(wav, inputs=[source]) as tmp:
            sf.write(str(tmp), plan.sound, plan.sound_rate, subtype="PCM_16")
    b = image.board
    tell(f"wrote {out}: a standalone show for the {b.name} board ({b.mcu}), {image.seconds:.1f} s of "
         f"{len(image.servos)} servos ({', '.join(image.servos)}), {len(image.data)} of its {b.show_bytes} bytes of "
         f"show{', looping' if loop else ''}; the sound starts {image.sound_at_s * 1000:.0f} ms after the first row")
    tell(f"flash it beside the firmware: make -C firmware flash-show-{b.name} PORT=/dev/tty... SHOW={out}; the "
         f"trigger is {b.trigger_pin} (to GND), the sound player's cue {b.cue_pin} (docs/firmware.md)")
    if plan.sound.size:
        tell(f"wrote {wav}: the show's sound ({plan.sound_s:.1f} s), for the sound player the cue starts (the "
             "board plays no sound)")
    for line in plan.safety_lines():
        tell(line)


def bench_play(
    seconds: Annotated[float, typer.Option("--seconds", help="Length of the show to play, seconds.")] = 60.0,
    audio_device: Annotated[Optional[str], typer.Option("--audio-device", help="Sound output for the show.")] = None,
) -> None:
    """A/V offset of a show of several cues on the emulator linked to the MuJoCo face (real SDK), the time
    from `play` to the first sound (baked and unbaked, cached), and the safe-stop time after SIGINT."""
    from animaface.sim.play_bench import run_bench

    if not 5.0 <= seconds <= 3600.0:
        raise AnimafaceError("--seconds must be 5..3600")
    typer.echo(json.dumps(run_bench(seconds, audio_device), indent=2))
    sys.stdout.flush()
