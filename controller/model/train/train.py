"""The training loop: Adam, early stopping on validation loss, checkpoints and resume, seeds, a
progress bar with the losses and a CSV log.

A run folder holds everything needed to export or resume:
  config.yaml  the validated config, every field spelt out
  run.json     features, voices → style ids, delay/lookahead/lead, parameter count
  log.csv      one row per epoch: losses, learning rate, seconds (the validation loss, which picks
               best.pt, is the face's; the phone loss, when on, is logged beside it)
  last.pt      model + optimiser + RNG state after the latest epoch (resume from here)
  best.pt      the model with the lowest validation loss (export this)
"""

from __future__ import annotations

import csv
import json
import logging
import random
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from animaface.controller.data.phonemes import ARPABET
from animaface.controller.errors import AnimafaceError
from animaface.controller.features import FeatureConfig
from animaface.controller.model.basis import basis_from_spec
from animaface.controller.model.pairs import Utterance, check_utterances
from animaface.controller.model.train.augment import MelWarp
from animaface.controller.model.train.config import TrainConfig, dump_config, parse_config
from animaface.controller.model.train.data import Batch, CropSampler, Example, prepare, whole
from animaface.controller.model.train.losses import PARTS, BlendshapeVertexLoss, phone_cross_entropy, presence_bce
from animaface.controller.model.train.nets import build_net, count_parameters
from torch import nn
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

log = logging.getLogger(__name__)

LOGGED = (*PARTS, "phone", "presence")
LOG_FIELDS = ("epoch", "train_loss", *(f"train_{p}" for p in LOGGED), "val_loss", *(f"val_{p}" for p in LOGGED),
              "lr", "seconds")


@dataclass
class RunResult:
    """What a training run did; `history` has one dict per epoch (the CSV rows)."""

    run_dir: Path
    best_epoch: int
    best_val: float
    parameters: int
    stopped_early: bool
    history: list[dict[str, float]] = field(default_factory=list)


def seed_everything(seed: int) -> None:
    """Fixed seeds for Python, numpy's legacy global and torch (the run's own RNGs are seeded too)."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def feature_config(cfg: TrainConfig) -> FeatureConfig:
    """The project's features, with the config's overrides (normally none)."""
    return FeatureConfig.from_dict({**FeatureConfig().to_dict(), **cfg.features})


def _forward(net: nn.Module, phone_head: nn.Module | None, inputs: torch.Tensor, b: Batch,
             targets: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The net's weights for a batch, the phone loss of its classifier and the speech-presence
    loss of its presence output (each 0 without one)."""
    if phone_head is None and not getattr(net, "presence", False):
        pred = net(inputs, b.feats.shape[1], targets, b.style)
        return pred, pred.new_zeros(()), pred.new_zeros(())
    h = net.hidden(inputs)
    pred, present = net.decode_parts(h)
    phone = phone_cross_entropy(phone_head(h), b.phones) if phone_head is not None else pred.new_zeros(())
    return pred, phone, presence_bce(present, b.phones) if present is not None else pred.new_zeros(())


def _evaluate(net: nn.Module, phone_head: nn.Module | None, loss_fn: BlendshapeVertexLoss,
              examples: Sequence[Example], delay: int, hop: int) -> list[float]:
    """Frame-weighted mean of [face total, *face parts, phone] over whole validation utterances."""
    net.eval()
    sums = np.zeros(1 + len(LOGGED))
    frames = 0.0
    with torch.no_grad():
        for ex in examples:
            b = whole(ex, delay, hop)
            pred, phone, present = _forward(net, phone_head, b.inputs(net.input_kind), b, None)
            total, parts = loss_fn(pred, b.targets, b.mask)
            n = float(b.mask.sum())
            sums += n * np.array([float(total), *(float(p) for p in parts), float(phone), float(present)])
            frames += n
    return [float(v) for v in sums / max(frames, 1)]


def _progress(enabled: bool) -> Any:
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                    TextColumn("{task.fields[losses]}"), console=Console(stderr=True), disable=not enabled,
                    transient=False)


