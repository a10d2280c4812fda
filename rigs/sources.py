"""Frame sources: where the tracker's frames come from (a camera, a video, a folder, the emulator).

Each source is an iterable of ``(frame, t_s)`` pairs: a 2-D grayscale numpy frame and its time
stamp in seconds. A vendor SDK fits the same protocol in a few lines (see ``FrameSource``).
"""

from __future__ import annotations

import glob
import os
import time
from typing import Callable, Iterable, Iterator, Protocol, runtime_checkable

import cv2
import numpy as np

from swarm_rl.rigs.camera import MicroscopeCamera

__all__ = ["FrameSource", "VideoCaptureSource", "VideoFileSource", "ImageFolderSource",
           "SyntheticSource", "to_gray"]


@runtime_checkable
class FrameSource(Protocol):
    """Anything that yields ``(frame, t_s)``: frame (H, W) uint8/uint16, t_s increasing seconds.

    A vendor camera in a few lines, e.g. Basler through pypylon::

        class BaslerSource:
            def __init__(self):
                from pypylon import pylon
                self.cam = pylon.InstantCamera(pylon.TlFactory.GetInstance().CreateFirstDevice())
                self.cam.StartGrabbing(pylon.GrabStrategy_LatestImageOnly)
            def __iter__(self):
                while self.cam.IsGrabbing():
                    r = self.cam.RetrieveResult(5000, pylon.TimeoutHandling_ThrowException)
                    if r.GrabSucceeded():
                        yield r.Array.copy(), r.TimeStamp * 1e-9  # camera clock, ns -> s
                    r.Release()
            def close(self):
                self.cam.StopGrabbing(); self.cam.Close()

    Micro-Manager (pycromanager) is the same shape: ``core.snap_image()`` or the sequence
    acquisition's ``pop_next_tagged_image()`` gives the pixels, reshape them to (H, W).
    """

    def __iter__(self) -> Iterator[tuple[np.ndarray, float]]: ...

    def close(self) -> None: ...


def to_gray(frame: np.ndarray) -> np.ndarray:
    """(H, W) frames pass through; (H, W, 3) BGR and (H, W, 4) BGRA are converted; (H, W, 1)
    squeezed. Anything else is a ValueError."""
    if frame.ndim == 2:
        return frame
    if frame.ndim == 3 and frame.shape[2] == 1:
        return frame[:, :, 0]
    if frame.ndim == 3 and frame.shape[2] in (3, 4):
        code = cv2.COLOR_BGR2GRAY if frame.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
        return cv2.cvtColor(frame, code)
    raise ValueError(f"cannot make a grayscale frame out of shape {frame.shape}")


class VideoCaptureSource:
    """A live camera or stream through ``cv2.VideoCapture``.

    Args:
        device: camera index (0, 1, ...) or a stream URL / GStreamer pipeline string.
        clock: returns seconds; stamps each frame when it arrives (default ``time.monotonic``).
        max_frames: stop after this many frames (None: until the stream ends).
    """

    def __init__(self, device: int | str = 0, clock: Callable[[], float] = time.monotonic,
                 max_frames: int | None = None):
        self.device = device
        self.clock = clock
        self.max_frames = max_frames
        self._cap = cv2.VideoCapture(device)
        if not self._cap.isOpened():
            self._cap.release()
            raise OSError(f"camera or stream {device!r} could not be opened by cv2.VideoCapture "
                          "(not connected, in use, or no permission?)")

    def __iter__(self) -> Iterator[tuple[np.ndarray, float]]:
        n = 0
        while self.max_frames is None or n < self.max_frames:
            ok, frame = self._cap.read()
            if not ok:
                return
            yield to_gray(frame), float(self.clock())
            n += 1

    def close(self) -> None:
        self._cap.release()


class VideoFileSource:
    """A recorded video file; ``t_s`` is the frame's position in the video (its fps)."""

    def __init__(self, path, fps: float | None = None):
        self.path = os.fspath(path)
        if not os.path.isfile(self.path):
            raise FileNotFoundError(f"video file {self.path!r} does not exist")
        self._cap = cv2.VideoCapture(self.path)
        if not self._cap.isOpened():
            self._cap.release()
            raise ValueError(f"video file {self.path!r} could not be decoded by OpenCV")
        rate = fps if fps is not None else self._cap.get(cv2.CAP_PROP_FPS)
        if not rate or not np.isfinite(rate) or rate <= 0:
            raise ValueError(f"video file {self.path!r} has no frame rate: pass fps=")
        self.fps = float(rate)

    def __iter__(self) -> Iterator[tuple[np.ndarray, float]]:
        self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
        k = 0
        while True:
            ok, frame = self._cap.read()
            if not ok:
                return
            yield to_gray(frame), k / self.fps
            k += 1

    def close(self) -> None:
        self._cap.release()


class ImageFolderSource:
    """Recorded frames in a folder (sorted by name), e.g. ``frame_000123.tif``; 16-bit images
    keep their depth. ``t_s`` = index / fps."""

    def __init__(self, folder, fps: float, pattern: str = "*"):
        self.folder = os.fspath(folder)
        if not os.path.isdir(self.folder):
            raise FileNotFoundError(f"image folder {self.folder!r} does not exist")
        if not (isinstance(fps, (int, float)) and np.isfinite(fps) and fps > 0):
            raise ValueError(f"fps must be a positive number, got {fps!r}")
        exts = (".png", ".tif", ".tiff", ".bmp", ".jpg", ".jpeg", ".pgm")
        self.files = sorted(f for f in glob.glob(os.path.join(self.folder, pattern))
                            if f.lower().endswith(exts))
        if not self.files:
            raise FileNotFoundError(f"no images ({', '.join(exts)}) matching {pattern!r} in {self.folder!r}")
        self.fps = float(fps)

    def __iter__(self) -> Iterator[tuple[np.ndarray, float]]:
        for k, path in enumerate(self.files):
            frame = cv2.imread(path, cv2.IMREAD_UNCHANGED)
            if frame is None:
                raise ValueError(f"image {path!r} could not be read")
            yield to_gray(frame), k / self.fps

    def close(self) -> None:
        pass


class SyntheticSource:
    """Frames filmed by a :class:`~swarm_rl.rigs.camera.MicroscopeCamera` from a sequence of
    states: each item is (robots_um (N, 3), rods_um (R, 3)) or (robots, rods, obstacles,
    driven). ``t_s`` = t0_s + index * period_s."""

    def __init__(self, camera: MicroscopeCamera, states: Iterable, period_s: float = 0.3,
                 t0_s: float = 0.0):
        if not isinstance(camera, MicroscopeCamera):
            raise TypeError(f"camera must be a MicroscopeCamera, got {type(camera).__name__}")
        if not (isinstance(period_s, (int, float)) and period_s > 0):
            raise ValueError(f"period_s must be a positive number, got {period_s!r}")
        self.camera, self.states, self.period_s, self.t0_s = camera, states, float(period_s), float(t0_s)

    def __iter__(self) -> Iterator[tuple[np.ndarray, float]]:
        for k, state in enumerate(self.states):
            if not isinstance(state, (tuple, list)) or not 2 <= len(state) <= 4:
                raise ValueError("each state must be (robots_um, rods_um[, obstacles_um[, driven]]), "
                                 f"got {type(state).__name__} of length {len(state) if hasattr(state, '__len__') else '?'}")
            yield self.camera.render(*state), self.t0_s + k * self.period_s

    def close(self) -> None:
        pass
