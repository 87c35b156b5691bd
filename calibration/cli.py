"""`animaface calibrate …`: from a box of servos to a calibrated head profile.

Steps, in order: setup, range, pose, latency, verify (apply helps; the virtual workbench,
`calibrate bench`, is the sim's). Every step is interactive on a terminal and runs from flags
without one (or with --yes); each writes the profile atomically, keeping NAME.yaml.bak. Errors
are AnimafaceError, which the entry point prints as one line (exit 2: a verify that finds the
bus and the profile disagree too).
"""


import logging
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Optional

import typer

from animaface.controller.errors import AnimafaceError, BusError, ProfileError
from animaface.controller.options import HeadWritten, PortOpt, PortRequired, ServoOpt, YesOpt, seconds_option

if TYPE_CHECKING:
    from rich.console import Console

    from animaface.calibration.busio import BusOptions
    from animaface.controller.bus.serial_bus import SerialBus
    from animaface.controller.profile import HeadProfile

log = logging.getLogger(__name__)


def calibrate_group() -> typer.Typer:
    """The `calibrate` commands as one group."""
    group = typer.Typer(help="Calibrate a servo head: setup → range → pose → latency → verify (docs/calibration.md).",
                        no_args_is_help=True)
    for name, command in (("setup", setup_cmd), ("range", range_cmd), ("apply", apply_cmd), ("pose", pose_cmd),
                          ("latency", latency_cmd), ("verify", verify_cmd)):
        group.command(name)(command)
    return group


def register(app: typer.Typer, bench_app: typer.Typer) -> typer.Typer:
    """`animaface calibrate …`; returns the group (the sim adds its workbench to it)."""
    group = calibrate_group()
    app.add_typer(group, name="calibrate")
    return group


def _console() -> "Console":
    from rich.console import Console

    return Console(soft_wrap=True, highlight=False)


def _interactive(yes: bool) -> bool:
    return not yes and sys.stdin.isatty()


def _head_file(head: str) -> Path:
    """`--head` as a file calibration writes: a shipped head is refused (it is part of the install)."""
    from animaface.controller.profile import shipped_profiles

    path = Path(head)
    if head in shipped_profiles() and not path.is_file():
        raise ProfileError(f"--head {head}: a shipped head cannot be calibrated in place; start a file of your own "
                           f"from it: `animaface calibrate setup --head my_head.yaml --template {head} --port PORT`")
    return path


def _head(path: Path) -> "HeadProfile":
    from animaface.calibration.store import read_profile
    if not path.is_file():
        raise ProfileError(f"{path}: no such head profile; `animaface calibrate setup --head {path} --template "
                           "dynamixel_xl330` starts one from an example")
    return read_profile(path)


def _save(profile: "HeadProfile", path: Path, note: str, console: "Console") -> None:
    from animaface.calibration.store import save_profile
    had = path.exists()
    save_profile(profile, path, note=note)
    console.print(f"wrote {path}" + (f" (previous version: {path.name}.bak)" if had else ""))


def _names(profile: "HeadProfile", servos: Optional[list[str]]) -> list[str]:
    if not servos:
        return list(profile.servo_names)
    unknown = [s for s in servos if s not in profile.servo_names]
    if unknown:
        raise AnimafaceError(f"--servo {', '.join(unknown)}: head {profile.name!r} has {', '.join(profile.servo_names)}")
    return list(dict.fromkeys(servos))


def _with_port(profile: "HeadProfile", port: Optional[str]) -> "HeadProfile":
    from animaface.controller.profile import parse_profile
    if port is None or port == profile.bus.port:
        return profile
    data = profile.model_dump(mode="json", exclude_none=True)
    data["bus"]["port"] = port
    return parse_profile(data, profile.name)


def _from_template(template: str, path: Path) -> "HeadProfile":
    """A new head from an example: named after its file, described as not calibrated yet."""
    from animaface.controller.profile import load_profile, parse_profile
    data = load_profile(template).model_dump(mode="json", exclude_none=True)
    data["name"] = path.stem if path.stem[:1].isalpha() else f"head_{path.stem}"
    data["description"] = f"Calibrated with animaface calibrate, started from {template}."
    return parse_profile(data, str(path))


