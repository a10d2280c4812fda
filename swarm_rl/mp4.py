"""The one streaming MP4 writer (OpenCV ``VideoWriter``, ``mp4v``): frames in, a file out.

At the bottom of the video path: ``swarm_rl.video.write_video`` (episode videos),
``swarm_rl.envs.video.DemoVideo`` (the multi-rod demo) and ``swarm_rl.rigs.view.VideoRecorder``
(the rig's run video) all write through :class:`Mp4Writer`. numpy and OpenCV only, no torch, so
the simulated world and the rig backend may import it.
"""

from __future__ import annotations

import math
import numbers
import os
from pathlib import Path

import cv2
import numpy as np

__all__ = ["Mp4Writer", "as_bgr"]


def as_bgr(frame, name: str = "frame", *, rgb: bool = False) -> np.ndarray:
    """A uint8 image as a C-contiguous BGR (H, W, 3) array: (H, W) grey, or (H, W, 3) BGR (RGB if
    ``rgb``). BGR input that is already C-contiguous is returned as is (not copied). Errors name
    the argument ``name``: TypeError for a non-array or a dtype other than uint8, ValueError for
    an empty image or another shape."""
    if not isinstance(frame, np.ndarray):
        raise TypeError(f"{name}: expected a numpy array, got {type(frame).__name__}")
    if frame.dtype != np.uint8:
        raise TypeError(f"{name}: expected dtype uint8, got {frame.dtype}")
    if frame.ndim == 2 and frame.size:
        return cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
    if frame.ndim == 3 and frame.shape[2] == 3 and frame.size:
        if rgb:
            return cv2.cvtColor(np.ascontiguousarray(frame), cv2.COLOR_RGB2BGR)
        return np.ascontiguousarray(frame)
    raise ValueError(f"{name}: expected a non-empty (H, W) grey or (H, W, 3) "
                     f"{'RGB' if rgb else 'BGR'} image, got shape {frame.shape}")


class Mp4Writer:
    """Streams uint8 frames into an MPEG-4 file (cv2.VideoWriter, mp4v), one :meth:`write` each.

    ``colour``: the channel order of 3-channel frames, ``"bgr"`` (OpenCV's) or ``"rgb"``; a 2-D
    (H, W) frame is grey either way. The file is opened at the first frame (its size sets the
    video's); every frame must have that size; an odd width or height gets one black column or
    row (MPEG-4 needs even sizes). An existing file is an error unless ``overwrite`` (checked
    here and again when the file is opened). ``make_dirs``: create missing parent folders at the
    first frame (else a missing folder is a FileNotFoundError here). :meth:`close` finalises the
    file (idempotent; context manager); without any frame no file is written.
    """

    def __init__(self, path: str | os.PathLike, fps: float, *, overwrite: bool = False,
                 colour: str = "bgr", make_dirs: bool = False):
        if not isinstance(path, (str, os.PathLike)):
            raise TypeError(f"path: expected a str or path, got {type(path).__name__}")
        self.path = Path(path)
        if isinstance(fps, bool) or not isinstance(fps, numbers.Real) or not math.isfinite(fps):
            raise ValueError(f"fps: expected a finite number, got {fps!r}")
        if fps <= 0:
            raise ValueError(f"fps: expected > 0.0, got {fps!r}")
        self.fps = float(fps)
        for name, value in (("overwrite", overwrite), ("make_dirs", make_dirs)):
            if not isinstance(value, bool):
                raise TypeError(f"{name}: expected bool, got {value!r}")
        if colour not in ("bgr", "rgb"):
            raise ValueError(f"colour: expected 'bgr' or 'rgb', got {colour!r}")
        self.overwrite, self.colour, self.make_dirs = overwrite, colour, make_dirs
        self._frame_name = f"frame_{colour}"
        self._check_target()
        self._writer: cv2.VideoWriter | None = None
        self._size: tuple[int, int] | None = None  # (W, H)
        self._closed = False
        self.frames_written = 0
        """Frames written so far."""

    @property
    def size(self) -> tuple[int, int] | None:
        """(width, height) of the frames in px, before padding (None before the first frame)."""
        return self._size

    def _check_target(self) -> None:
        if self.path.exists() and not self.overwrite:
            raise FileExistsError(f"{self.path} exists; pass overwrite=True to replace it")
        if not self.make_dirs and not self.path.parent.is_dir():
            raise FileNotFoundError(f"{self.path.parent} is not a directory")

    def write(self, frame: np.ndarray) -> None:
        """Append one (H, W, 3) uint8 frame in the writer's ``colour`` order (or (H, W) grey)."""
        if self._closed:
            raise RuntimeError(f"video {self.path}: write() after close()")
        img = as_bgr(frame, self._frame_name, rgb=self.colour == "rgb")  # checks type, dtype, shape
        size = (img.shape[1], img.shape[0])
        if self._writer is None:
            self._open(size)
        elif size != self._size:
            raise ValueError(f"{self._frame_name}: video {self.path} is {self._size[0]}x"
                             f"{self._size[1]}, got a {size[0]}x{size[1]} frame")
        pad_h, pad_w = img.shape[0] % 2, img.shape[1] % 2
        if pad_h or pad_w:  # MPEG-4 needs even sizes: pad rather than let the codec crop
            img = cv2.copyMakeBorder(img, 0, pad_h, 0, pad_w, cv2.BORDER_CONSTANT, value=0)
        self._writer.write(img)
        self.frames_written += 1

    def _open(self, size: tuple[int, int]) -> None:
        self._check_target()  # again: the file may have appeared since construction
        if self.make_dirs:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        even = (size[0] + size[0] % 2, size[1] + size[1] % 2)
        writer = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*"mp4v"), self.fps, even)
        if not writer.isOpened():
            raise OSError(f"video {self.path}: cv2.VideoWriter (mp4v, {size[0]}x{size[1]}, "
                          f"{self.fps} fps) could not open the file")
        self._writer, self._size = writer, size

    def close(self) -> None:
        """Finalise the file (idempotent): every frame written so far is kept."""
        if self._closed:
            return
        self._closed = True
        if self._writer is not None:
            self._writer.release()
            self._writer = None

    def __enter__(self) -> Mp4Writer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
