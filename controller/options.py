"""One vocabulary for every command: an option name means one thing, whichever command has it.

| option | means |
|---|---|
| `--head` | a head profile: a shipped name (`animaface head list`) or a YAML file |
| `--port` | the serial device of the head's bus (default: the profile's `bus.port`) |
| `--out` | the file the command writes; `--out-<what>` for a second one |
| `--model` | a speech model (.onnx; default: the shipped one) |
| `--servo-model` | a servo model: XL330-M288, XL430-W250, XM430-W350, PWM-BRIDGE, STS3215, SCS0009, SCS15 |
| `--track` | a blendshape track to read (CSV with a time column, Live Link Face CSV, or JSON) |
| `--audio` | a sound file to read (wav, flac, mp3, ogg, or anything ffmpeg reads) |
| `--seconds` | how long the command runs; other durations are `--<what>-seconds` |
| `--protocol` | a servo bus protocol family: dynamixel or feetech |
| `--ids` | servo IDs: `1-8`, `1,3,5-7` |
| `--baud` | a bus baud rate, bits per second |
| `--servo` | a servo of the head, by name (repeatable) |
| `--fps` | a frame rate |
| `--rate` | a rate in hertz: control cycles, refreshes or samples per second, as the command says |
| `--format` | the format of a track file: csv, livelink, json (raw PCM's is `--sample-format`) |
| `--voice` | a TTS voice, `ENGINE:NAME` |
| `--speed` | a speaking rate relative to the voice's own; a servo speed is `--<what>-speed` |
| `--audio-device` | a sound output for what the command plays (`animaface audio devices`) |
| `--input`, `--speaker` | a live sound input; the robot's own loudspeaker (`live`) |
| `--talker` | who is speaking in a recording (a name, for the splits by voice) |
| `--render` | an MP4 of the sim face to write instead of (or besides) moving a head |
| `--width`, `--height` | a video's size in pixels (the sim face renders up to 1280×960) |
| `--json` | print the result as JSON on stdout |

Only typer is imported here: every command's module can use these without slowing start-up.
"""


from enum import Enum
from pathlib import Path
from typing import Annotated, Optional

import typer

SHIPPED_HEADS = "sim, dynamixel_xl330, feetech_sts3215, pwm_mega"


class Protocol(str, Enum):
    """A servo bus protocol family."""

    dynamixel = "dynamixel"
    feetech = "feetech"


class BridgeBoard(str, Enum):
    """A board the PWM bridge firmware runs on (docs/firmware.md)."""

    mega = "mega"
    uno = "uno"


def head_option(default_help: str = "") -> object:
    """`--head`: a head profile (shipped name or YAML path); `default_help` says what is used without it."""
    return typer.Option("--head", help=f"Head profile: a shipped name ({SHIPPED_HEADS}) or a YAML file.{default_help}")


HeadOpt = Annotated[str, head_option()]  # required unless the command gives a default
HeadWritten = Annotated[str, head_option(" This command writes its results into that file, so a shipped name "
                                          "is refused (`calibrate setup --template NAME` starts a file of your own).")]
PortOpt = Annotated[Optional[str], typer.Option("--port", help="Serial device (default: the profile's bus.port).")]
PortRequired = Annotated[str, typer.Option("--port", help="Serial device: /dev/ttyUSB0, /dev/ttyACM0, or an "
                                                         "emulator's pty.")]
ModelOpt = Annotated[Optional[Path], typer.Option("--model", help="Speech model (.onnx; default: the shipped one).")]
ServoModelOpt = Annotated[Optional[str], typer.Option("--servo-model", help="Servo model (XL330-M288, XL430-W250, "
                                                      "XM430-W350, PWM-BRIDGE, STS3215, SCS0009, SCS15).")]
TrackOpt = Annotated[Optional[Path], typer.Option("--track", help="Blendshape track to read (.csv with a time column, "
                                                  "Live Link Face .csv, or .json).")]
AudioOpt = Annotated[Optional[Path], typer.Option("--audio", help="Sound to read (wav, flac, mp3, ogg, or anything "
                                                  "ffmpeg reads).")]
ProtocolOpt = Annotated[Protocol, typer.Option("--protocol", help="Bus protocol family.")]
IdsOpt = Annotated[str, typer.Option("--ids", help="Servo IDs, e.g. 1-8 or 1,3,5-7.")]
BaudOpt = Annotated[int, typer.Option("--baud", help="Bus baud rate, bits per second.")]
ServoOpt = Annotated[Optional[list[str]], typer.Option("--servo", help="Only this servo (repeatable; default: all).")]
YesOpt = Annotated[bool, typer.Option("--yes", "-y", help="No questions, no screens: run from the flags alone.")]


def seconds_option(help_text: str) -> object:
    """`--seconds`: how long the command runs."""
    return typer.Option("--seconds", help=help_text)


VIDEO_MAX = (1280, 960)  # the sim face's offscreen buffer (sim/face.xml <global offwidth offheight>)
WidthOpt = Annotated[int, typer.Option("--width", help=f"Video width in pixels, 16..{VIDEO_MAX[0]}.")]
HeightOpt = Annotated[int, typer.Option("--height", help=f"Video height in pixels, 16..{VIDEO_MAX[1]}.")]


def video_size_problem(width: int, height: int, fps: int = 30) -> str | None:
    """What is wrong with a video size and rate, as the one-line error to show; None when nothing."""
    if not (16 <= width <= VIDEO_MAX[0] and 16 <= height <= VIDEO_MAX[1]) or not 1 <= fps <= 240:
        return (f"--width/--height must be 16..{VIDEO_MAX[0]} × 16..{VIDEO_MAX[1]} pixels and --fps 1..240, "
                f"not {width}×{height} at {fps}")
    return None


def check_video_size(width: int, height: int, fps: int = 30) -> None:
    """Refuse a video size or rate the sim face cannot render, before any work (`video_size_problem`)."""
    from animaface.controller.errors import AnimafaceError

    problem = video_size_problem(width, height, fps)
    if problem:
        raise AnimafaceError(problem)
