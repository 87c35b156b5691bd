"""Benchmarks of the controller's own work, returned as plain dicts for `animaface bench` to print."""

from __future__ import annotations

import time

import numpy as np

from animaface.controller.profile import load_profile, shipped_profiles
from animaface.controller.retarget import Retargeter
from animaface.controller.safety import SafetyLimiter


def retarget_cost(seconds: float = 1.0) -> dict[str, dict[str, float]]:
    """Per shipped profile: microseconds to map one 52-channel frame and pass it through the limiter.

    This is the per-cycle cost of the live path (one frame at a time), not the batched offline
    path, because a 100 Hz loop pays it every cycle.
    """
    rng = np.random.default_rng(0)
    frames = rng.random((256, 52))
    out: dict[str, dict[str, float]] = {}
    for name in sorted(shipped_profiles()):
        profile = load_profile(name)
        rt = Retargeter(profile)
        lim = SafetyLimiter(profile, profile.control_period_s)
        n = 0
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            lim.step(rt.angles(frames[n % 256])[0])
            n += 1
        elapsed = time.perf_counter() - t0
        out[name] = {"servos": len(profile.servos), "us_per_frame": elapsed / n * 1e6, "frames": n}
    return out


def _peak_rss_mb(cmd: list[str]) -> tuple[float, float, int]:
    """Run a command to its end: (its peak resident memory in MB, wall seconds, exit status)."""
    import os
    import subprocess

    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        err = proc.stderr.read().decode(errors="replace") if proc.stderr else ""
        raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}): {err.strip()[-400:]}")
    return usage.ru_maxrss / 1024.0, wall, proc.returncode


def _long_recording(path: "Path", hours: float) -> float:
    """A WAV of the shipped real recording, over and over with short pauses, written block by block."""
    import soundfile as sf

    from animaface.controller.audio import SAMPLE_RATE, load_audio
    from animaface.controller.samples import arctic_a0007

    speech = load_audio(arctic_a0007())
    block = np.concatenate([speech, np.zeros(SAMPLE_RATE // 2, np.float32)])
    total = int(hours * 3600 * SAMPLE_RATE)
    with sf.SoundFile(str(path), "w", SAMPLE_RATE, 1, "PCM_16") as f:
        written = 0
        while written < total:
            n = min(block.size, total - written)
            f.write(block[:n])
            written += n
    return written / SAMPLE_RATE


def _big_track(path: "Path", megabytes: float) -> int:
    """A time-column CSV of all 52 ARKit channels at 60 fps, about `megabytes` MB, row by row."""
    import csv

    from animaface.controller.arkit import ARKIT_NAMES

    rng = np.random.default_rng(0)
    rows = 0
    with path.open("w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(["time", *ARKIT_NAMES])
        while f.tell() < megabytes * 1e6:
            block = rng.random((600, 52))
            for r in block:
                w.writerow([f"{rows / 60:.6f}", *(f"{v:.6f}" for v in r)])
                rows += 1
    return rows


def memory(hours: float = 2.0, track_mb: float = 100.0) -> dict[str, dict[str, float]]:
    """Peak resident memory of `animaface infer` on `hours` of speech and of `animaface retarget` and
    `animaface track convert` on a `track_mb` MB track, each in its own process (as a user runs them)."""
    import sys
    import tempfile
    from pathlib import Path

    cli = [sys.executable, "-m", "animaface.sim"]
    out: dict[str, dict[str, float]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        seconds = _long_recording(d / "speech.wav", hours)
        rss, wall, _ = _peak_rss_mb([*cli, "infer", str(d / "speech.wav"), "--out", str(d / "speech.csv")])
        out["infer"] = {"audio_s": seconds, "peak_rss_mb": rss, "wall_s": wall}
        rss, wall, _ = _peak_rss_mb([*cli, "infer", str(d / "speech.wav"), "--out", str(d / "live.csv"),
                                     "--format", "livelink"])
        out["infer_livelink"] = {"audio_s": seconds, "peak_rss_mb": rss, "wall_s": wall}
        (d / "speech.wav").unlink()
        rows = _big_track(d / "take.csv", track_mb)
        size = (d / "take.csv").stat().st_size / 1e6
        rss, wall, _ = _peak_rss_mb([*cli, "retarget", str(d / "take.csv"), "--head", "sim", "--out", str(d / "servos.csv")])
        out["retarget"] = {"track_mb": size, "frames": rows, "peak_rss_mb": rss, "wall_s": wall}
        rss, wall, _ = _peak_rss_mb([*cli, "track", "convert", str(d / "take.csv"), str(d / "take.json"), "--to", "json"])
        out["track_convert_json"] = {"track_mb": size, "frames": rows, "peak_rss_mb": rss, "wall_s": wall}
        rss, wall, _ = _peak_rss_mb([*cli, "track", "convert", str(d / "take.json"), str(d / "take_ll.csv"),
                                     "--to", "livelink"])
        out["track_convert_from_json_to_livelink"] = {"track_mb": (d / "take.json").stat().st_size / 1e6,
                                                      "frames": rows, "peak_rss_mb": rss, "wall_s": wall}
    return out
