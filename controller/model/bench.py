"""`animaface bench infer`: the speech model's cost, next to the blendshape paper's configuration.

Each model is measured in a subprocess of its own, so its peak RSS is its own. The exported
model runs on onnxruntime with one thread, features included (they are part of every hop);
streaming is timed per call through `Streamer.push`, as a live stream feeds it: in blocks of
the model's block_hops (the default streaming figures) and, for a block model, one hop at a time.
The blendshape paper's configuration (wav2vec 2.0 base + the cross-modal transformer decoder,
random weights) runs on torch with one thread, when torch and torchaudio are installed: it is
offline only (its encoder sees the whole utterance and it decodes autoregressively).
"""

from __future__ import annotations

import json
import logging
import resource
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from animaface.controller.errors import AnimafaceError

log = logging.getLogger(__name__)


def bench_audio(seconds: float, seed: int = 0) -> np.ndarray:
    """`seconds` of toy speech (held-out voices), deterministic."""
    from animaface.controller.model.pairs import TEST_VOICES, synthetic_utterance

    parts, total, i = [], 0, 0
    while total < seconds * 16000:
        u = synthetic_utterance(TEST_VOICES[i % len(TEST_VOICES)], seed + i)
        parts.append(u.audio)
        total += u.audio.size
        i += 1
    return np.concatenate(parts)[: int(seconds * 16000)]


def peak_rss_mb() -> float:
    """This process's peak resident set size (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def measure_onnx(model_path: str | Path | None, seconds: float) -> dict[str, Any]:
    """Parameters, size, offline and streaming speed on one thread, latency, peak RSS (this process)."""
    from animaface.controller.model.runtime import SpeechModel

    audio = bench_audio(seconds)
    m = SpeechModel(model_path, threads=1)
    m.frames(audio[:16000])  # warm-up
    t0 = time.perf_counter()
    m.frames(audio)
    offline_s = time.perf_counter() - t0
    out: dict[str, Any] = {
        "model": str(m.path), "arch": m.meta.arch, "parameters": m.meta.parameters,
        "file_bytes": m.path.stat().st_size + sum(f.stat().st_size for f in m.step_paths if f.is_file()),
        "audio_s": seconds, "offline_audio_s_per_s": seconds / offline_s,
    }
    if m.can_stream:
        block = m.meta.block_hops
        out.update(_streaming(m, audio, block))
        if block > 1:
            out["one_hop_per_call"] = _streaming(m, audio, 1)
    out["peak_rss_mb"] = peak_rss_mb()
    return out


def _streaming(m: Any, audio: np.ndarray, hops: int) -> dict[str, Any]:
    """A fresh stream fed `hops` hops per `Streamer.push`: speed, per-call compute, latency."""
    st = m.streamer()
    n = hops * m.meta.features.hop
    times = np.empty(audio.size // n)
    t_all = time.perf_counter()
    for k in range(times.size):
        t = time.perf_counter()
        st.push(audio[k * n:(k + 1) * n])
        times[k] = time.perf_counter() - t
    total = time.perf_counter() - t_all
    p99 = float(np.percentile(times, 99))
    lat = m.latency(p99, hops)
    return {
        "hops_per_call": hops,
        "streaming_x_realtime": times.size * n / m.meta.features.sample_rate / total,
        "call_ms_p50": float(np.percentile(times, 50)) * 1e3, "call_ms_p99": p99 * 1e3,
        "call_ms_max": float(times.max()) * 1e3,
        "algorithmic_latency_ms": lat.total_s * 1e3,
        "latency_parts_ms": {"lookahead": lat.lookahead_s * 1e3, "call_audio": lat.step_s * 1e3,
                             "compute_p99": lat.compute_s * 1e3, "lead": -lat.lead_s * 1e3},
    }


def _in_subprocess(call: str) -> dict[str, Any]:
    code = f"import json; from animaface.controller.model import bench as b; print(json.dumps({call}))"
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=1800)
    if res.returncode != 0:
        lines = res.stderr.strip().splitlines()
        return {"error": lines[-1] if lines else f"exit {res.returncode}"}
    return json.loads(res.stdout.strip().splitlines()[-1])


def measure_paper(seconds: float) -> dict[str, Any]:
    """The blendshape paper's configuration with random weights (torch, one thread)."""
    from animaface.controller.model.train.bench_torch import measure_transformer

    out = measure_transformer(seconds)
    out["peak_rss_mb"] = peak_rss_mb()
    return out


def bench_infer(model: str | Path | None = None, seconds: float = 20.0, paper: bool = True,
                paper_seconds: float = 10.0) -> dict[str, Any]:
    """The benchmark report: the (default) model and, side by side, the blendshape paper's configuration."""
    if not seconds > 0:
        raise AnimafaceError("--seconds must be positive")
    if model is not None and not Path(model).is_file():
        raise AnimafaceError(f"{model}: model file not found")
    report: dict[str, Any] = {"threads": 1, "machine_note": "one CPU thread; features included in every figure"}
    report["model"] = _in_subprocess(f"b.measure_onnx({str(model) if model else None!r}, {seconds!r})")
    if paper:
        report["paper_transformer"] = _in_subprocess(f"b.measure_paper({min(seconds, paper_seconds)!r})")
    return report
