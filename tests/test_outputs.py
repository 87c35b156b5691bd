"""Outputs are written whole or not at all: a full disk, a folder you cannot write, a folder given
as the file, an output that is an input, a stop mid-write — each a one-line error (exit 2, or the
signal's code), the previous file untouched and no temporary left behind."""

from __future__ import annotations

import resource
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from animaface.controller.files import check_output, output_file
from animaface.controller.errors import OutputError
from animaface.controller.samples import arctic_a0007
from animaface.sim.render import RenderError, check_mp4

CLI = [sys.executable, "-m", "animaface.sim"]
OLD = b"the previous output, which must survive\n"


def _run(*args: str, limit_bytes: int | None = None, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    """The command as a user runs it; `limit_bytes` caps the size of any file it writes (a full
    disk, as far as the command can tell: writes past it fail with EFBIG)."""
    def cap() -> None:
        if limit_bytes is not None:
            resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, limit_bytes))

    return subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=timeout, preexec_fn=cap)


def _one_line_error(res: subprocess.CompletedProcess[str], *expect: str) -> None:
    assert res.returncode == 2, res.stderr
    assert "Traceback" not in res.stderr, res.stderr
    lines = [ln for ln in res.stderr.strip().splitlines() if ln.startswith("error:")]
    assert len(lines) == 1, res.stderr
    for e in expect:
        assert e in lines[0], lines[0]


def _only(folder: Path, *names: str) -> None:
    assert sorted(p.name for p in folder.iterdir()) == sorted(names)  # nothing half-written beside them


@pytest.fixture()
def take(tmp_path: Path) -> Path:
    """A short track on disk."""
    from animaface.controller.sample import synthesize_track
    from animaface.controller.trackio import write_track

    path = tmp_path / "take.csv"
    write_track(synthesize_track(), path)
    return path


@pytest.mark.parametrize("command", ["retarget", "convert", "infer"])
def test_a_full_disk_leaves_the_previous_output(tmp_path: Path, take: Path, command: str) -> None:
    out = tmp_path / "out.csv"
    out.write_bytes(OLD)
    args = {"retarget": ["retarget", str(take), "--out", str(out)],
            "convert": ["track", "convert", str(take), str(out), "--to", "livelink"],
            "infer": ["infer", str(arctic_a0007()), "--out", str(out)]}[command]
    res = _run(*args, limit_bytes=20_000)
    _one_line_error(res, str(out), "cannot write")
    assert out.read_bytes() == OLD
    _only(tmp_path, "take.csv", "out.csv")


@pytest.mark.render
def test_sim_on_a_full_disk_is_an_error_and_leaves_the_previous_video(tmp_path: Path, take: Path) -> None:
    out = tmp_path / "face.mp4"
    out.write_bytes(OLD)
    res = _run("sim", "--track", str(take), "--out", str(out), "--width", "160", "--height", "120",
               limit_bytes=8_000)
    _one_line_error(res, str(out))
    assert "wrote" not in res.stdout + res.stderr
    assert out.read_bytes() == OLD
    _only(tmp_path, "take.csv", "face.mp4")


@pytest.mark.render
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=lambda s: s.name)
def test_sim_stopped_mid_render_leaves_the_previous_video(tmp_path: Path, sig: signal.Signals) -> None:
    from animaface.controller.sample import synthesize_track
    from animaface.controller.track import Track
    from animaface.controller.trackio import write_track

    short = synthesize_track()
    long = Track(short.times + 0.0, short.names, short.values)
    reps = [Track(long.times + k * (long.times[-1] + 0.01), long.names, long.values) for k in range(10)]
    from animaface.controller.trackio import concat

    take = tmp_path / "long.csv"
    write_track(concat(reps), take)
    out = tmp_path / "face.mp4"
    out.write_bytes(OLD)
    proc = subprocess.Popen([*CLI, "sim", "--track", str(take), "--out", str(out), "--width", "160",
                             "--height", "120"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while not any(p.name.startswith(".face-") for p in tmp_path.iterdir()):  # rendering has begun
            assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
            assert time.monotonic() < deadline, "the render never started"
            time.sleep(0.02)
        time.sleep(0.5)
        proc.send_signal(sig)
        code = proc.wait(timeout=60)
        assert code == 128 + sig, proc.stderr.read() if proc.stderr else ""
    finally:
        proc.kill()
    assert out.read_bytes() == OLD
    _only(tmp_path, "long.csv", "face.mp4")


def test_an_output_that_is_an_input_is_refused(tmp_path: Path, take: Path) -> None:
    wav = tmp_path / "speech.wav"
    shutil.copyfile(arctic_a0007(), wav)
    before = wav.read_bytes()
    _one_line_error(_run("infer", str(wav), "--out", str(wav)), str(wav), "also an input")
    assert wav.read_bytes() == before
    _one_line_error(_run("track", "convert", str(take), str(take)), "also an input")
    _one_line_error(_run("retarget", str(take), "--out", str(take)), "also an input")
    _one_line_error(_run("sim", "--track", str(take), "--audio", str(wav), "--out", str(wav)), "also an input")
    assert wav.read_bytes() == before


def test_a_folder_or_an_unwritable_place_is_a_one_line_error(tmp_path: Path, take: Path) -> None:
    folder = tmp_path / "a_folder"
    folder.mkdir()
    _one_line_error(_run("retarget", str(take), "--out", str(folder)), "is a folder")
    _one_line_error(_run("track", "convert", str(take), "/sys/animaface-test.csv"), "permission denied")


def test_emulate_never_replaces_a_file_it_did_not_make(tmp_path: Path) -> None:
    precious = tmp_path / "notes.txt"
    precious.write_bytes(OLD)
    _one_line_error(_run("emulate", "dynamixel", "--ids", "1", "--link", str(precious), timeout=60),
                    str(precious), "not an emulator's link")
    assert precious.read_bytes() == OLD


def test_output_file_renames_only_what_is_complete_and_checked(tmp_path: Path) -> None:
    target = tmp_path / "x.mp4"
    target.write_bytes(OLD)
    with pytest.raises(RenderError, match="incomplete MP4"):
        with output_file(target, check=check_mp4) as tmp:
            tmp.write_bytes(b"\x00\x00\x00\x18ftypisom" + bytes(12) + b"\x00\x00\x00\x10mdat")  # no moov
    assert target.read_bytes() == OLD
    with pytest.raises(KeyboardInterrupt):
        with output_file(target) as tmp:
            tmp.write_bytes(b"half")
            raise KeyboardInterrupt
    assert target.read_bytes() == OLD
    with output_file(target) as tmp:
        tmp.write_bytes(b"new")
    assert target.read_bytes() == b"new"
    _only(tmp_path, "x.mp4")
    with pytest.raises(OutputError, match="also an input"):
        check_output(target, inputs=[tmp_path / "." / "x.mp4"])
