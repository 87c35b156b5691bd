"""The command line as a user meets it: real subprocesses, one-line errors, files written."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from animaface.controller.trackio import write_track
from animaface.controller.track import Track


def animaface(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "animaface.sim", *args],
                          capture_output=True, text=True, timeout=120)


def test_retarget_writes_servo_csv(tmp_path: Path, small_track: Track) -> None:
    track = tmp_path / "track.csv"
    write_track(small_track, track)
    out = tmp_path / "servos.csv"
    res = animaface("retarget", str(track), "--head", "feetech_sts3215", "--out", str(out))
    assert res.returncode == 0, res.stderr
    rows = np.loadtxt(out, delimiter=",", skiprows=1)
    header = out.read_text().splitlines()[0].split(",")
    assert header == ["time", "jaw", "lip_upper", "lip_lower", "corner_left", "corner_right", "cheek_left", "cheek_right"]
    assert rows[0, 0] < 0  # compensation starts early
    assert np.ptp(rows[:, 1]) > 10  # the jaw moves


@pytest.mark.parametrize(
    "args,expect",
    [
        (["retarget", "missing.csv", "--out", "x.csv"], "missing.csv: track file not found"),
        (["retarget", "{track}", "--head", "nohead", "--out", "x.csv"], "'nohead' is neither a head profile file nor a shipped profile"),
        (["head", "check", "{bad}"], "servos[0] (jaw): min_deg"),
        (["track", "convert", "{track}", "x.json", "--to", "xml"], "--to 'xml': use one of csv, livelink, json"),
        (["calibrate", "range", "--head", "dynamixel_xl330"], "a shipped head cannot be calibrated in place"),
    ],
)
def test_user_mistakes_get_one_line_and_exit_2(tmp_path: Path, small_track: Track, args: list[str], expect: str) -> None:
    track = tmp_path / "track.csv"
    write_track(small_track, track)
    bad = tmp_path / "bad.yaml"
    bad.write_text((Path(__file__).parents[1] / "controller/heads/sim.yaml").read_text().replace("min_deg: -2", "min_deg: 40", 1))
    res = subprocess.run([sys.executable, "-m", "animaface.sim", *[a.format(track=track, bad=bad) for a in args]],
                         capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert res.returncode == 2
    assert "Traceback" not in res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ")
    assert expect in lines[0]


def test_track_convert_to_livelink(tmp_path: Path, small_track: Track) -> None:
    src = tmp_path / "t.csv"
    write_track(small_track, src)
    dst = tmp_path / "ll.csv"
    res = animaface("track", "convert", str(src), str(dst), "--to", "livelink", "--fps", "30")
    assert res.returncode == 0, res.stderr
    assert dst.read_text().startswith("Timecode,BlendShapeCount,EyeBlinkLeft")


def test_runtime_path_never_imports_torch(tmp_path: Path, small_track: Track) -> None:
    """Playback into the sim (retarget, SimBus, the CLI module) must run without torch."""
    code = (
        "import sys\n"
        "from animaface.controller import cli, playback, retarget, trackio\n"
        "from animaface.controller.profile import load_profile\n"
        "from animaface.controller.sample import synthesize_track\n"
        "from animaface.sim.session import run_sim\n"
        "run_sim(synthesize_track(), load_profile('sim'), None)\n"
        "bad = sorted(m for m in sys.modules if m == 'torch' or m.startswith('torch.'))\n"
        "assert not bad, bad\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr


def test_one_command_apps_hold_the_whole_apps_command() -> None:
    """A command line that runs `infer` (or another of SOLO_COMMANDS) gets an app of its module's commands
    alone, for start-up: the command must be the very one the whole app has, with the same help."""
    from typer.testing import CliRunner

    from animaface.sim.cli import SOLO_COMMANDS, build_app, command_named

    whole = {c.name: c.callback for c in build_app().registered_commands}
    runner = CliRunner()
    for name, module in SOLO_COMMANDS.items():
        assert whole[name].__module__ == module, f"{name} is defined in {whole[name].__module__}, not {module}"
        solo = {c.name: c.callback for c in build_app(name).registered_commands}
        assert solo[name] is whole[name]
        assert runner.invoke(build_app(name), [name, "--help"]).output == \
            runner.invoke(build_app(), [name, "--help"]).output
    assert command_named(["-v", "infer", "x.wav"]) == "infer"
    assert command_named(["--help"]) == "--help" and command_named([]) is None


TELL_LINES = ["wrote y.csv (csv, 710 frames at 100 fps, offline, model default.onnx)", "sound: null at 16000 Hz",
              "x" * 300 + " end", "wrote [x].csv", "a\tb", "at 1:02:03", "done :thumbs_up: ok", "≤ 0.5 s, 3 °/s",
              "  spaced  ", ""]


@pytest.mark.parametrize("env", [{}, {"FORCE_COLOR": "1"}, {"TTY_COMPATIBLE": "1"}])
def test_tell_prints_what_rich_prints(env: dict[str, str]) -> None:
    """`tell` writes a line exactly as rich's console would, and imports no rich for a plain line on a pipe;
    `stderr_is_terminal` answers as rich does."""
    code = ("import json, sys\n"
            "from animaface.controller.cli import err_console, stderr_is_terminal, tell\n"
            "tell(sys.argv[1])\n"
            "plain = 'rich.console' not in sys.modules\n"
            "tell('\\0')\n"
            "err_console().print(sys.argv[1])\n"
            "print(json.dumps([plain, stderr_is_terminal(), err_console().is_terminal]))\n")
    for line in TELL_LINES:
        res = subprocess.run([sys.executable, "-c", code, line], capture_output=True, text=True, timeout=120,
                             env={k: v for k, v in {**os.environ, **env}.items()
                                  if k not in ("FORCE_COLOR", "TTY_COMPATIBLE") or k in env})
        assert res.returncode == 0, res.stderr
        ours, _, rich = res.stderr.partition("\0\n")
        assert ours == rich, (line, env)
        plain, terminal, rich_says = json.loads(res.stdout)
        assert terminal == rich_says
        assert plain == (not env and "[" not in line and line.count(":") < 2 and line.isprintable()), (line, env)


def test_the_entry_point_exits_as_python_would(tmp_path: Path) -> None:
    """`main` ends the process without the interpreter's teardown, but with its status, Python's and C's
    output flushed, atexit handlers run, and (where a thread still runs) the ordinary exit that waits for it."""
    code = ("import atexit, sys, threading, time\n"
            "import animaface.sim.cli as cli\n"
            "atexit.register(lambda: open(sys.argv[1], 'a').write('atexit '))\n"
            "if sys.argv[2] == 'thread':\n"
            "    threading.Thread(target=lambda: (time.sleep(0.3), open(sys.argv[1], 'a').write('thread '))).start()\n"
            "print('unflushed', end='')\n"
            "def command():\n"
            "    import ctypes\n"
            "    ctypes.CDLL(None).printf(b'from C')\n"
            "    sys.exit(3)\n"
            "cli.build_app = lambda *args: command\n"
            "cli.main()\n")
    outputs = {}
    for case in ("alone", "thread"):
        mark = tmp_path / case
        res = subprocess.run([sys.executable, "-c", code, str(mark), case], capture_output=True, text=True, timeout=120,
                             env={k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"})  # buffers to flush
        assert res.returncode == 3, res.stderr
        outputs[case] = res.stdout
        assert mark.read_text() == ("atexit " if case == "alone" else "thread atexit ")
    assert outputs["alone"] == outputs["thread"]  # as the ordinary exit leaves it, C's output and Python's
    assert "unflushed" in outputs["alone"] and "from C" in outputs["alone"]