def _checked_bus(profile: "HeadProfile", port: Optional[str], names: list[str], options: "BusOptions",
                 source: str) -> "SerialBus":
    """A connected bus on the named servos, refused if they are not the ones the profile describes."""
    from animaface.calibration.busio import open_head
    from animaface.calibration.readback import refuse_if_disagrees

    bus = open_head(profile, port, names, options=options)
    try:
        refuse_if_disagrees(profile, bus, names, source)
    except BaseException:
        bus.close()
        raise
    return bus


# --- setup ----------------------------------------------------------------------------------------

def setup_cmd(
    head_arg: HeadWritten,
    port: PortRequired,
    template: Annotated[Optional[str], typer.Option("--template", help="Start --head from this example if it does not exist (dynamixel_xl330, feetech_sts3215).")] = None,
    servo: ServoOpt = None,
    ids: Annotated[str, typer.Option("--ids", help="IDs to search, e.g. 0-252 or 1-20.")] = "0-252",
    baud: Annotated[Optional[list[int]], typer.Option("--baud", help="Baud rate to search (repeatable; default: factory, the head's, then all).")] = None,
    yes: YesOpt = False,
) -> None:
    """Give each servo its ID and the head's baud rate, one servo at a time (Return Delay 0, position mode)."""
    head = _head_file(head_arg)
    from animaface.calibration.store import read_profile
    from animaface.controller.bus.cli import parse_id_option
    from animaface.calibration.keys import KeyReader
    from animaface.calibration.setup import SetupError, setup_servo
    from animaface.calibration.ui import Aborted, ask

    console = _console()
    if not head.exists():
        if template is None:
            raise ProfileError(f"{head}: no such profile; add --template dynamixel_xl330 (or feetech_sts3215, or your "
                               "own YAML) to start from an example")
        profile = _from_template(template, head)
        console.print(f"starting {head} from {template}")
    else:
        profile = read_profile(head)
    profile = _with_port(profile, port)
    names = _names(profile, servo)
    id_list = parse_id_option(ids)
    if not _interactive(yes):
        if not servo:
            raise AnimafaceError("without a terminal (or with --yes) set-up needs --servo NAME for the one servo that is "
                                 "connected")
        for name in names:
            console.print(setup_servo(profile, name, port, ids=id_list, bauds=baud).summary())
        _save(profile, head, f"setup {', '.join(names)}", console)
        return
    done: list[str] = []
    with KeyReader() as keys:
        try:
            for name in names:
                s = profile.servo(name)
                prompt = (f"Connect [bold]only the {name} servo[/] ({s.model}; it becomes ID {s.id} at "
                          f"{profile.bus.baud} baud) and press Enter.")
                while True:
                    choice = ask(keys, console, prompt, {"enter": "set it up", "s": "skip", "q": "quit"})
                    if choice != "enter":
                        break
                    try:
                        console.print("  searching…")
                        console.print("  [green]✓[/] " + setup_servo(profile, name, port, ids=id_list, bauds=baud).summary())
                        done.append(name)
                        break
                    except (SetupError, BusError) as err:
                        console.print(f"  [red]✗[/] {err}")
                        prompt = "Fix that and press Enter to try again."
                if choice == "q":
                    break
        except Aborted:
            pass
    _save(profile, head, f"setup {', '.join(done) or 'nothing'}", console)
    if len(done) == len(profile.servos):
        console.print(f"all servos set up. Connect them all, then: animaface calibrate range --head {head}")


# --- range ----------------------------------------------------------------------------------------

