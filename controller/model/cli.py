"""Command functions for the speech model: train, export, evaluate, infer, bench infer.

They are plain Typer command functions; animaface.controller.cli registers them (`register`).
torch is imported only inside train/export/evaluate-of-a-run, so `infer` starts fast and runs
where torch is not installed.
"""

import json
import logging
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Optional

import typer
from animaface.controller.cli import err_console, tell
from animaface.controller.errors import AnimafaceError

if TYPE_CHECKING:
    from animaface.controller.model.closure import ClosureDecision

log = logging.getLogger(__name__)


class _Console:
    """rich's Console on stderr, made on first use (rich is not imported at start-up); a plain line
    goes through `tell`, which needs no rich where rich would not change it."""

    def print(self, *objects: object, **options: object) -> None:
        """`Console.print`; one plain string goes through `tell`."""
        if len(objects) == 1 and isinstance(objects[0], str) and not options:
            tell(objects[0])
        else:
            err_console().print(*objects, **options)

    def __getattr__(self, name: str) -> object:
        return getattr(err_console(), name)


console = _Console()

_FORMATS = ("csv", "livelink", "json")

_GAIN_HELP = "Closure decision steepness (docs/model.md): > 1 makes the lips' shut/open choice sharper."
_BIAS_HELP = "Closure decision bias: below 0 shuts the lips more eagerly (more /p b m/ closed, more wrong shuts)."
ClosureGain = Annotated[Optional[float], typer.Option("--closure-gain", help=_GAIN_HELP)]
ClosureBias = Annotated[Optional[float], typer.Option("--closure-bias", help=_BIAS_HELP)]


def closure_option(gain: float | None, bias: float | None,
                   default: "ClosureDecision | None" = None) -> "ClosureDecision | None":
    """The decision the options ask for; `default` (None: no decision) where neither is given."""
    from animaface.controller.model.closure import ClosureDecision

    if gain is None and bias is None:
        return default
    return ClosureDecision(1.0 if gain is None else gain, 0.0 if bias is None else bias)


def infer_cmd(
    audio: Annotated[Path, typer.Argument(help="Speech to animate: wav, flac, mp3, ogg (or anything ffmpeg reads).")],
    out: Annotated[Path, typer.Option("--out", help="Track to write.")],
    model: Annotated[Optional[Path], typer.Option("--model", help="ONNX model (default: the shipped one).")] = None,
    streaming: Annotated[bool, typer.Option("--streaming", help="Run hop by hop as live input would.")] = False,
    fmt: Annotated[str, typer.Option("--format", help="csv (time + ARKit columns), livelink or json.")] = "csv",
    smooth: Annotated[Optional[bool], typer.Option("--smooth/--no-smooth", help="Smooth the track (default: "
                                                   "Savitzky–Golay offline, none when streaming).")] = None,
    closure_gain: ClosureGain = None,
    closure_bias: ClosureBias = None,
) -> None:
    """Speech → blendshape track with the speech model (100 fps; Live Link at 60 fps)."""
    from animaface.controller.audio import iter_audio, load_audio
    from animaface.controller.files import check_output
    from animaface.controller.model.runtime import SpeechModel, infer
    from animaface.controller.trackio import write_track

    if fmt not in _FORMATS:
        raise AnimafaceError(f"--format {fmt!r}: use one of {', '.join(_FORMATS)}")
    check_output(out, inputs=[audio, model])  # before the work: never over the recording
    m = SpeechModel(model, closure=closure_option(closure_gain, closure_bias))
    if streaming:
        track = infer(load_audio(audio), m, streaming=True, smooth=smooth)
        frames = write_track(track, out, fmt, fps=60.0, inputs=[audio])  # type: ignore[arg-type]
    else:  # block by block, in constant memory however long the recording (tested equal to the whole)
        chunks = m.offline_blocks(iter_audio(audio), smooth=True if smooth is None else smooth)
        frames = write_track(chunks, out, fmt, fps=60.0, inputs=[audio])  # type: ignore[arg-type]
    mode = "streaming" if streaming else "offline"
    rate = 60.0 if fmt == "livelink" else m.meta.fps
    console.print(f"wrote {out} ({fmt}, {frames} frames at {rate:g} fps, {mode}, model {m.path.name})")


def train_cmd(
    config: Annotated[str, typer.Option("--config", help="Config YAML or shipped name (streaming, feedforward, "
                                                         "seq2seq, transformer, …).")],
    data: Annotated[list[str], typer.Option("--data", help="Pair folder (audio + same-name track), corpus[:split] "
                                                           "or synthetic:N; repeat it to train on several.")],
    out: Annotated[Path, typer.Option("--out", help="Run folder to write (checkpoints, log.csv).")],
    val_data: Annotated[Optional[str], typer.Option("--val-data", help="Validation pairs (default: every n-th "
                                                                        "utterance of --data per voice).")] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Continue the run in --out from last.pt.")] = False,
    epochs: Annotated[Optional[int], typer.Option("--epochs", help="Override train.max_epochs.")] = None,
    seed: Annotated[Optional[int], typer.Option("--seed", help="Override train.seed.")] = None,
) -> None:
    """Train a speech-to-blendshape model (Adam, early stopping, checkpoints, CSV log)."""
    from animaface.controller.model.pairs import every_nth_split, load_data
    from animaface.controller.model.train.config import load_config

    if (out / "last.pt").exists() and not resume:  # before loading torch and the data: fail fast
        raise AnimafaceError(f"{out}: a run is already there; pass --resume to continue it or choose another --out")
    cfg = load_config(config)
    if epochs is not None:
        cfg.train.max_epochs = epochs
    if seed is not None:
        cfg.train.seed = seed
    utts = [u for spec in data for u in load_data(spec, cfg.train.seed)]
    if val_data is None:
        train_utts, val_utts = every_nth_split(utts, cfg.train.val_every)
    else:
        train_utts, val_utts = utts, load_data(val_data, cfg.train.seed + 1)
    from animaface.controller.model.train.train import train_run

    result = train_run(cfg, train_utts, val_utts, out, resume=resume)
    console.print(f"{out}: best validation loss {result.best_val:.5f} at epoch {result.best_epoch} "
                  f"({result.parameters:,} parameters{', stopped early' if result.stopped_early else ''}); "
                  f"export with `animaface export --run {out} --out MODEL.onnx`")


