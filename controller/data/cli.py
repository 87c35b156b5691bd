"""CLI pieces for speech data: the `data` sub-app (synth, voices, align, import, info), `say`
and `bench data`. The main CLI registers them; errors are AnimafaceError, printed as one line.
"""


import json
import logging
from pathlib import Path
from typing import Annotated, Optional

import typer

from animaface.controller.errors import AnimafaceError

log = logging.getLogger(__name__)
class _Console:
    """rich's Console on stderr, made on first use (rich is not imported at start-up)."""

    def __getattr__(self, name: str) -> object:
        from rich.console import Console

        return getattr(Console(stderr=True, soft_wrap=True), name)


console = _Console()

data_app = typer.Typer(help="Speech training data: a synthetic TTS corpus, aligned recordings, imported captures.",
                       no_args_is_help=True)


def _split_list(text: Optional[str]) -> Optional[tuple[str, ...]]:
    return tuple(x.strip() for x in text.split(",") if x.strip()) if text else None


@data_app.command("synth")
def synth(
    hours: Annotated[float, typer.Option("--hours", help="Hours of speech to make (about; the plan estimates durations).")],
    out: Annotated[Path, typer.Option("--out", help="Corpus folder (new, or one to resume).")],
    workers: Annotated[int, typer.Option("--workers", help="Worker processes.")] = 1,
    seed: Annotated[int, typer.Option("--seed", help="Decides every sentence, voice, rate, pitch and effect.")] = 0,
    engines: Annotated[Optional[str], typer.Option("--engines", help="Comma-separated: espeak,mbrola,flite,festival (default: all installed).")] = None,
    test_speakers: Annotated[Optional[str], typer.Option("--test-speakers", help="Comma-separated speakers held out into the test split.")] = None,
    fps: Annotated[float, typer.Option("--fps", help="Teacher track frame rate.")] = 100.0,
    shard_size: Annotated[int, typer.Option("--shard-size", help="Utterances per shard.")] = 25,
    no_augment: Annotated[bool, typer.Option("--no-augment", help="Keep the audio clean.")] = False,
    augment_profile: Annotated[str, typer.Option("--augment-profile", help="v1: synthetic noise and rooms; rooms: "
                                                 "real recorded noise, simulated rooms, non-speech sounds and "
                                                 "utterances (docs/data.md).")] = "v1",
) -> None:
    """Make a synthetic corpus: many voices, exact phone times, teacher tracks, augmented audio."""
    from animaface.controller.data.corpus import ShardResult, SynthConfig, synthesize_corpus
    from animaface.controller.data.engines import ENGINE_NAMES
    from animaface.controller.data.splits import DEFAULT_TEST_SPEAKERS

    if workers < 1:
        raise AnimafaceError("--workers must be at least 1")
    config = SynthConfig(hours=hours, seed=seed, fps=fps, shard_size=shard_size, augment=not no_augment,
                         engines=_split_list(engines) or ENGINE_NAMES,
                         test_speakers=_split_list(test_speakers) or DEFAULT_TEST_SPEAKERS,
                         augment_profile=augment_profile)
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    columns = (TextColumn("[bold]synth"), BarColumn(), MofNCompleteColumn(), TextColumn("shards"),
               TextColumn("{task.fields[audio]:.1f} min of speech"), TimeElapsedColumn(), TimeRemainingColumn())
    with Progress(*columns, console=Console(stderr=True, soft_wrap=True), transient=False) as bar:
        task = bar.add_task("synth", total=None, audio=0.0)

        def tick(res: ShardResult, done: int, total: int) -> None:
            audio = bar.tasks[0].fields["audio"] + res.audio_s / 60.0
            bar.update(task, completed=done, total=total, audio=audio)

        summary = synthesize_corpus(out, config, workers=workers, progress=tick)
    console.print(f"wrote {out}: {summary['hours']:.3f} h in {summary['utterances']} utterances, "
                  f"{summary['voices']} voices from {len(summary['engines'])} engines ({', '.join(summary['engines'])}); "  # type: ignore[arg-type]
                  f"splits {json.dumps(summary['utterances_by_split'])}")