def range_cmd(
    head_arg: HeadWritten,
    port: PortOpt = None,
    servo: ServoOpt = None,
    seconds: Annotated[Optional[float], seconds_option("Record for this many seconds, then take the positions at the end as neutral (no Enter needed).")] = None,
    margin: Annotated[float, typer.Option("--margin", help="Degrees to stay inside the recorded extremes.")] = 1.0,
    flip: Annotated[Optional[list[str]], typer.Option("--flip", help="Reverse this servo's direction (repeatable).")] = None,
    yes: YesOpt = False,
) -> None:
    """Record each joint's range by hand (torque off); write homing offsets and limits to EEPROM and profile."""
    head = _head_file(head_arg)
    from animaface.calibration.busio import open_head
    from animaface.controller.stopping import driving
    from animaface.calibration import ranges
    from animaface.calibration.keys import KeyReader
    from animaface.calibration.ui import range_screen
    from animaface.controller.bus.tables import model as lookup_model

    console = _console()
    profile = _with_port(_head(head), port)
    names = _names(profile, servo)
    flips = set(_names(profile, flip)) if flip else set()
    interactive = _interactive(yes)
    if not interactive and seconds is None:
        raise AnimafaceError("without a terminal (or with --yes) give --seconds SECONDS to record for")
    if seconds is not None and not 0 < seconds <= 3600:
        raise AnimafaceError("--seconds must be in (0, 3600]")
    duration = seconds
    with driving(open_head(profile, port, names), connect=False) as bus:
        ranges.release_for_recording(bus, names)
        recorder = ranges.Recorder(bus, tuple(names))
        if interactive:
            with KeyReader() as keys:
                range_screen(recorder, keys, console, duration_s=duration)
        else:
            console.print(f"recording {', '.join(names)} for {duration:g} s: move each joint through its range, "
                          "then leave it at rest")
            end = time.monotonic() + duration  # type: ignore[operator]
            while time.monotonic() < end:
                recorder.poll()
                time.sleep(0.01)
            recorder.poll()
        solutions = {}
        for name in names:
            s = profile.servo(name)
            direction = -s.direction if name in flips else s.direction
            t = recorder.tracks[name]
            solutions[name] = ranges.solve(name, t, t.current, lookup_model(s.model), direction, margin)
        for name, sol in solutions.items():
            ranges.write_solution(bus, name, sol)
            console.print("  " + sol.describe())
        new, notes = ranges.apply_to_profile(profile, solutions)
    for n in notes:
        console.print(f"  [yellow]note:[/] {n}")
    _save(new, head, f"range {', '.join(names)}", console)


# --- apply ----------------------------------------------------------------------------------------

def apply_cmd(head_arg: HeadWritten, port: PortOpt = None, servo: ServoOpt = None) -> None:
    """Write the profile's calibration (homing offset, limits) into the servos' EEPROM, e.g. after a reset."""
    head = _head_file(head_arg)
    from animaface.calibration.busio import open_head
    from animaface.controller.stopping import driving
    from animaface.calibration.ranges import write_profile_calibration

    console = _console()
    profile = _with_port(_head(head), port)
    names = _names(profile, servo)
    with driving(open_head(profile, port, names), connect=False) as bus:
        for line in write_profile_calibration(bus, profile, names):
            console.print("  " + line)


# --- pose -----------------------------------------------------------------------------------------

