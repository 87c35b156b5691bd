"""`animaface play` / `bake`: show scripts, baking and its cache, plans, sync on the emulator linked
to the MuJoCo face through the real SDKs, stopping, a fault mid-show, and no sound card.

The sound goes through real PortAudio to ALSA's null device (tests/alsa.py); nothing is mocked.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import soundfile as sf

from animaface.controller.bake import Plan, PlanError, baked, bake, for_head, load_plan, save_plan
from animaface.controller.bus import open_bus
from animaface.controller.bus.base import BusReport
from animaface.controller.bus.tables import model as lookup_model
from animaface.controller.bus.units import AngleMap
from animaface.controller.errors import AnimafaceError
from animaface.controller.player import Cycle, PlayResult, play_plan
from animaface.controller.profile import HeadProfile, dump_profile, load_profile, parse_profile
from animaface.controller.sample import demo_sample
from animaface.controller.samples import arctic_a0007
from animaface.controller.show import ShowError, load_show, parse_show
from animaface.controller.stopping import driving
from animaface.controller.track import Track
from animaface.controller.trackio import write_track
from animaface.sim.emulator import EmulatedServo, Emulator
from animaface.sim.facelink import FaceLink
from animaface.sim.play_bench import JawRecorder
from alsa import NULL, alsa_config, use
from conftest import generous

pytestmark = pytest.mark.emulated  # in-process emulators answer against the wall clock: `make test` runs these apart

SCRIPT = """\
head: dynamixel_xl330
defaults:
  voice: espeak:en-us
cues:
  - name: welcome
    say: "Hello there."
  - pause: 0.5
  - name: recording
    audio: excerpt.wav
    gain_db: -3
  - track: take.csv
    audio: take.wav
  - name: finale
    start: 5.0
    say: "Goodbye."
"""


@pytest.fixture(scope="module")
def show_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("show")
    sound, rate, track = demo_sample()
    keep = track.times <= 1.2
    write_track(Track(track.times[keep], track.names, track.values[keep]), d / "take.csv")
    sf.write(d / "take.wav", sound[: int(1.2 * rate)], rate)
    x, arctic_rate = sf.read(arctic_a0007())
    sf.write(d / "arctic.wav", x, arctic_rate)
    sf.write(d / "excerpt.wav", x[int(0.2 * arctic_rate):int(2.0 * arctic_rate)], arctic_rate)  # "and you always want" 
    (d / "show.yaml").write_text(SCRIPT, encoding="utf-8")
    return d


@pytest.fixture(scope="module")
def head() -> HeadProfile:
    return load_profile("dynamixel_xl330")


@pytest.fixture(scope="module")
def plan(show_dir: Path, head: HeadProfile):  # noqa: ANN201
    return bake(load_show(show_dir / "show.yaml"), head)


@pytest.fixture(scope="module")
def alsa(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    """ALSA's null device as the sound output, in this process and for subprocesses."""
    env = alsa_config(tmp_path_factory.mktemp("alsa"))
    use(env)
    return env


# --- show scripts ------------------------------------------------------------------------------------

@pytest.mark.parametrize("text, expected", [
    ("cues:\n  - say: hi\n  - sya: hello\n", "show.yaml:3: cue 2.sya: unknown field"),
    ("cues:\n  - say: hi\n    track: a.csv\n", "show.yaml:2: cue 1: a cue is one of"),
    ("cues:\n  - pause: -1\n", "show.yaml:2: cue 1.pause: Input should be greater than 0"),
    ("cues:\n  - voice: espeak:en\n", "show.yaml:2: cue 1: a cue needs one of"),
    ("cues: []\n", "show.yaml:1: cues: List should have at least 1 item"),
    ("cues:\n  - say: [unclosed\n", "show.yaml:3: not valid YAML"),
    ("- say: hi\n", "show.yaml: a show script is a YAML mapping"),
    ("defaults:\n  gain_db: 99\ncues:\n  - pause: 1\n", "show.yaml:2: defaults.gain_db: Input should be less than"),
    ("cues:\n  - audio: missing.wav\n", "cue 1: audio: "),
])
def test_script_mistakes_are_one_line_with_file_line_and_field(text: str, expected: str, tmp_path: Path) -> None:
    with pytest.raises(ShowError) as err:
        parse_show(text, "show.yaml", tmp_path / "show.yaml")
    assert expected in str(err.value)
    assert "\n" not in str(err.value)


