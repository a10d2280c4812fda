"""swarm_rl.mp4.Mp4Writer: the one MP4 writer (its BGR semantics are also tested through
rigs.view.VideoRecorder in tests/rigs/test_view.py)."""

import subprocess
import sys

import cv2
import numpy as np
import pytest

from swarm_rl.mp4 import Mp4Writer


def _first_frame(path):
    cap = cv2.VideoCapture(str(path))
    try:
        ok, frame = cap.read()
    finally:
        cap.release()
    assert ok
    return frame  # BGR


def test_rgb_frames_are_stored_in_rgb_order_and_folders_made(tmp_path):
    path = tmp_path / "a" / "b" / "v.mp4"
    frame_rgb = np.zeros((32, 48, 3), np.uint8)
    frame_rgb[..., 0] = 220  # red
    with Mp4Writer(path, 5.0, colour="rgb", make_dirs=True) as writer:
        writer.write(frame_rgb)
        assert writer.size == (48, 32)
    back_bgr = _first_frame(path)
    assert back_bgr[..., 2].mean() > 180 and back_bgr[..., 0].mean() < 40  # lossy, but red stays red


def test_overwrite_opt_in_and_no_file_without_frames(tmp_path):
    path = tmp_path / "v.mp4"
    Mp4Writer(path, 5.0).close()
    assert not path.exists()
    path.write_bytes(b"old")
    with pytest.raises(FileExistsError, match="overwrite"):
        Mp4Writer(path, 5.0)
    with Mp4Writer(path, 5.0, overwrite=True) as writer:
        writer.write(np.zeros((16, 16), np.uint8))  # grey
    assert path.read_bytes() != b"old" and writer.frames_written == 1


@pytest.mark.parametrize("kwargs, error, match", [
    (dict(fps=0.0), ValueError, "fps"), (dict(fps=True), ValueError, "fps"),
    (dict(colour="bgra"), ValueError, "colour"), (dict(overwrite=1), TypeError, "overwrite"),
    (dict(make_dirs="yes"), TypeError, "make_dirs"),
])
def test_bad_arguments_are_refused(tmp_path, kwargs, error, match):
    kwargs = {"fps": 5.0, **kwargs}
    with pytest.raises(error, match=match):
        Mp4Writer(tmp_path / "v.mp4", **kwargs)
    with pytest.raises(FileNotFoundError):
        Mp4Writer(tmp_path / "missing" / "v.mp4", 5.0)


def test_bad_frames_name_the_colour_order(tmp_path):
    with Mp4Writer(tmp_path / "v.mp4", 5.0, colour="rgb") as writer:
        with pytest.raises(ValueError, match="frame_rgb"):
            writer.write(np.zeros((4, 4, 4), np.uint8))
        with pytest.raises(TypeError, match="uint8"):
            writer.write(np.zeros((4, 4, 3), np.float32))


def test_module_loads_no_torch():
    code = "import sys, swarm_rl.mp4; assert 'torch' not in sys.modules, 'torch loaded'"
    subprocess.run([sys.executable, "-c", code], check=True)