def pose_cmd(
    head_arg: HeadWritten,
    port: PortOpt = None,
    set_: Annotated[Optional[list[str]], typer.Option("--set", help="Save a pose from angles: 'jawOpen: jaw=28, lip_lower=6' (repeatable; servos left out stay at neutral).")] = None,
    capture: Annotated[Optional[list[str]], typer.Option("--capture", help="Save the servos' present positions as this pose (repeatable).")] = None,
    derive: Annotated[Optional[bool], typer.Option("--derive/--no-derive", help="Derive the mappings from the blendshape poses now / never (default: once every pose of the checklist is recorded).")] = None,
    fine: Annotated[float, typer.Option("--fine", help="Fine nudge, degrees.")] = 0.5,
    coarse: Annotated[float, typer.Option("--coarse", help="Coarse nudge, degrees.")] = 5.0,
    yes: YesOpt = False,
) -> None:
    """Pose the face with the keyboard and save named poses (neutral, each blendshape's extreme); derive the mapping."""
    head = _head_file(head_arg)
    from animaface.calibration.busio import BusOptions
    from animaface.calibration.poses import NEUTRAL, parse_assignments, parse_pose_name, pose_checklist, set_poses

    console = _console()
    profile = _with_port(_head(head), port)
    poses: dict[str, dict[str, float]] = {}
    for text in set_ or []:
        name, angles = parse_assignments(text)
        base = {s.name: s.neutral_deg for s in profile.servos} if name != NEUTRAL else {}
        poses[name] = {**base, **angles}
    scripted = bool(set_ or capture)
    if capture:
        bus = _checked_bus(profile, port, list(profile.servo_names), BusOptions(), str(head))
        try:
            state = bus.sync_read_state()
        finally:
            bus.close()
        for name in capture:
            poses[name] = {n: round(s.position_deg, 2) for n, s in state.items() if not s.faulted}
    if not scripted and _interactive(yes):
        poses = _pose_interactively(profile, port, head, fine, coarse, console)
        if not poses:
            console.print("no pose saved; profile unchanged")
            return
    elif not scripted and derive is not True:
        raise AnimafaceError("without a terminal (or with --yes) give poses with --set or --capture, or --derive to "
                             "derive the mapping from the poses recorded so far")
    checklist = pose_checklist(profile)
    recorded = set(profile.poses or {}) | {parse_pose_name(k).text for k in poses}
    missing = [p for p in checklist if p not in recorded]
    if derive is None:
        derive = not missing
    new, notes = set_poses(profile, poses, derive=derive)
    for n in notes:
        console.print(f"  [yellow]note:[/] {n}")
    for s in new.servos:
        if s.mapping:
            weights = " ".join(f"{k}{w:+g}" for k, w in s.mapping.weights.items())
            console.print(f"  {s.name}: {weights}; curve {[(x, y) for x, y in s.mapping.curve]}")
    _save(new, head, f"pose {', '.join(poses)}", console)
    if missing:
        console.print(f"poses still to record: {', '.join(missing)}"
                      + ("" if derive else "; the mapping is derived once they are all recorded (or now, with --derive)"))
    elif derive:
        console.print("every pose recorded; mapping derived from them")


def _pose_interactively(profile: "HeadProfile", port: Optional[str], head: Path, fine: float, coarse: float,
                        console: "Console") -> dict[str, dict[str, float]]:
    from animaface.calibration.busio import BusOptions
    from animaface.controller.stopping import driving
    from animaface.calibration.keys import KeyReader
    from animaface.calibration.poses import Poser, pose_checklist
    from animaface.calibration.ui import Aborted, pose_screen

    poser = Poser.at_neutral(profile, fine_deg=fine, coarse_deg=coarse)
    with driving(_checked_bus(profile, port, list(profile.servo_names), BusOptions(), str(head)),
                 connect=False) as bus:
        bus.set_torque(True)

        def read() -> dict[str, float]:
            try:
                return {n: s.position_deg for n, s in bus.sync_read_state().items() if not s.faulted}
            except BusError:
                return {}

        def set_limp(name: str, limp: bool) -> None:
            bus.set_torque(not limp, (name,))

        with KeyReader() as keys:
            try:
                return pose_screen(poser, pose_checklist(profile), keys, console, send=bus.sync_write_goal,
                                   read=read, set_limp=set_limp, recorded=dict(profile.poses or {}))
            except Aborted:
                return {}


# --- latency --------------------------------------------------------------------------------------