def test_paths_are_relative_to_the_script(show_dir: Path) -> None:
    show = load_show(show_dir / "show.yaml")
    assert show.resolve("take.csv") == show_dir.resolve() / "take.csv"
    assert [c.kind for c in show.script.cues] == ["say", "pause", "audio", "track", "say"]


# --- baking ------------------------------------------------------------------------------------------

def test_bake_lays_the_cues_on_one_timeline(plan, head: HeadProfile) -> None:  # noqa: ANN001
    spans = plan.cues
    assert [c.kind for c in spans] == ["say", "pause", "audio", "track", "say"]
    for a, b in zip(spans, spans[1:-1]):
        assert b.start_s == pytest.approx(a.end_s)  # one after the other
    assert spans[1].end_s - spans[1].start_s == pytest.approx(0.5)
    assert spans[4].start_s == 5.0  # pinned
    assert spans[3].end_s < 5.0
    # the plan starts max L_i before the sound and holds every servo in its limits and speed
    lead = max(s.latency.total_s for s in head.servos)
    assert plan.t0_s == pytest.approx(-lead, abs=plan.period_s)
    assert plan.end_s >= plan.sound_s
    assert plan.commands.shape == (plan.times.size, len(head.servos))


def test_the_recording_is_placed_at_its_cue_with_its_gain(plan, show_dir: Path) -> None:  # noqa: ANN001
    rec = plan.cues[2]
    x, rate = sf.read(show_dir / "excerpt.wav", dtype="float32")
    assert plan.sound_rate == rate  # the highest rate among the cues (all 16 kHz here)
    at = int(round(rec.start_s * rate))
    got = plan.sound_float()[at:at + x.size]
    expected = x * 10 ** (-3 / 20)
    assert np.max(np.abs(got - expected)) < 2e-4  # 16-bit
    silence = plan.sound_float()[int(plan.cues[1].start_s * rate) + 10:int(plan.cues[1].end_s * rate) - 10]
    assert np.max(np.abs(silence)) < 1e-3


def test_the_mouth_moves_with_each_cue_and_rests_in_the_pause(plan, head: HeadProfile) -> None:  # noqa: ANN001
    jaw = plan.names.index("jaw")
    neutral = head.servo("jaw").neutral_deg
    t = plan.times
    for cue in plan.cues:
        inside = (t > cue.start_s + 0.1) & (t < cue.end_s - 0.1)
        spread = np.ptp(plan.intended[inside, jaw])
        if cue.kind == "pause":
            assert np.allclose(plan.intended[inside, jaw], neutral, atol=0.5)
        else:
            assert spread > 3.0, cue


def test_plan_file_round_trip_and_refusals(plan, head: HeadProfile, tmp_path: Path) -> None:  # noqa: ANN001
    path = save_plan(plan, tmp_path / "show.plan")
    back = load_plan(path)
    assert np.array_equal(back.commands, plan.commands) and np.array_equal(back.sound, plan.sound)
    assert back.cues == plan.cues and back.t0_s == plan.t0_s and back.head == plan.head
    # damaged: cut short
    (tmp_path / "cut.plan").write_bytes(path.read_bytes()[:5000])
    with pytest.raises(PlanError, match="not a whole animaface plan"):
        load_plan(tmp_path / "cut.plan")
    # edited: a command beyond the jaw's calibrated range is refused, never played
    bad = tmp_path / "bad.plan"
    with zipfile.ZipFile(path) as z, zipfile.ZipFile(bad, "w") as out:
        for item in z.namelist():
            data = z.read(item)
            if item == "commands.npy":
                import io

                arr = np.load(io.BytesIO(data))
                arr[100, 0] = head.servos[0].max_deg + 20
                buf = io.BytesIO()
                np.save(buf, arr)
                data = buf.getvalue()
            out.writestr(item, data)
    with pytest.raises(PlanError, match="calibrated range"):
        load_plan(bad)
    # another head with other limits: bake again
    data = head.model_dump(mode="json", exclude_none=True)
    data["servos"][0]["max_speed_dps"] /= 2
    other = parse_profile(data, "other")
    with pytest.raises(PlanError, match="bake the show again"):
        for_head(back, other, "show.plan")
    # the same head on another port is fine
    data = head.model_dump(mode="json", exclude_none=True)
    data["bus"]["port"] = "/dev/ttyACM3"
    assert for_head(back, parse_profile(data, "same"), "show.plan").head.bus.port == "/dev/ttyACM3"


