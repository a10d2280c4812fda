"""recipes/evaluate.py --video: an MP4 of one episode, read back with OpenCV."""

import pytest

from swarm_rl.video import read_video_info


def test_video_flag_alone_writes_the_default_mp4(tiny_rotation_run, tmp_path, recipe):
    summary = recipe("evaluate").main([str(tiny_rotation_run), "--episodes", "1",
                                            "--max-steps", "7", "--num-envs", "1",
                                            "--out", str(tmp_path / "e"), "--video"])
    (path,) = tiny_rotation_run.glob("video-*.mp4")
    info = read_video_info(path)
    assert info["frames"] == summary["video_frames"] == 7  # the start + actions 1-6 (7 ends it)
    assert (info["width"], info["height"]) == (512, 512)


def test_video_path_and_stride_on_transport(tiny_transport_run, tmp_path, recipe):
    out = tmp_path / "t.mp4"
    recipe("evaluate").main([str(tiny_transport_run), "--episodes", "1", "--max-steps", "9",
                                  "--num-envs", "1", "--out", str(tmp_path / "e"),
                                  "--video", str(out), "--video-stride", "3", "--video-fps", "4"])
    info = read_video_info(out)
    assert info["frames"] == 3 and info["fps"] == pytest.approx(4.0)  # actions 0, 3, 6 (9 ends it)


def test_bad_video_settings_are_refused(tiny_rotation_run, recipe, capsys):
    with pytest.raises(SystemExit):  # tyro turns the config's ValueError into a usage error
        recipe("evaluate").main([str(tiny_rotation_run), "--video-stride", "0"])
    assert "video_stride must be >= 1, got 0" in capsys.readouterr().err.replace("\n", " ")