def train_run(cfg: TrainConfig, train_utts: Sequence[Utterance], val_utts: Sequence[Utterance], out: str | Path,
              resume: bool = False, progress: bool = True) -> RunResult:
    """Train `cfg` on `train_utts`, early-stopping on `val_utts`; write the run folder `out`."""
    run = Path(out)
    last_path = run / "last.pt"
    if last_path.exists() and not resume:
        raise AnimafaceError(f"{run}: a run is already there; pass --resume to continue it or choose another --out")
    if resume and not last_path.exists():
        raise AnimafaceError(f"{run}: nothing to resume (no last.pt)")
    train_utts, val_utts = check_utterances(train_utts), check_utterances(val_utts)
    tp = cfg.train
    torch.set_num_threads(tp.threads)
    seed_everything(tp.seed)
    fcfg = feature_config(cfg)
    voices = sorted({u.voice for u in train_utts})
    styles = {v: i % cfg.model.transformer.styles for i, v in enumerate(voices)}

    net = build_net(cfg.model, fcfg.n_mels)
    delay = int(net.delay_frames)
    pad = max(delay, 0)
    lc = cfg.loss
    uses_basis = lc.vertex_weight > 0 or lc.aperture_weight > 0 or lc.closure_weight > 0
    basis = basis_from_spec(lc.basis) if uses_basis else None
    loss_fn = BlendshapeVertexLoss(lc.blendshape_weight, lc.vertex_weight, basis, lc.aperture_weight, lc.closed_boost,
                                   lc.closure_weight)
    # the phone loss's classifier: trained with the net, kept in last.pt, never exported
    phone_head = nn.Linear(net.gru.hidden_size, len(ARPABET)) if lc.phone_weight > 0 else None
    trainable = [p for p in net.parameters() if p.requires_grad]
    trainable += list(phone_head.parameters()) if phone_head is not None else []
    # the weights that are validated, kept and exported: the net's, or their moving average, which
    # swings less from batch to batch on voices it has not heard than the last step's weights do
    ema = AveragedModel(net, multi_avg_fn=get_ema_multi_avg_fn(tp.ema)) if tp.ema else None
    kept = ema.module if ema is not None else net
    opt = torch.optim.Adam(trainable, lr=tp.lr, weight_decay=tp.weight_decay)

    t0 = time.perf_counter()
    train_ex = prepare(train_utts, fcfg, pad, styles, tp.seed, tp.augment_gain_db, tp.augment_noise_db)
    val_ex = prepare(val_utts, fcfg, pad, styles, tp.seed + 1)
    log.info("prepared %d training and %d validation utterances in %.1f s", len(train_ex), len(val_ex),
             time.perf_counter() - t0)
    rng = np.random.default_rng(tp.seed)
    sampler = CropSampler(train_ex, tp.crop_frames, tp.batch_size, delay, tp.warmup_frames, fcfg.hop, rng)
    per_epoch = tp.batches_per_epoch or sampler.batches_per_epoch
    warp = MelWarp(fcfg, tp.augment_vtlp, rng)

    start_epoch, best_val, best_epoch, bad, history = 1, float("inf"), 0, 0, []
    if resume:
        ck = torch.load(last_path, map_location="cpu", weights_only=False)
        if ("phone_head" in ck) != (phone_head is not None):
            raise AnimafaceError(f"{run}: started {'with' if 'phone_head' in ck else 'without'} loss.phone_weight; "
                                 "resume it with the config it started with, or train a new run")
        net.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optim"])
        if phone_head is not None:
            phone_head.load_state_dict(ck["phone_head"])
        if ema is not None and "ema" in ck:
            ema.load_state_dict(ck["ema"])
        elif ema is not None:  # a run started without train.ema: the average starts from here
            log.info("%s had no weight average: starting one at epoch %d", run, ck["epoch"] + 1)
        torch.set_rng_state(ck["torch_rng"])
        rng.bit_generator.state = ck["numpy_rng"]
        start_epoch, best_val, best_epoch, bad = ck["epoch"] + 1, ck["best_val"], ck["best_epoch"], ck["bad_epochs"]
        history = ck["history"]
        log.info("resuming %s after epoch %d (best %.5f at %d)", run, ck["epoch"], best_val, best_epoch)
    else:
        run.mkdir(parents=True, exist_ok=True)
        (run / "config.yaml").write_text(dump_config(cfg), encoding="utf-8")
        info = {"arch": cfg.model.arch, "features": fcfg.to_dict(), "styles": styles, "delay_frames": delay,
                "lookahead_frames": int(net.lookahead_frames), "lead_frames": cfg.model.lead_frames,
                "parameters": count_parameters(net), "train_utterances": len(train_ex),
                "val_utterances": len(val_ex), "train_voices": voices}
        (run / "run.json").write_text(json.dumps(info, indent=2), encoding="utf-8")
        with (run / "log.csv").open("w", newline="") as f:
            csv.writer(f).writerow(LOG_FIELDS)

    stopped = bad >= tp.patience
    with _progress(progress) as bar:
        for epoch in range(start_epoch, tp.max_epochs + 1):
            if stopped:
                break
            task = bar.add_task(f"epoch {epoch}/{tp.max_epochs}", total=per_epoch, losses="")
            net.train()
            if phone_head is not None:
                phone_head.train()
            e0 = time.perf_counter()
            sums = np.zeros(1 + len(LOGGED))
            for i in range(per_epoch):
                b = sampler.batch()
                inputs = warp(b.feats) if net.input_kind == "mel" else b.inputs(net.input_kind)
                pred, phone, present = _forward(net, phone_head, inputs, b, b.targets)
                total, parts = loss_fn(pred, b.targets, b.mask)
                total = total + lc.phone_weight * phone + lc.presence_weight * present
                opt.zero_grad(set_to_none=True)
                total.backward()
                nn.utils.clip_grad_norm_(trainable, tp.grad_clip)
                opt.step()
                if ema is not None:
                    ema.update_parameters(net)
                sums += [total.item(), *(p.item() for p in parts), phone.item(), present.item()]
                bar.update(task, advance=1, losses=f"loss {sums[0] / (i + 1):.5f}")
            tr = [float(v) for v in sums / per_epoch]
            va = _evaluate(kept, phone_head, loss_fn, val_ex, delay, fcfg.hop)
            row = {"epoch": epoch, "train_loss": tr[0], **{f"train_{p}": v for p, v in zip(LOGGED, tr[1:])},
                   "val_loss": va[0], **{f"val_{p}": v for p, v in zip(LOGGED, va[1:])},
                   "lr": opt.param_groups[0]["lr"], "seconds": time.perf_counter() - e0}
            history.append(row)
            bar.update(task, losses=f"train {tr[0]:.5f}  val {va[0]:.5f}")
            with (run / "log.csv").open("a", newline="") as f:
                csv.writer(f).writerow([f"{row[k]:.6g}" if isinstance(row[k], float) else row[k] for k in LOG_FIELDS])
            if va[0] < best_val - tp.min_delta:
                best_val, best_epoch, bad = va[0], epoch, 0
                torch.save({"model": kept.state_dict(), "config": cfg.model_dump(mode="json"), "epoch": epoch,
                            "val_loss": va[0]}, run / "best.pt")
            else:
                bad += 1
                if tp.lr_patience and bad % tp.lr_patience == 0:
                    for group in opt.param_groups:
                        group["lr"] *= 0.5
                    log.info("no better validation for %d epochs: lr %.2e", bad, opt.param_groups[0]["lr"])
            stopped = bad >= tp.patience
            torch.save({"model": net.state_dict(), "optim": opt.state_dict(), "epoch": epoch, "best_val": best_val,
                        "best_epoch": best_epoch, "bad_epochs": bad, "history": history,
                        "torch_rng": torch.get_rng_state(), "numpy_rng": rng.bit_generator.state,
                        **({"ema": ema.state_dict()} if ema is not None else {}),
                        **({"phone_head": phone_head.state_dict()} if phone_head is not None else {})}, last_path)
            log.info("epoch %d: train %.5f val %.5f%s", epoch, tr[0], va[0], " (best)" if best_epoch == epoch else "")
    return RunResult(run, best_epoch, best_val, count_parameters(net), stopped, history)


@dataclass
class LoadedRun:
    """A trained net with what it was trained with."""

    net: nn.Module
    config: TrainConfig
    features: FeatureConfig
    styles: dict[str, int]
    info: dict[str, Any]


def load_run(run_dir: str | Path, which: str = "best") -> LoadedRun:
    """The net of a run folder (best.pt by default) in eval mode."""
    run = Path(run_dir)
    path = run / f"{which}.pt"
    if not path.is_file():
        raise AnimafaceError(f"{run}: no {which}.pt (is it a training run folder? train one with `animaface train`)")
    info = json.loads((run / "run.json").read_text(encoding="utf-8"))
    ck = torch.load(path, map_location="cpu", weights_only=False)
    cfg = parse_config(ck["config"], str(path))
    # a wav2vec 2.0 checkpoint path is only needed to start training: the run's weights include it
    cfg.model.encoder.checkpoint = None
    fcfg = FeatureConfig.from_dict(info["features"])
    net = build_net(cfg.model, fcfg.n_mels)
    net.load_state_dict(ck["model"])
    net.eval()
    return LoadedRun(net, cfg, fcfg, info["styles"], info)