@pytest.mark.parametrize("name", ["sim", "dynamixel_xl330", "feetech_sts3215", "pwm_mega"])
def test_a_plans_head_reads_as_safe_load_reads_it(name: str) -> None:
    """load_plan reads the head through libyaml (faster to the first sound): the same data as
    yaml.safe_load, and the same error for text libyaml refuses."""
    import yaml

    from animaface.controller.bake import _read_head

    text = dump_profile(load_profile(name))
    assert _read_head(text) == yaml.safe_load(text)
    errors = []
    for read in (_read_head, yaml.safe_load):
        with pytest.raises(yaml.YAMLError) as err:
            read(text + "\nservos: [unclosed\n")
        errors.append(str(err.value))
    assert errors[0] == errors[1]


def test_cache_serves_an_unchanged_show_and_notices_a_change(show_dir: Path, head: HeadProfile, tmp_path: Path,
                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ANIMAFACE_CACHE", str(tmp_path / "cache"))
    work = tmp_path / "show"
    work.mkdir()
    for f in show_dir.iterdir():
        (work / f.name).write_bytes(f.read_bytes())
    first, cached = baked(load_show(work / "show.yaml"), head)
    assert not cached
    second, cached = baked(load_show(work / "show.yaml"), head)
    assert cached and np.array_equal(first.commands, second.commands)
    x, rate = sf.read(work / "take.wav")
    sf.write(work / "take.wav", x * 0.5, rate)  # same name, other content
    third, cached = baked(load_show(work / "show.yaml"), head)
    assert not cached
    assert not np.array_equal(third.sound, first.sound)


def test_a_pinned_cue_before_the_previous_end_is_refused(tmp_path: Path, head: HeadProfile) -> None:
    (tmp_path / "show.yaml").write_text("cues:\n  - pause: 3\n  - start: 1\n    pause: 1\n", encoding="utf-8")
    with pytest.raises(ShowError, match=r"cue 2 is pinned at start: 1 s, but the cue before it ends at 3.00 s"):
        bake(load_show(tmp_path / "show.yaml"), head)


# --- playing on the emulator linked to the face --------------------------------------------------------

def _linked(profile: HeadProfile, protocol: str) -> tuple[Emulator, FaceLink]:
    face = FaceLink(profile)
    emu = Emulator(protocol, [EmulatedServo(lookup_model(s.model), s.id, baud=profile.bus.baud)  # type: ignore[arg-type]
                              for s in profile.servos])
    return emu, face


def _generous(profile: HeadProfile) -> HeadProfile:
    """Waits a loaded machine's in-process emulator keeps (up to 0.3 s; answers end them at once): with
    the profile's own (~40 ms), a thread starved that long on a busy machine looked like every servo
    unplugged, and a short cue went by with the mouth still."""
    return generous(profile)


def _torque(emu: Emulator, profile: HeadProfile) -> list[int]:
    return [emu.servo(s.id).get_register("torque_enable") for s in profile.servos]


def _play(emu: Emulator, link: Callable[[dict[int, int], float], dict[int, int]], rate_hz: float,
          head: HeadProfile, plan: Plan, **options: Any) -> tuple[PlayResult, BusReport, list[int]]:
    """`plan` through the real SDK onto `emu` (stepping `link`), held as `play` holds its bus; the result,
    the bus's report and every servo's torque after."""
    with emu:
        emu.link(link, rate_hz=rate_hz)
        bus = open_bus(head, emu.port)
        result = PlayResult()
        with driving(bus, connect=False):
            play_plan(plan, bus, result=result, **options)
        return result, bus.report(), _torque(emu, head)


@pytest.mark.slow
def test_the_jaw_follows_the_sound_on_the_emulator(show_dir: Path, alsa: dict[str, str]) -> None:
    """The recording's cue alone, played with sound through PortAudio: the face's jaw, put on the show
    clock by the sound card's timing, matches where the plan meant it to be when that sound is heard."""
    from animaface.controller.measure import xcorr_lag_s
    from animaface.controller.show import Cue, single_cue_show

    head = _generous(load_profile("dynamixel_xl330"))
    plan = bake(single_cue_show(Cue(audio=str(show_dir / "arctic.wav")), None), head)
    emu, face = _linked(head, "dynamixel")
    jaw = JawRecorder(face, head.servo("jaw").joint)
    due: list[tuple[float, float]] = []

    def on_cycle(c: Cycle) -> None:
        due.append((c.show_s, c.due_monotonic))

    result, _, _ = _play(emu, jaw, 500.0, head, plan, audio_device=NULL, on_cycle=on_cycle)
    assert result.sound is not None and result.sound["device"] == NULL
    d = np.array(due)
    rows = np.array(jaw.rows)
    show_t = np.interp(rows[:, 0], d[:, 1], d[:, 0])
    grid = np.arange(0.2, plan.sound_s - 0.2, 0.002)
    measured = np.interp(grid, show_t, rows[:, 1])
    ref = np.interp(grid, plan.times, plan.intended[:, plan.names.index("jaw")])
    lag_ms = xcorr_lag_s(ref, measured, 500.0, max_lag_s=0.2) * 1e3
    assert abs(lag_ms) < 40.0, lag_ms  # the benchmark measures it closely; here: no gross desync under load
    assert np.corrcoef(ref, measured)[0, 1] > 0.8
    assert result.loop_stats[0]["cycles"] > 0.5 * plan.times.size  # it played the show, whatever the load




def _play_proc(args: list[str], env: dict[str, str]) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "animaface.sim", "play", *args], env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_stop_signal_leaves_the_head_at_neutral_with_torque_off(sig: signal.Signals, plan, tmp_path: Path,  # noqa: ANN001
                                                                  alsa: dict[str, str]) -> None:
    head = _generous(load_profile("dynamixel_xl330"))  # the same motion, waits a loaded machine keeps
    (tmp_path / "head.yaml").write_text(dump_profile(head), encoding="utf-8")
    save_plan(plan, tmp_path / "show.plan")
    emu, face = _linked(head, "dynamixel")
    with emu:
        emu.link(face, rate_hz=200.0)
        proc = _play_proc([str(tmp_path / "show.plan"), "--head", str(tmp_path / "head.yaml"), "--port", emu.port,
                           "--report", str(tmp_path / "r.json")], alsa)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not any(_torque(emu, head)) and proc.poll() is None:
            time.sleep(0.05)
        assert any(_torque(emu, head)), f"play never turned the torque on: {proc.poll()} {proc.stderr.read() if proc.poll() is not None else ''}"  # type: ignore[union-attr]
        time.sleep(1.0)
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=60)
        torque = _torque(emu, head)
        goals = [emu.servo(s.id).get_register("goal_position") for s in head.servos]
        with face.lock:
            off = [abs(face.bus.face.joint_deg(s.joint) - s.neutral_deg) for s in head.servos]
    assert proc.returncode == 128 + sig, err
    assert torque == [0] * len(head.servos)
    assert goals == [AngleMap.for_servo(s, lookup_model(s.model)).to_ticks(s.neutral_deg) for s in head.servos]
    # the face went there (the driver waits up to its settle bound for 1.5°; a starved face link lags)
    assert max(off) < 3.0, off
    assert f"stopped ({sig.name})" in err
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["result"] == f"stopped ({sig.name})" and report["sound_closed_monotonic"]
    assert report["loops"] == 1 and report["cycles"] > 0  # a stopped show still reports what it played