def latency_cmd(
    head_arg: HeadWritten,
    port: PortOpt = None,
    servo: ServoOpt = None,
    steps: Annotated[int, typer.Option("--steps", help="Steps per servo (the median is kept).")] = 4,
    amplitude: Annotated[float, typer.Option("--amplitude", help="Step size, degrees (small: the speed limit must not shape it).")] = 4.0,
    window: Annotated[float, typer.Option("--window", help="Seconds of readings after each step.")] = 0.4,
    speed: Annotated[bool, typer.Option("--top-speed/--no-top-speed", help="Also measure the top speed with one large step.")] = False,
    dry_run: Annotated[bool, typer.Option("--dry-run", help="Measure and show, do not write the profile.")] = False,
) -> None:
    """Measure each servo's dead time and time constant (and top speed) with small steps; write them to the profile."""
    head = _head_file(head_arg)
    from animaface.calibration.busio import BusOptions
    from animaface.controller.stopping import driving
    from rich.table import Table
    from animaface.calibration.latency import apply_latency, calibrate_latency

    console = _console()
    profile = _with_port(_head(head), port)
    names = _names(profile, servo)
    if steps < 1 or amplitude <= 0 or window <= 0:
        raise AnimafaceError("--steps, --amplitude and --window must be positive")
    with driving(_checked_bus(profile, port, list(profile.servo_names), BusOptions(), str(head)),
                 connect=False) as bus:
        results = calibrate_latency(bus, names, amplitude_deg=amplitude, steps=steps, window_s=window, speed=speed,
                                    progress=lambda m: console.print(f"  [dim]{m}[/]"))
    table = Table(title="latency")
    for col in ("servo", "dead time ms", "time constant ms", "spread ms", "top speed °/s", "was"):
        table.add_column(col, justify="left" if col in ("servo", "was") else "right")
    for name, r in results.items():
        old = profile.servo(name).latency
        table.add_row(name, f"{r.dead_time_s * 1e3:.1f}", f"{r.time_constant_s * 1e3:.1f}", f"{r.spread_s * 1e3:.1f}",
                      f"{r.max_speed_dps:.0f}" if r.max_speed_dps else (r.speed_note and "not reached") or "—",
                      f"{old.dead_time_s * 1e3:.1f} + {old.time_constant_s * 1e3:.1f}")
    console.print(table)
    if not dry_run:
        _save(apply_latency(profile, results), head, f"latency {', '.join(names)}", console)


# --- verify ---------------------------------------------------------------------------------------

def verify_cmd(
    head_arg: HeadWritten,
    port: PortOpt = None,
    motion: Annotated[bool, typer.Option("--motion/--no-motion", help="Also move gently through every pose.")] = True,
    speed: Annotated[float, typer.Option("--motion-speed", help="Test-motion speed, degrees per second.")] = 30.0,
) -> None:
    """Check the bus matches the profile (IDs, models, EEPROM limits, homing offsets) and move through every pose."""
    head = _head_file(head_arg)
    from animaface.calibration.busio import answering, open_head
    from animaface.calibration.store import read_profile
    from animaface.controller.stopping import driving
    from rich.table import Table
    from animaface.calibration.readback import Finding
    from animaface.calibration.verify import Report, verify

    console = _console()
    profile = _with_port(read_profile(head), port)
    present, absent = answering(profile, port)
    report = Report([Finding(n, why, f"check its cable and power, or set it up: `animaface calibrate setup --head {head} "
                             f"--servo {n}`", identity=True) for n, why in absent.items()])
    if present:
        with driving(open_head(profile, port, present), connect=False) as bus:
            sub = verify(bus.profile, bus, motion=motion and not absent, speed_dps=speed,
                         progress=lambda m: console.print(f"  {m}"), head=str(head))
        report.findings += sub.findings
        report.poses_checked = sub.poses_checked
    if report.poses_checked:
        console.print(f"moved through: {', '.join(report.poses_checked)}")
    elif motion and absent:
        console.print("no test motion: not every servo answers")
    if not report.findings:
        console.print(f"[green]✓[/] {profile.name}: every servo matches {head}")
        return
    table = Table(title=f"{profile.name}: what is off")
    for col in ("servo", "", "problem", "fix"):
        table.add_column(col, overflow="fold")
    for f in report.findings:
        table.add_row(f.servo, "[red]error[/]" if f.severity == "error" else "[yellow]warning[/]", f.problem, f.fix)
    console.print(table)
    if not report.ok:
        raise AnimafaceError(f"{head}: {sum(f.severity == 'error' for f in report.findings)} problem(s) in the "
                             "table above; fix them as it says, then verify again")
