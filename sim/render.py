"""Offscreen video of the simulated face: frames from the "front" camera, written as H.264 MP4.

Nothing here holds a whole video in memory: `sim_frames` steps the sim to each frame's time
and yields one frame at a time, and `write_mp4` streams frames into ffmpeg as they come, with
the utterance's audio muxed in so sound and lips can be judged together.

    with SimBus(profile) as bus, FaceRenderer(bus.face) as cam:
        write_mp4(sim_frames(bus, cam, fps=25, duration_s=3.0, step=my_control), 25, out, wav)
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from types import TracebackType
from typing import Self

import imageio_ffmpeg
import mujoco
import numpy as np

from animaface.controller.errors import AnimafaceError
from animaface.controller.files import output_file
from animaface.sim.face import FaceModel
from animaface.sim.simbus import SimBus

log = logging.getLogger(__name__)

GL_HINT = "install libegl1 libegl-mesa0 (EGL) or libosmesa6 (OSMesa), or set MUJOCO_GL=osmesa"

Frame = np.ndarray  # (height, width, 3) uint8 RGB
FrameSource = Iterable[Frame] | Callable[[int], Frame | None]
StepFn = Callable[[float, float], None]


class RenderError(AnimafaceError):
    """Offscreen rendering or video encoding that cannot work here, with the fix."""


class FaceRenderer:
    """Renders the face's present pose from a named camera at a fixed size.

    Shadows give the mouth its depth but cost most of the time in software GL (about 4x at
    320x240); `shadows=False` is for long or draft renders.
    """

    def __init__(
        self,
        face: FaceModel,
        width: int = 320,
        height: int = 240,
        camera: str = "front",
        *,
        shadows: bool = True,
    ) -> None:
        if mujoco.mj_name2id(face.model, mujoco.mjtObj.mjOBJ_CAMERA, camera) < 0:
            raise RenderError(f"the sim face has no camera {camera!r}; use 'front'")
        gl = face.model.vis.global_
        if not (0 < width <= gl.offwidth and 0 < height <= gl.offheight):
            raise RenderError(
                f"render size {width}x{height} is outside 1x1..{gl.offwidth}x{gl.offheight}, "
                "the sim face's offscreen buffer"
            )
        self.face = face
        self.camera = camera
        self.width = width
        self.height = height
        self.shadows = shadows
        try:
            self._renderer: mujoco.Renderer | None = mujoco.Renderer(face.model, height, width)
        except Exception as err:  # GL failures surface as many types (ImportError, FatalError, ...)
            backend = os.environ.get("MUJOCO_GL", "(unset)")
            reason = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
            raise RenderError(f"cannot render offscreen with MUJOCO_GL={backend} ({reason}); {GL_HINT}") from None

    def render(self) -> Frame:
        """The face as it is now: a new (height, width, 3) uint8 RGB array."""
        if self._renderer is None:
            raise RenderError("this FaceRenderer is closed")
        self._renderer.update_scene(self.face.data, camera=self.camera)
        self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = self.shadows
        return self._renderer.render()

    def project_px(self, point_m: np.ndarray) -> tuple[float, float]:
        """Pixel (column, row) where a world point appears in this camera's image.

        For overlays and for tests that look at one part of the face (the mouth).
        """
        m, d = self.face.model, self.face.data
        cam = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, self.camera)
        rel = d.cam_xmat[cam].reshape(3, 3).T @ (np.asarray(point_m, dtype=float) - d.cam_xpos[cam])
        depth = -rel[2]  # cameras look along their -z axis
        if depth <= 0.0:
            raise ValueError("point is behind the camera")
        focal = 0.5 * self.height / np.tan(np.deg2rad(m.cam_fovy[cam]) / 2.0)
        return 0.5 * self.width + focal * rel[0] / depth, 0.5 * self.height - focal * rel[1] / depth

    def close(self) -> None:
        """Free the GL context."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def sim_frames(
    bus: SimBus,
    renderer: FaceRenderer,
    fps: float,
    duration_s: float,
    step: StepFn | None = None,
) -> Iterator[Frame]:
    """Frames every 1/fps of SIM time from now, for duration_s, one at a time.

    Between frames, `step(t0, t1)` must bring the sim from t0 to t1 (a control loop that writes
    goals and calls bus.advance); without it the bus just advances. Frame k shows time t0 + k/fps.
    """
    if fps <= 0.0 or duration_s < 0.0:
        raise ValueError("fps must be positive and duration_s non-negative")
    start = bus.time_s
    n = int(round(duration_s * fps))
    prev = start
    for k in range(n):
        t = start + k / fps
        if t > prev:
            if step is None:
                bus.advance(t - prev)
            else:
                step(prev, t)
                if bus.time_s < t - bus.face.timestep_s:
                    raise ValueError(
                        f"step({prev:.4f}, {t:.4f}) left the sim at {bus.time_s:.4f} s; it must advance the bus to t1"
                    )
            prev = t
        yield renderer.render()