@pytest.mark.slow
def test_a_servo_that_stops_answering_mid_show_does_not_stop_the_show(tmp_path: Path, alsa: dict[str, str],
                                                                      show_dir: Path) -> None:
    from animaface.controller.show import Cue, single_cue_show

    head = _generous(load_profile("dynamixel_xl330"))  # long waits: a probe never fits a cycle, it runs once a second
    plan = bake(single_cue_show(Cue(audio=str(show_dir / "arctic.wav")), None), head)
    emu, face = _linked(head, "dynamixel")
    lip = head.servo("lip_lower").id
    seen: list[Cycle] = []
    answering_again = []  # the cycle from which the servo answers again

    def on_cycle(c: Cycle) -> None:  # by show time: a loaded machine plays fewer cycles, not less show
        seen.append(c)
        if len(seen) > 1 and seen[-2].show_s < 0.6 <= c.show_s:
            emu.set_silent(lip)
            emu.raise_alarm(head.servo("jaw").id, "overload")
        if not answering_again and c.show_s >= 1.6:
            emu.set_silent(lip, False)
            answering_again.append(len(seen))

    result, report, _ = _play(emu, face, 200.0, head, plan, audio_device=NULL, on_cycle=on_cycle)
    assert result.sound is not None  # the sound went on
    assert plan.sound_s > 2.8 and answering_again
    faulted = [c for c in seen if c.state.get("lip_lower") is not None and c.state["lip_lower"].faulted]
    assert faulted, "the silent servo was never reported"
    back = [c for c in seen[answering_again[0]:] if not c.state["lip_lower"].faulted]
    assert back, "the servo was never picked up again"  # recovered before the end
    assert seen[-1].show_s > plan.sound_s - 0.5  # played to the end
    assert report.stats["timeouts"] > 0
    lines = result.fault_lines()
    assert any(ln.startswith("servo 'lip_lower' did not answer in") for ln in lines), lines
    assert any("servo 'jaw' raised" in ln and "overload" in ln for ln in lines), lines


