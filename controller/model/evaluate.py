"""`animaface evaluate`: score a model per voice and overall, next to the amplitude baseline.

The model is an exported ONNX file (run by onnxruntime, offline or streaming), a training run
folder (run by torch: for the nets that are not exported), or 'baseline'. Utterances without
phone times get the frame metrics only. Plots (PNG, like the speaker-agnostic paper's Figure 3: waveform,
phones, predicted vs reference jawOpen / mouthClose / mouthPucker) need matplotlib.

`evaluate_conditions` scores the same utterances as heard in each listening condition
(controller/data/conditions.py: real noise at set SNRs, rooms), against the reference of the
clean recording, and checks the targets of speech in real rooms (`TARGETS`) on the conditions
they apply to.
"""

from __future__ import annotations

import logging
from collections import defaultdict
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from animaface.controller.arkit import ARKIT_INDEX
from animaface.controller.errors import AnimafaceError
from animaface.controller.model.baseline import baseline_frames
from animaface.controller.model.basis import Basis, procedural_basis
from animaface.controller.model.closure import ClosureDecision
from animaface.controller.model.metrics import SegmentScores, aggregate, frame_metrics, segment_scores
from animaface.controller.model.pairs import FPS, Utterance, frame_targets

log = logging.getLogger(__name__)

Predictor = Callable[[Utterance], np.ndarray]
PLOT_CHANNELS = ("jawOpen", "mouthClose", "mouthPucker")


def make_predictor(spec: str | Path, streaming: bool = False, closure: ClosureDecision | None = None) -> Predictor:
    """'baseline', MODEL.onnx or a run folder → utterance → (n_frames, 52). `closure`: a run-time
    decision on an ONNX model's output (None: the model's own); a run folder's net goes through
    the decision an export would fold in (None: `EXPORTED` for a closure-head net)."""
    if str(spec) == "baseline":
        return lambda u: baseline_frames(u.audio)
    p = Path(spec)
    if p.is_dir():
        from animaface.controller.model.train.predict import run_predictor

        if streaming:
            raise AnimafaceError("--streaming needs an exported ONNX model, not a run folder")
        return run_predictor(p, closure=closure)
    from animaface.controller.model.runtime import SpeechModel

    model = SpeechModel(p, closure=closure)
    if streaming:
        return lambda u: model.streamer().run(u.audio).values
    return lambda u: model.offline(u.audio).values


def score(predict: Predictor, utts: Sequence[Utterance], basis: Basis,
          plots_dir: Path | None = None, tag: str = "model") -> dict[str, Any]:
    """Per-voice and overall metrics of `predict` on `utts`."""
    rows: dict[str, list[dict[str, float]]] = defaultdict(list)
    segs: dict[str, SegmentScores] = defaultdict(SegmentScores)
    for u in utts:
        ref = frame_targets(u.track, u.n_frames)
        pred = np.asarray(predict(u), np.float32)[: u.n_frames]
        if pred.shape != ref.shape:
            raise AnimafaceError(f"{u.uid}: prediction has shape {pred.shape}, expected {ref.shape}")
        rows[u.voice].append(frame_metrics(pred, ref, basis, FPS))
        if u.phones:
            segs[u.voice].extend(segment_scores(pred, u.phones, basis, FPS, ref))
        if plots_dir is not None:
            plot_utterance(u, pred, ref, plots_dir / f"{tag}_{u.uid.replace('/', '_')}.png")
    all_rows = [r for v in rows.values() for r in v]
    pooled = SegmentScores()
    for s in segs.values():
        pooled.extend(s)
    return {"overall": aggregate(all_rows, pooled),
            "voices": {v: aggregate(rows[v], segs[v]) for v in sorted(rows)}}


def evaluate(model: str | Path, utts: Sequence[Utterance], streaming: bool = False, baseline: bool = True,
             plots_dir: Path | None = None, basis: Basis | None = None,
             closure: ClosureDecision | None = None) -> dict[str, Any]:
    """The full report: the model, and (unless off) the amplitude baseline on the same utterances."""
    utts = list(utts)
    if not utts:
        raise AnimafaceError("no utterances to evaluate")
    b = basis or procedural_basis()
    if plots_dir is not None:
        plots_dir.mkdir(parents=True, exist_ok=True)
    report: dict[str, Any] = {"model": str(model), "mode": "streaming" if streaming else "offline",
                              **score(make_predictor(model, streaming, closure), utts, b, plots_dir)}
    if closure is not None:
        report["closure_decision"] = {"gain": closure.gain, "bias": closure.bias}
    if baseline and str(model) != "baseline":
        report["baseline"] = score(make_predictor("baseline"), utts, b)
    return report


#: Speech in real rooms (issue 19), on every targeted condition: (metric, bound, kind). 'min' and
#: 'max' bound the figure, 'abs' its magnitude, 'clean' its drop below the clean condition's.
TARGETS: tuple[tuple[str, float, str], ...] = (
    ("closure_auc", 0.03, "clean"), ("m_closure_rate", 0.95, "min"), ("pb_closure_rate", 0.95, "min"),
    ("lag_ms", 10.0, "abs"), ("pause_open_rate", 0.05, "max"), ("false_closure_rate", 0.12, "max"),
)
CONDITION_COLUMNS: tuple[str, ...] = ("closure_auc", "m_closure_rate", "pb_closure_rate", "lag_ms", "aperture_r",
                                      "jaw_r", "pause_open_rate", "false_closure_rate", "lve_mm")