@data_app.command("noises")
def noises_cmd() -> None:
    """List the real recorded noises installed here: name, kind, and whether it evaluates or trains."""
    from animaface.controller.data.noises import all_noises

    found = all_noises()
    for n in found:
        typer.echo(f"{n.name}\t{n.kind}\t{n.split}\t{n.source}")
    if not found:
        console.print("no noise packages installed: run scripts/setup.sh (openttd-opensfx, asterisk-moh-opsound-g722, …)")


@data_app.command("voices")
def voices(engine: Annotated[Optional[str], typer.Option("--engine", help="Only this engine's voices.")] = None) -> None:
    """List the TTS voices installed here (ids for --voice), with the engines that are missing."""
    from animaface.controller.data.engines import ENGINE_NAMES, INSTALL_HINTS, Engines

    reg = Engines()
    for v in reg.voices():
        if engine is None or v.engine == engine:
            typer.echo(f"{v.id}\t{v.speaker}\t{v.description}")
    for name in ENGINE_NAMES:
        if name not in reg.available():
            console.print(f"{name}: not installed ({INSTALL_HINTS[name]})")


@data_app.command("align")
def align(
    audio_dir: Annotated[Path, typer.Argument(help="Folder of recordings, each with its transcript beside it (NAME.txt).")],
    out: Annotated[Optional[Path], typer.Option("--out", help="Corpus folder to write (default: AUDIO_DIR/aligned).")] = None,
    fps: Annotated[float, typer.Option("--fps", help="Teacher track frame rate.")] = 100.0,
    speaker: Annotated[Optional[str], typer.Option("--talker", help="Who is speaking, a name for the splits by voice (default: speakers.tsv's, "
                                                                     "else the folder's name).")] = None,
    skip_failed: Annotated[bool, typer.Option("--skip-failed", help="Leave out (and list) recordings pocketsphinx "
                                                                    "cannot align instead of stopping.")] = False,
) -> None:
    """Force-align recordings to their transcripts (pocketsphinx) and write teacher tracks."""
    from animaface.controller.data.align import align_dir

    dst = out or audio_dir / "aligned"
    summary = align_dir(audio_dir, dst, fps=fps, speaker=speaker, skip_failed=skip_failed)
    if summary.get("not_aligned"):
        console.print(f"left out (pocketsphinx could not align them): {', '.join(summary['not_aligned'])}")  # type: ignore[arg-type]
    console.print(f"wrote {dst}: {summary['utterances']} recordings, {summary['hours'] * 60:.2f} min; "  # type: ignore[operator]
                  f"teacher tracks in {dst / 'tracks'}")


@data_app.command("real")
def real(
    out: Annotated[Path, typer.Option("--out", help="Folder to write NAME.wav + NAME.txt into.")],
) -> None:
    """Collect the real human recordings reachable here, with transcripts, for evaluation on people."""
    from animaface.controller.data.realspeech import gather

    got = gather(out)
    if not got:
        raise AnimafaceError("no real recordings found; install codec2-examples (scripts/setup.sh does)")
    for rec in got:
        console.print(f"{rec.name}: {rec.source}")
    console.print(f"wrote {len(got)} recordings to {out}; next: animaface data align {out} --out ALIGNED")


@data_app.command("import")
def import_(
    takes: Annotated[list[Path], typer.Argument(help="Live Link Face CSV takes or BEAT-style JSON files.")],
    out: Annotated[Path, typer.Option("--out", help="Corpus folder to write (new or empty).")],
    audio: Annotated[Optional[Path], typer.Option("--audio", help="The take's recording (wav, mov, …); default: beside the take, same name.")] = None,
    fmt: Annotated[Optional[str], typer.Option("--format", help="livelink or json (default: detected).")] = None,
    take_fps: Annotated[Optional[float], typer.Option("--take-fps", help="Live Link frame rate, 60 or 30 (default: detected).")] = None,
    swap_mouth_lr: Annotated[bool, typer.Option("--swap-mouth-lr", help="Swap mouthLeft and mouthRight (some app versions export them swapped).")] = False,
    offset: Annotated[Optional[float], typer.Option("--offset", help="Audio time (s) of the take's first frame (default: from timecodes, else 0).")] = None,
    fps: Annotated[float, typer.Option("--fps", help="Model frame rate to resample to.")] = 100.0,
    speaker: Annotated[str, typer.Option("--talker", help="Who is speaking, a name for the splits by voice.")] = "user",
) -> None:
    """Import captured faces with their audio, resampled to the model's frame rate."""
    from animaface.controller.data.importers import import_takes

    if fmt not in (None, "livelink", "json"):
        raise AnimafaceError(f"--format {fmt!r}: use livelink or json")
    summary = import_takes(takes, out, fps=fps, audio=audio, fmt=fmt, take_fps=take_fps, swap_lr=swap_mouth_lr,
                           offset_s=offset, speaker=speaker)
    console.print(f"wrote {out}: {summary['utterances']} takes, {summary['hours'] * 60:.2f} min at {fps:g} fps")  # type: ignore[operator]