@pytest.mark.slow
def test_the_whole_show_plays_on_a_feetech_head(show_dir: Path, alsa: dict[str, str]) -> None:
    head = _generous(load_profile("feetech_sts3215"))
    plan = bake(load_show(show_dir / "show.yaml"), head)  # the script says dynamixel_xl330: baked for this one
    emu, face = _linked(head, "feetech")
    jaw: list[tuple[float, float, float, bool]] = []

    def on_cycle(c: Cycle) -> None:
        with face.lock:
            jaw.append((c.show_s, time.monotonic(), face.bus.face.joint_deg(head.servo("jaw").joint),
                        any(s.faulted for s in c.state.values())))

    result, _, torque = _play(emu, face, 200.0, head, plan, audio_device=NULL, on_cycle=on_cycle)
    assert result.sound is not None and result.sound["underflows"] == 0
    t, when, a, faulted = np.array(jaw).T
    stalls = [(t[i], t[i + 1]) for i in np.flatnonzero(np.diff(when) > 0.1)]  # the loop held up (show time)
    excused = []
    for cue in plan.cues:  # the jaw moved in every cue with a mouth, and rested in the pause
        inside = (t > cue.start_s + 0.1) & (t < cue.end_s - 0.1)
        if cue.kind == "pause":  # still for 0.15 s in it (a held-up loop lets the jaw close late)
            ok = any(np.ptp(a[inside & (t >= t0) & (t <= t0 + 0.15)]) < 1.0
                     for t0 in t[inside & (t <= cue.end_s - 0.25)])
        else:
            ok = inside.any() and np.ptp(a[inside]) > 3.0
        if not ok:  # only where this machine demonstrably held the show up: the loop or the servos' answers
            held_up = faulted[(t > cue.start_s) & (t < cue.end_s)].any() or any(
                t0 < cue.end_s and t1 > cue.start_s for t0, t1 in stalls)
            assert held_up, (cue, stalls)
            excused.append(cue.label)
    assert len(excused) <= 1, (excused, stalls)  # a stall costs a cue at most, never the show
    assert t[-1] >= plan.sound_s
    assert torque == [0] * len(head.servos)


@pytest.mark.slow
def test_a_take_loops_on_a_feetech_head_without_sound(show_dir: Path) -> None:
    from animaface.controller.show import Cue, single_cue_show

    head = _generous(load_profile("feetech_sts3215"))
    plan = bake(single_cue_show(Cue(track=str(show_dir / "take.csv")), None), head)
    emu, face = _linked(head, "feetech")
    peak = []

    def on_cycle(c: Cycle) -> None:
        with face.lock:
            peak.append(face.bus.face.joint_deg(head.servo("jaw").joint))

    result, _, torque = _play(emu, face, 200.0, head, plan, audio=False, loops=2, on_cycle=on_cycle)
    assert result.loops == 2 and result.sound is None
    assert np.ptp(peak) > 5.0  # the jaw moved
    assert torque == [0] * len(head.servos)  # driving() released it


# --- the command line -----------------------------------------------------------------------------------

def _cli(*args: str, env: dict[str, str] | None = None, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "animaface.sim", *args], capture_output=True, text=True,
                          env=env, timeout=timeout)


def test_no_sound_card_names_the_fix(plan, tmp_path: Path) -> None:  # noqa: ANN001
    env = {k: v for k, v in os.environ.items() if k != "ALSA_CONFIG_PATH"}
    from animaface.controller.sound import devices

    save_plan(plan, tmp_path / "show.plan")
    probe = subprocess.run([sys.executable, "-c", "from animaface.controller.sound import devices; print(len(devices()))"],
                           capture_output=True, text=True, env=env)
    if probe.stdout.strip() != "0":
        pytest.skip("this machine has a sound card")
    del devices
    res = _cli("play", str(tmp_path / "show.plan"), "--port", "/dev/null", env=env)
    assert res.returncode == 2
    assert "no sound output device" in res.stderr and "--no-audio" in res.stderr and "--audio-device" in res.stderr
    assert "Traceback" not in res.stderr


