"""Frame sources on temporary files and folders; clear errors when they are missing."""

import cv2
import numpy as np
import pytest

from swarm_rl.rigs.calibration import Calibration
from swarm_rl.rigs.camera import MicroscopeCamera
from swarm_rl.rigs.sources import (FrameSource, ImageFolderSource, SyntheticSource, VideoCaptureSource,
                                   VideoFileSource, to_gray)

CAL = Calibration(0.5, offset_um=(-16.0, 16.0))


def _frames(n=3):
    cam = MicroscopeCamera(CAL, (64, 64), seed=0)
    return [cam.render(np.array([[2.0 * k, 0.0, 0.0]])) for k in range(n)]


def test_image_folder(tmp_path):
    frames = _frames()
    for k, f in enumerate(frames):
        cv2.imwrite(str(tmp_path / f"frame_{k:03d}.png"), f)
    src = ImageFolderSource(tmp_path, fps=4.0)
    assert isinstance(src, FrameSource)
    got = list(src)
    assert [t for _, t in got] == [0.0, 0.25, 0.5]
    assert all(np.array_equal(a, b) for (a, _), b in zip(got, frames))  # PNG is lossless
    with pytest.raises(FileNotFoundError, match="does not exist"):
        ImageFolderSource(tmp_path / "nope", fps=4.0)
    with pytest.raises(FileNotFoundError, match="no images"):
        ImageFolderSource(tmp_path, fps=4.0, pattern="*.tif")


def test_video_file(tmp_path):
    path = str(tmp_path / "clip.avi")
    writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), 5.0, (64, 64), isColor=False)
    frames = _frames()
    for f in frames:
        writer.write(f)
    writer.release()
    got = list(VideoFileSource(path))
    assert len(got) == 3 and got[0][0].shape == (64, 64) and got[0][0].ndim == 2
    assert [t for _, t in got] == pytest.approx([0.0, 0.2, 0.4])
    assert np.abs(got[1][0].astype(int) - frames[1]).mean() < 4  # MJPG is lossy
    with pytest.raises(FileNotFoundError):
        VideoFileSource(tmp_path / "missing.avi")
    (tmp_path / "junk.avi").write_bytes(b"not a video")
    with pytest.raises(ValueError, match="could not be decoded"):
        VideoFileSource(tmp_path / "junk.avi")


def test_video_capture_missing_device(tmp_path):
    with pytest.raises(OSError, match="could not be opened"):
        VideoCaptureSource(str(tmp_path / "no_such_stream.mjpg"))


def test_synthetic_source_and_gray():
    cam = MicroscopeCamera(CAL, (64, 64), seed=0)
    states = [(np.array([[0.0, 0.0, 0.0]]), None), (np.array([[1.0, 0.0, 0.0]]), None)]
    got = list(SyntheticSource(cam, states, period_s=0.3, t0_s=1.0))
    assert [t for _, t in got] == pytest.approx([1.0, 1.3])
    with pytest.raises(ValueError, match="each state"):
        list(SyntheticSource(cam, [np.zeros((1, 3))]))
    bgr = np.zeros((4, 4, 3), np.uint8)
    assert to_gray(bgr).shape == (4, 4)
    with pytest.raises(ValueError):
        to_gray(np.zeros((4, 4, 2), np.uint8))
