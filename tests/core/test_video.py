"""Videos: fixed field of view, overlay, MP4 written and read back, GIF summaries in TensorBoard."""

import numpy as np
import pytest

from swarm_rl.models import ModelConfig, make_policy
from swarm_rl.video import (View, annotate, fixed_view, gif_bytes, read_video_info, record_episode,
                            write_video)


@pytest.fixture(scope="module")
def rotation_env():
    from swarm_rl.envs import make_env

    return make_env("rotation", n_agents=6, num_envs=2, seed=0, max_steps=12)


def test_episode_video_is_written_and_reads_back_with_the_frame_count_and_size(rotation_env, tmp_path):
    policy = make_policy(rotation_env.obs_dim, ModelConfig())
    episode = record_episode(policy, rotation_env, max_steps=9, stride=2)
    assert episode.steps == [0, 2, 4, 6, 8]  # the start, then every second action
    path = write_video(episode.frames, tmp_path / "ep.mp4", fps=5)
    info = read_video_info(path)
    assert (info["frames"], info["width"], info["height"]) == (5, 512, 512)
    assert info["fps"] == pytest.approx(5.0)


def test_episode_stops_at_the_env_episode_end(rotation_env):
    policy = make_policy(rotation_env.obs_dim, ModelConfig())
    episode = record_episode(policy, rotation_env, max_steps=100)
    assert episode.steps[-1] == 11  # max_steps=12 of the env: the 12th step ends (and resets) it


def test_the_view_is_fixed_over_the_episode(rotation_env):
    """A fixed view: the rod drawn in the first frame stays where it was when the robots move
    (the rod barely moves in a few actions), and the frame size and scale never change."""
    td = rotation_env.reset()
    view = fixed_view(td)
    assert view.extent_um == 250.0 and np.allclose(view.center_um, td["state", "rods"][0, 0, :2])
    a = rotation_env.render(0, **view.render_kwargs())
    rotation_env.rand_step(td)
    b = rotation_env.render(0, **view.render_kwargs())
    rod_a = (a == [139, 90, 43]).all(-1)
    rod_b = (b == [139, 90, 43]).all(-1)
    assert rod_a.sum() > 100 and (rod_a & rod_b).sum() > 0.8 * rod_a.sum()  # >80%: sub-um rod motion


def test_fixed_view_covers_rod_and_target():
    from swarm_rl.envs import make_env

    env = make_env("transport", n_agents=4, num_envs=1, seed=3)
    td = env.reset()
    view = fixed_view(td, margin_um=10.0, min_extent_um=1.0)
    rod, target = td["state", "rods"][0, 0].numpy(), td["state", "target"][0].numpy()
    for pose in (rod, target):
        for sign in (1, -1):
            end = pose[:2] + sign * 48.0 * np.array([np.cos(pose[2]), np.sin(pose[2])])
            assert np.all(np.abs(end - view.center_um) <= view.extent_um / 2 - 10.0 + 1e-9)


def test_annotate_draws_scale_bar_of_the_right_length():
    frame = np.full((200, 200, 3), 255, np.uint8)
    out = annotate(frame, View((0.0, 0.0), 100.0), lines=["hello"], bar_um=20)
    row = (out[200 - 14] < 50).all(-1)  # the bar's middle row
    assert 41 <= row.sum() <= 45  # 20 um at 2 px/um: 40 px + both end pixels, + up to 2 px of caps
    assert (frame == 255).all()  # a copy


@pytest.mark.parametrize("bad", [np.zeros((4, 4), np.uint8), np.zeros((4, 4, 3), np.float32)])
def test_bad_frames_are_refused(bad, tmp_path):
    with pytest.raises(ValueError, match="uint8"):
        annotate(bad, View((0, 0), 10.0))
    with pytest.raises(ValueError, match="frame 0"):
        write_video([bad], tmp_path / "x.mp4")
    with pytest.raises(ValueError, match="extent_um"):
        View((0, 0), -1.0)


def test_training_video_is_a_gif_image_summary(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from swarm_rl.monitoring import RunLogger

    frames = [np.full((16, 24, 3), v, np.uint8) for v in (0, 120, 250)]
    logger = RunLogger(tmp_path)
    logger.video("eval/video", frames, step=7)
    logger.close()
    acc = EventAccumulator(str(tmp_path / "tb")).Reload()
    (event,) = acc.Images("eval/video")
    assert event.step == 7 and (event.width, event.height) == (24, 16)
    assert event.encoded_image_string[:6] == b"GIF89a" and event.encoded_image_string == gif_bytes(frames)