def export_cmd(
    run: Annotated[Path, typer.Option("--run", help="Training run folder.")],
    out: Annotated[Path, typer.Option("--out", help="ONNX file to write (the step graph goes beside it).")],
    no_check: Annotated[bool, typer.Option("--no-check", help="Skip the torch vs onnxruntime parity check.")] = False,
    block_hops: Annotated[Optional[int], typer.Option(
        "--block-hops", help="Hops of audio per streaming step (default 2): 1 for the lowest latency; each "
                             "more adds 10 ms and saves work per hop.")] = None,
    closure_gain: ClosureGain = None,
    closure_bias: ClosureBias = None,
) -> None:
    """Export a run's best checkpoint to ONNX (offline + streaming step graphs), parity-checked."""
    from animaface.controller.model.train.export import DEFAULT_BLOCK_HOPS, export_run

    blocks = DEFAULT_BLOCK_HOPS if block_hops is None else block_hops
    from animaface.controller.model.closure import EXPORTED

    decision = closure_option(closure_gain, closure_bias, EXPORTED)
    report = export_run(run, out, check=not no_check, block_hops=blocks, closure=decision)
    typer.echo(json.dumps(report, indent=2))


def evaluate_cmd(
    model: Annotated[str, typer.Option("--model", help="ONNX model, a training run folder, or 'baseline'.")],
    data: Annotated[str, typer.Option("--data", help="Pair folder, or synthetic-test:N (held-out toy voices).")],
    out: Annotated[Optional[Path], typer.Option("--out", help="JSON report to write.")] = None,
    plots: Annotated[Optional[Path], typer.Option("--plots", help="Folder for per-utterance PNG plots.")] = None,
    streaming: Annotated[bool, typer.Option("--streaming", help="Evaluate the streaming path.")] = False,
    no_baseline: Annotated[bool, typer.Option("--no-baseline", help="Skip the audio-amplitude jaw baseline.")] = False,
    closure_gain: ClosureGain = None,
    closure_bias: ClosureBias = None,
    conditions: Annotated[Optional[str], typer.Option(
        "--conditions", help="'real': score the data as heard through real noise (20, 10, 5 dB SNR) and rooms, "
                             "one row per condition with the targets met or missed; or a comma-separated list "
                             "of those conditions' names (docs/model.md).")] = None,
) -> None:
    """Score a model per voice and overall: L2, LVE, LBE/FBE, closure, rounding, lag (+ the baseline)."""
    from rich.console import Console

    from animaface.controller.model.evaluate import evaluate, evaluate_conditions, print_conditions, print_report
    from animaface.controller.model.pairs import load_data

    decision = closure_option(closure_gain, closure_bias)
    if out is not None:
        from animaface.controller.files import check_output

        check_output(out, inputs=[model, data])  # before the work, not after it
    if conditions is not None:
        from animaface.controller.data.conditions import condition_by_name, real_conditions

        chosen = real_conditions() if conditions == "real" else \
            tuple(condition_by_name(c.strip()) for c in conditions.split(",") if c.strip())
        report = evaluate_conditions(model, load_data(data, seed=12345), chosen, streaming=streaming, closure=decision)
        print_conditions(report, Console())
    else:
        report = evaluate(model, load_data(data, seed=12345), streaming=streaming, baseline=not no_baseline,
                          plots_dir=plots, closure=decision)
        print_report(report, Console())
    if out is not None:
        from animaface.controller.files import output_file

        with output_file(out, inputs=[model, data]) as tmp:
            tmp.write_text(json.dumps(report, indent=2), encoding="utf-8")
        console.print(f"wrote {out}")


def bench_infer_cmd(
    model: Annotated[Optional[Path], typer.Option("--model", help="ONNX model (default: the shipped one).")] = None,
    seconds: Annotated[float, typer.Option(help="Seconds of audio per measurement.")] = 20.0,
    paper: Annotated[bool, typer.Option("--paper/--no-paper", help="Also time the blendshape paper's configuration "
                                                                  "(wav2vec 2.0 base + transformer, random "
                                                                  "weights; needs torch).")] = True,
) -> None:
    """Parameters, size, offline and streaming speed, latency and peak RSS, as JSON."""
    from animaface.controller.model.bench import bench_infer

    typer.echo(json.dumps(bench_infer(model, seconds, paper), indent=2))


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    """Add the model commands to the animaface app (and `bench infer` to its bench group)."""
    app.command("infer")(infer_cmd)
    app.command("train")(train_cmd)
    app.command("export")(export_cmd)
    app.command("evaluate")(evaluate_cmd)
    bench_app.command("infer")(bench_infer_cmd)