def _even(frame: Frame) -> Frame:
    """H.264 in yuv420p needs even sizes: pad an odd edge by repeating the last row/column."""
    h, w = frame.shape[:2]
    if h % 2 or w % 2:
        frame = np.pad(frame, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge")
    return frame


def _iter_frames(frames: FrameSource, n_frames: int | None) -> Iterator[Frame]:
    if callable(frames):
        k = 0
        while n_frames is None or k < n_frames:
            frame = frames(k)
            if frame is None:
                return
            yield frame
            k += 1
    else:
        for k, frame in enumerate(frames):
            if n_frames is not None and k >= n_frames:
                return
            yield frame


def write_mp4(
    frames: FrameSource,
    fps: float,
    out_path: Path,
    audio_path: Path | None = None,
    *,
    n_frames: int | None = None,
    quality: float = 7.0,
) -> int:
    """Stream RGB frames (an iterable, or a callback k → frame or None to stop) into an MP4.

    H.264, yuv420p, so any player opens it; with audio_path, its sound is muxed in as AAC.
    At most n_frames are taken when given. Returns the number of frames written. The video goes
    to a temporary file that becomes `out_path` only once ffmpeg has finished and the file is a
    whole MP4 (`check_mp4`): a full disk or a stop leaves the previous `out_path` untouched.
    """
    if fps <= 0.0:
        raise ValueError(f"fps must be positive, not {fps}")
    out_path = Path(out_path)
    if audio_path is not None and not Path(audio_path).is_file():
        raise RenderError(f"{audio_path}: audio file not found; give an existing WAV/FLAC file or no audio")
    with output_file(out_path, inputs=[audio_path], check=lambda tmp: check_mp4(tmp, shown_as=out_path)) as tmp:
        count = _encode(frames, fps, tmp, out_path, audio_path, n_frames, quality)
    log.info("wrote %s: %d frames at %g fps%s", out_path, count, fps, " with audio" if audio_path else "")
    return count


def _encode(frames: FrameSource, fps: float, tmp: Path, out_path: Path, audio_path: Path | None,
            n_frames: int | None, quality: float) -> int:
    writer = None
    size = (0, 0)  # width, height of the first frame
    count = 0
    try:
        for frame in _iter_frames(frames, n_frames):
            frame = np.asarray(frame)
            if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
                raise RenderError(
                    f"frame {count} must be (height, width, 3) uint8 RGB, not {frame.dtype} {frame.shape}"
                )
            frame = _even(frame)
            if writer is None:
                size = (frame.shape[1], frame.shape[0])
                writer = imageio_ffmpeg.write_frames(
                    str(tmp),
                    size,
                    fps=fps,
                    codec="libx264",
                    pix_fmt_in="rgb24",
                    pix_fmt_out="yuv420p",
                    quality=quality,
                    macro_block_size=2,
                    output_params=["-movflags", "+faststart"],
                    ffmpeg_log_level="error",
                    audio_path=None if audio_path is None else str(audio_path),
                    audio_codec=None if audio_path is None else "aac",
                )
                writer.send(None)  # start ffmpeg
            elif (frame.shape[1], frame.shape[0]) != size:
                raise RenderError(
                    f"frame {count} is {frame.shape[1]}x{frame.shape[0]}, the first was {size[0]}x{size[1]}; "
                    "every frame must have the same size"
                )
            writer.send(np.ascontiguousarray(frame))
            count += 1
    except (OSError, RuntimeError) as err:
        raise RenderError(f"{out_path}: ffmpeg could not write the video ({err}); check the disk has room") from None
    finally:
        if writer is not None:
            try:
                writer.close()
            except (OSError, RuntimeError) as err:
                raise RenderError(f"{out_path}: ffmpeg could not finish the video ({err}); check the disk has "
                                  "room") from None
    if count == 0:
        raise RenderError(f"{out_path}: no frames to write")
    return count


def check_mp4(path: Path, shown_as: Path | None = None) -> None:
    """The file is a whole MP4: its top-level boxes (ftyp, moov, mdat…) tile it exactly to the end.

    ffmpeg writes the `moov` box (the index of every frame) last, then moves it to the front
    (+faststart): a disk that fills up, or an ffmpeg that dies, leaves a file without one or cut
    short, which no player opens — and ffmpeg's exit status does not always say so.
    """
    size = path.stat().st_size
    seen: set[bytes] = set()
    with path.open("rb") as f:
        pos = 0
        while pos < size:
            f.seek(pos)
            head = f.read(16)
            if len(head) < 8:
                break
            box, kind = int.from_bytes(head[:4], "big"), head[4:8]
            if box == 1 and len(head) == 16:
                box = int.from_bytes(head[8:16], "big")  # 64-bit size
            elif box == 0:
                box = size - pos  # to the end of the file
            if box < 8:
                break
            seen.add(kind)
            pos += box
    if pos != size or not {b"ftyp", b"moov", b"mdat"} <= seen:
        missing = ", ".join(k.decode() for k in (b"ftyp", b"moov", b"mdat") if k not in seen)
        raise RenderError(f"{shown_as or path}: ffmpeg left an incomplete MP4 ({'no ' + missing if missing else 'cut short'}); "
                          "check the disk has room, then render again")
