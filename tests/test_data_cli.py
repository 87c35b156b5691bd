"""The data CLI pieces (as the main CLI registers them): say, data synth/voices/info/align/import, bench data."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf
import typer
from typer.testing import CliRunner

from animaface.controller.data.bench import alignment_speed, corpus_speed, engine_speed
from animaface.controller.data.cli import bench_data, data_app, say
from animaface.controller.data.engines import EngineError, Engines
from animaface.controller.errors import AnimafaceError
from animaface.controller.trackio import read_track, write_track

DATA = Path(__file__).parent / "data"


@pytest.fixture(scope="module")
def cli() -> typer.Typer:
    app = typer.Typer()
    app.add_typer(data_app, name="data")
    app.command("say")(say)
    bench = typer.Typer()
    bench.command("data")(bench_data)
    app.add_typer(bench, name="bench")
    return app


@pytest.fixture(scope="module")
def runner() -> CliRunner:
    return CliRunner()


def test_say_closes_on_papa_and_rounds_on_who_in_the_sim(cli: typer.Typer, runner: CliRunner, tmp_path: Path) -> None:
    from animaface.controller.profile import load_profile
    from animaface.controller.playback import plan_commands
    from animaface.sim.session import Recording, drive
    from animaface.sim.simbus import SimBus

    wav, csv = tmp_path / "s.wav", tmp_path / "s.csv"
    res = runner.invoke(cli, ["say", "Papa, who?", "--out", str(wav), "--out-track", str(csv)])
    assert res.exit_code == 0, res.output
    audio, rate = sf.read(wav)
    assert rate == 16000 and audio.ndim == 1
    track = read_track(csv)
    assert track.n_frames == int(round(audio.size / rate * 100)) + 1
    phones = res.output.split("phones:")[1].split()
    profile = load_profile("sim")
    rec = Recording()
    with SimBus(profile) as bus:
        for _ in drive(bus, plan_commands(track, profile), np.array([]), None, rec):
            pass
    times, aperture = np.array(rec.times), np.array(rec.aperture_mm)
    from animaface.controller.data.engines import default_voice
    from animaface.controller.data.teacher import teacher_track
    engines = Engines()
    syn = engines.synthesize("Papa, who?", default_voice(engines))
    assert [s.phone for s in syn.segments] == phones
    assert teacher_track(syn.segments, syn.duration).n_frames == track.n_frames
    for s in syn.segments:
        i = int(np.argmin(np.abs(times - s.centre)))
        if s.phone == "P":
            assert aperture[i] <= 0.5, f"/p/ at {s.centre:.2f} s: lips {aperture[i]:.1f} mm apart"
        if s.phone == "AA":
            assert aperture[i] >= 5.0
        if s.phone == "UW":
            assert track.channel("mouthPucker")[int(round(s.centre * 100))] >= 0.6


def test_say_with_voice_rate_and_json(cli: typer.Typer, runner: CliRunner, tmp_path: Path) -> None:
    res = runner.invoke(cli, ["say", "Hello there.", "--voice", "espeak:en-us+f2", "--speed", "1.3", "--pitch", "2",
                              "--out", str(tmp_path / "a.wav"), "--out-track", str(tmp_path / "a.json")])
    assert res.exit_code == 0, res.output
    assert read_track(tmp_path / "a.json").n_frames > 50


@pytest.mark.parametrize(("args", "match"), [
    (["--voice", "espeak:en-us+nobody"], "unknown voice"),
    (["--voice", "mbrola"], "ENGINE:NAME"),
    (["--speed", "9"], "--speed 9: give 0.3..3"),
])
def test_say_errors_are_one_line(cli: typer.Typer, runner: CliRunner, tmp_path: Path, args: list[str], match: str) -> None:
    res = runner.invoke(cli, ["say", "Hi.", "--out", str(tmp_path / "a.wav"), "--out-track", str(tmp_path / "a.csv"), *args])
    assert isinstance(res.exception, AnimafaceError), res.output
    assert match in str(res.exception) and "\n" not in str(res.exception)


def test_data_synth_info_and_voices(cli: typer.Typer, runner: CliRunner, tmp_path: Path) -> None:
    out = tmp_path / "corpus"
    res = runner.invoke(cli, ["data", "synth", "--hours", "0.003", "--out", str(out), "--engines", "espeak", "--seed", "2"])
    assert res.exit_code == 0, res.output
    assert "wrote" in res.output
    res = runner.invoke(cli, ["data", "info", str(out)])
    info = json.loads(res.stdout)
    assert info["kind"] == "synthetic" and info["engines"] == ["espeak"] and info["utterances"] >= 2
    res = runner.invoke(cli, ["data", "voices", "--engine", "espeak"])
    assert res.exit_code == 0 and "espeak:en-us+m3" in res.stdout
    res = runner.invoke(cli, ["data", "synth", "--hours", "0.003", "--out", str(out), "--engines", "nope"])
    assert isinstance(res.exception, EngineError)


def test_data_align_and_import(cli: typer.Typer, runner: CliRunner, tmp_path: Path) -> None:
    src = tmp_path / "rec"
    src.mkdir()
    shutil.copy(DATA / "arctic_a0007.wav", src)
    shutil.copy(DATA / "arctic_a0007.txt", src)
    res = runner.invoke(cli, ["data", "align", str(src)])
    assert res.exit_code == 0, res.output
    track = read_track(src / "aligned" / "tracks" / "arctic_a0007.csv")
    write_track(track, tmp_path / "take.csv", "livelink", fps=60.0)
    res = runner.invoke(cli, ["data", "import", str(tmp_path / "take.csv"), "--audio", str(src / "arctic_a0007.wav"),
                              "--out", str(tmp_path / "imp"), "--swap-mouth-lr"])
    assert res.exit_code == 0, res.output
    assert (tmp_path / "imp" / "manifest.jsonl").exists()


def test_data_real_collects_the_recordings_with_transcripts(tmp_path: Path) -> None:
    """scripts/setup.sh installs codec2-examples, so all four are there (16 kHz, padded with
    silence, with text and a speaker each); Allison's prompts are left out here (the slow test)."""
    from animaface.controller.data.realspeech import CODEC2, PAD_S, gather

    got = gather(tmp_path / "real", asterisk_root=tmp_path / "none")
    names = sorted(r.name for r in got)
    assert names == sorted(["arctic_a0007", "harvard_list1", "hts1a", "cross"]), f"is {CODEC2} installed? {names}"
    speakers = dict(line.split("\t") for line in (tmp_path / "real" / "speakers.tsv").read_text().splitlines())
    assert speakers == {"arctic_a0007": "arctic:bdl", "harvard_list1": "codec2:harvard", "hts1a": "codec2:hts1a",
                        "cross": "codec2:cross"}
    for name in names:
        x, rate = sf.read(tmp_path / "real" / f"{name}.wav")
        assert rate == 16000 and not np.any(x[: int(PAD_S * rate)]) and np.any(x)  # silence, then speech
        assert (tmp_path / "real" / f"{name}.txt").read_text().strip()
    # without the Debian packages only the shipped sample remains, and the others say how to get them
    bare = gather(tmp_path / "bare", codec2_root=tmp_path / "none", asterisk_root=tmp_path / "none")
    assert [r.name for r in bare] == ["arctic_a0007"]


@pytest.mark.slow
def test_data_real_command_brings_allisons_prompts(cli: typer.Typer, runner: CliRunner, tmp_path: Path) -> None:
    res = runner.invoke(cli, ["data", "real", "--out", str(tmp_path / "real")])
    assert res.exit_code == 0, res.output
    names = [p.stem for p in (tmp_path / "real").glob("*.wav")]
    assert sum(n.startswith("allison_") for n in names) >= 250, "is asterisk-core-sounds-en-g722 installed?"


def test_bench_functions_report_speeds() -> None:
    engines = Engines()
    speeds = engine_speed(engines, repeats=1)
    assert set(speeds) == set(engines.available())
    assert all(float(v["x_real_time"]) > 1 for v in speeds.values())
    corpus = corpus_speed(minutes=0.1)
    assert corpus["audio_hours_per_wall_hour_per_worker"] > 1
    assert alignment_speed(1)["x_real_time"] > 1