def target_misses(overall: dict[str, float], clean: dict[str, float]) -> list[str]:
    """The targets a condition's overall figures miss, each as 'metric value (bound)'."""
    misses = []
    for key, bound, kind in TARGETS:
        v = float(overall.get(key, float("nan")))
        ok = {"min": v >= bound, "max": v <= bound, "abs": abs(v) <= bound,
              "clean": v >= float(clean.get(key, float("nan"))) - bound}[kind]
        if not ok:
            misses.append(f"{key} {v:.3g}")
    return misses


def evaluate_conditions(model: str | Path, utts: Sequence[Utterance], conditions: Sequence[Any],
                        streaming: bool = False, basis: Basis | None = None,
                        closure: ClosureDecision | None = None) -> dict[str, Any]:
    """The model on `utts` as heard in each condition (`conditions.Condition`), per condition: the
    full score and, on targeted ones, the targets it misses (the first condition is the reference
    for 'within 0.03 of clean': put clean first)."""
    from animaface.controller.data.conditions import apply_condition

    utts = list(utts)
    if not utts or not conditions:
        raise AnimafaceError("no utterances or no conditions to evaluate")
    b = basis or procedural_basis()
    predict = make_predictor(model, streaming, closure)
    report: dict[str, Any] = {"model": str(model), "mode": "streaming" if streaming else "offline", "conditions": {}}
    clean: dict[str, float] | None = None
    for cond in conditions:
        heard = [Utterance(u.uid, u.voice, apply_condition(u.audio, cond, u.uid), u.track, u.phones) for u in utts]
        part = score(predict, heard, b)
        clean = clean or part["overall"]
        part.update(name=cond.name, targeted=cond.targeted,
                    misses=target_misses(part["overall"], clean) if cond.targeted else [])
        report["conditions"][cond.name] = part
        log.info("%s: %s", cond.name, ", ".join(f"{k} {part['overall'][k]:.3g}" for k in CONDITION_COLUMNS))
    if closure is not None:
        report["closure_decision"] = {"gain": closure.gain, "bias": closure.bias}
    return report


#: Short headers for the conditions table (it has to fit a terminal).
_SHORT = {"closure_auc": "AUC", "m_closure_rate": "/m/", "pb_closure_rate": "/p b/", "lag_ms": "lag ms",
          "aperture_r": "gap r", "jaw_r": "jaw r", "pause_open_rate": "pause open", "false_closure_rate": "false cl.",
          "lve_mm": "LVE mm"}


def print_conditions(report: dict[str, Any], console: Any) -> None:
    """One row per condition: the figures the targets read, and the targets missed."""
    from rich.table import Table

    table = Table(title=f"{report['model']} ({report['mode']}): listening conditions")
    for col in ("condition", *(_SHORT[c] for c in CONDITION_COLUMNS), "targets"):
        table.add_column(col, justify="left" if col in ("condition", "targets") else "right")
    for name, part in report["conditions"].items():
        o = part["overall"]
        missed = [_SHORT[m.split()[0]] for m in part["misses"]]
        verdict = ("missed " + ", ".join(missed) if missed else "met") if part["targeted"] else "(report)"
        table.add_row(name, *(f"{o[k]:.3g}" for k in CONDITION_COLUMNS), verdict)
    console.print(table)


def print_report(report: dict[str, Any], console: Any) -> None:
    """One table per section (model, baseline): a row per metric, a column per voice and overall."""
    from rich.table import Table

    rows = ("utterances", "bs_l2", "lve_mm", "avg_lve_mm", "lbe", "fbe", "jaw_r", "aperture_r", "lag_ms", "bilabials",
            "bilabial_closure_rate", "m_closure_rate", "pb_closure_rate", "false_closure_rate", "closure_auc",
            "rounding_auc", "pause_frames", "pause_open_rate")
    for section in ("model", "baseline"):
        part = report if section == "model" else report.get("baseline")
        if part is None:
            continue
        title = f"{report['model']} ({report['mode']})" if section == "model" else "amplitude baseline"
        columns = [*part["voices"].items(), ("overall", part["overall"])]
        table = Table(title=title)
        table.add_column("metric")
        for name, _ in columns:
            table.add_column(name, justify="right")
        for key in rows:
            table.add_row(key, *(f"{m[key]:.4g}" if isinstance(m[key], float) else str(m[key]) for _, m in columns))
        console.print(table)


def plot_utterance(u: Utterance, pred: np.ndarray, ref: np.ndarray, path: Path) -> None:
    """Waveform with phone labels over predicted vs reference jawOpen, mouthClose, mouthPucker."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        log.warning("matplotlib is not installed: no plots (pip install matplotlib)")
        return
    fig, axes = plt.subplots(1 + len(PLOT_CHANNELS), 1, figsize=(10, 7), sharex=True)
    t_audio = np.arange(u.audio.size) / 16000
    axes[0].plot(t_audio, u.audio, lw=0.4, color="0.3")
    axes[0].set_ylabel("audio")
    for label, start, end in u.phones or ():
        axes[0].axvline(start, color="0.8", lw=0.5)
        axes[0].text((start + end) / 2, axes[0].get_ylim()[1] * 0.8, label, ha="center", fontsize=7)
    t = np.arange(ref.shape[0]) / FPS
    for ax, name in zip(axes[1:], PLOT_CHANNELS):
        ax.plot(t, ref[:, ARKIT_INDEX[name]], label="reference", color="tab:blue")
        ax.plot(t, pred[:, ARKIT_INDEX[name]], label="predicted", color="tab:orange")
        ax.set_ylabel(name)
        ax.set_ylim(-0.05, 1.05)
    axes[1].legend(loc="upper right", fontsize=7)
    axes[-1].set_xlabel("time (s)")
    fig.suptitle(f"{u.uid} ({u.voice})")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