@data_app.command("info")
def info(corpus: Annotated[Path, typer.Argument(help="Corpus folder.")]) -> None:
    """Print a corpus's summary as JSON: hours and utterances per split and engine, speakers."""
    from animaface.controller.data.corpus import Corpus, summarize

    c = Corpus(corpus)
    typer.echo(json.dumps({"kind": c.info.get("kind"), "fps": c.info.get("fps"), **summarize(c.records)}, indent=2))


def say(
    text: Annotated[str, typer.Argument(help="What to say.")],
    out: Annotated[Path, typer.Option("--out", help="Speech to write (.wav, 16 kHz mono).")],
    out_track: Annotated[Path, typer.Option("--out-track", help="Teacher track to write (.csv with a time column; .json for BEAT-style).")],
    voice: Annotated[Optional[str], typer.Option("--voice", help="ENGINE:NAME, e.g. mbrola:us1, espeak:en-us+m3 (see `animaface data voices`).")] = None,
    speed: Annotated[float, typer.Option("--speed", help="Speaking rate relative to the voice's own (1: its own).")] = 1.0,
    pitch: Annotated[float, typer.Option("--pitch", help="Pitch shift in semitones.")] = 0.0,
    fps: Annotated[float, typer.Option("--fps", help="Track frame rate.")] = 100.0,
) -> None:
    """Speak text with a TTS voice and write the mouth track that goes with it."""
    import soundfile as sf

    from animaface.controller.data.engines import EngineError, Engines, Prosody, default_voice
    from animaface.controller.data.teacher import TeacherParams, teacher_track
    from animaface.controller.trackio import write_track

    from animaface.controller.files import check_output, output_file

    track = out_track
    if track.suffix.lower() not in (".csv", ".json"):
        raise AnimafaceError(f"--out-track {track}: use a .csv or .json file name")
    check_output(out)
    check_output(track, inputs=[out])
    engines = Engines()
    v = engines.voice(voice) if voice else default_voice(engines)
    if not 0.3 <= speed <= 3.0:
        raise AnimafaceError(f"--speed {speed:g}: give 0.3..3 (1 is the voice's own speed)")
    try:
        prosody = Prosody(rate=speed, pitch_st=pitch)
    except EngineError as err:
        raise AnimafaceError(str(err)) from None
    syn = engines.synthesize(text, v, prosody)
    tr = teacher_track(syn.segments, syn.duration, TeacherParams(fps=fps))
    with output_file(out) as tmp:  # whole or not at all
        sf.write(tmp, syn.audio, syn.sample_rate, subtype="PCM_16")
    write_track(tr, track, "json" if track.suffix.lower() == ".json" else "csv", inputs=[out])
    phones = " ".join(s.phone for s in syn.segments)
    console.print(f"{v.id}: {syn.duration:.2f} s → {out}, {tr.n_frames} frames at {fps:g} fps → {track}\nphones: {phones}")


def bench_data(
    minutes: Annotated[float, typer.Option("--minutes", help="Minutes of corpus to make for the timing.")] = 1.0,
    workers: Annotated[int, typer.Option("--workers", help="Worker processes for the corpus timing.")] = 1,
) -> None:
    """Corpus generation speed (audio hours per wall hour per worker), engine and alignment speed."""
    from animaface.controller.data.bench import run_bench

    typer.echo(json.dumps(run_bench(minutes, workers), indent=2))


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    """`animaface data …`, `animaface say` and `animaface bench data`."""
    app.add_typer(data_app, name="data")
    app.command("say")(say)
    bench_app.command("data")(bench_data)