def test_cli_mistakes(plan, tmp_path: Path, alsa: dict[str, str]) -> None:  # noqa: ANN001
    save_plan(plan, tmp_path / "show.plan")
    cases = [
        (("play",), "give something to play"),
        (("play", str(tmp_path / "show.plan"), "--audio-device", "no such card"), "--audio-device 'no such card'"),
        (("play", str(tmp_path / "show.plan"), "--head", "sim"), "bake the show again"),
        (("play", "--say", "hi", "--head", "sim"), "--render show.mp4"),
        (("play", "--say", "hi", str(tmp_path / "show.plan")), "a baked plan holds its sound"),
        (("bake", str(tmp_path / "show.plan"), "--out", str(tmp_path / "x.plan")), "bake takes a show script"),
        (("bake", str(tmp_path / "nope.yaml"), "--out", str(tmp_path / "x.txt")), "ends in .plan"),
    ]
    for args, expected in cases:
        res = _cli(*args, env=alsa)
        assert res.returncode == 2, (args, res.stderr)
        assert expected in res.stderr, (args, res.stderr)
        assert "Traceback" not in res.stderr


@pytest.mark.slow
def test_the_show_script_plays_through_the_cli_on_the_dynamixel_emulator(show_dir: Path, tmp_path: Path,
                                                                         alsa: dict[str, str]) -> None:
    head = _generous(load_profile("dynamixel_xl330"))  # the script's head, with waits a loaded machine keeps
    (tmp_path / "head.yaml").write_text(dump_profile(head), encoding="utf-8")
    emu, face = _linked(head, "dynamixel")
    env = dict(alsa, ANIMAFACE_CACHE=str(tmp_path / "cache"))
    with emu:
        emu.link(face, rate_hz=200.0)
        res = _cli("play", str(show_dir / "show.yaml"), "--head", str(tmp_path / "head.yaml"), "--port", emu.port,
                   "--report", str(tmp_path / "r.json"), env=env)
        torque = _torque(emu, head)
    assert res.returncode == 0, res.stderr
    assert "baked: 5 cue(s)" in res.stderr and "play done: 1 loop(s)" in res.stderr
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["result"] == "done" and report["sound"]["device"] == NULL
    assert report["cycles"] > 0.5 * load_plan(next((tmp_path / "cache" / "plans").glob("*.plan"))).times.size
    assert torque == [0] * len(head.servos)


def test_audio_devices_lists_the_null_output(alsa: dict[str, str]) -> None:
    res = _cli("audio", "devices", "--json", env=alsa)
    assert res.returncode == 0, res.stderr
    names = [d["name"] for d in json.loads(res.stdout)]
    assert NULL in names


@pytest.mark.slow
@pytest.mark.render
def test_bake_then_render_the_show_to_mp4(show_dir: Path, tmp_path: Path, alsa: dict[str, str]) -> None:
    import imageio_ffmpeg

    env = dict(alsa, ANIMAFACE_CACHE=str(tmp_path / "cache"))
    res = _cli("bake", str(show_dir / "show.yaml"), "--out", str(tmp_path / "show.plan"), env=env)
    assert res.returncode == 0, res.stderr
    assert "5 cues" in res.stderr
    res = _cli("play", str(tmp_path / "show.plan"), "--render", str(tmp_path / "show.mp4"), "--width", "160",
               "--height", "120", env=env, timeout=600)
    assert res.returncode == 0, res.stderr
    probe = subprocess.run([imageio_ffmpeg.get_ffmpeg_exe(), "-hide_banner", "-i", str(tmp_path / "show.mp4")],
                           capture_output=True, text=True)
    assert "Video:" in probe.stderr and "Audio:" in probe.stderr
    duration = [ln for ln in probe.stderr.splitlines() if "Duration:" in ln][0]
    h, m, s = duration.split("Duration:")[1].split(",")[0].strip().split(":")
    assert float(s) == pytest.approx(load_plan(tmp_path / "show.plan").sound_s, abs=0.2)
