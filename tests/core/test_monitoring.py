"""Task metrics read from TensorDicts, episode bookkeeping across batches, the evaluator."""

import math

import pytest
import torch
from swarm_standin import make_standin_env
from tensordict import TensorDict

from swarm_rl.evaluation import EvalResult, evaluate, write_metrics
from swarm_rl.models import make_policy
from swarm_rl.monitoring import EpisodeTracker, positions_along_rod, transition_metrics


def _transition(robots0, rods0, robots1, rods1, touch=None, **agents):
    B, N = robots1.shape[:2]
    nxt_agents = {"reward": torch.ones(B, N, 1), **agents}
    if touch is not None:
        nxt_agents["touch"] = touch
    return TensorDict({
        "state": TensorDict({"robots": robots0, "rods": rods0}, [B]),
        "next": TensorDict({"state": TensorDict({"robots": robots1, "rods": rods1}, [B]),
                            "agents": TensorDict(nxt_agents, [B, N])}, [B]),
    }, [B])


def test_rotation_torque_and_distance_metrics():
    # Two robots at the ends of a rod along x, both heading +y: r x u = (+45)(1) and (-45)(1)
    # cancel; flipping the second one's heading makes them add up to 90 um.
    rods0 = torch.tensor([[[0.0, 0.0, math.pi - 0.01]]], dtype=torch.float64)
    rods1 = torch.tensor([[[0.0, 0.0, 0.02]]], dtype=torch.float64)  # turned by +0.03 across the wrap
    robots = torch.tensor([[[45.0, 0.0, math.pi / 2], [-45.0, 0.0, math.pi / 2]]], dtype=torch.float64)
    m = transition_metrics(_transition(robots, rods0, robots, rods1))
    assert m["abs_omega"].item() == pytest.approx(0.03)
    assert m["torque"].item() == pytest.approx(0.0, abs=1e-9)
    assert m["rod_centre_distance"].item() == pytest.approx(45.0)
    robots[0, 1, 2] = -math.pi / 2
    m = transition_metrics(_transition(robots, rods0, robots, rods1,
                                       rod_distance=torch.tensor([[3.0, 5.0]])))
    assert m["torque"].item() == pytest.approx(90.0)
    assert m["rod_distance"].item() == pytest.approx(4.0)  # the env's own distance wins
    assert m["reward"].item() == pytest.approx(1.0)


def test_positions_along_the_rod_of_touching_robots():
    rods = torch.tensor([[[10.0, 0.0, math.pi / 2]]], dtype=torch.float64)  # axis along +y
    robots = torch.tensor([[[13.0, 20.0, 0.0], [7.0, -30.0, 0.0], [50.0, 0.0, 0.0]]],
                          dtype=torch.float64)
    touch = torch.tensor([[True, True, False]])
    s = positions_along_rod(_transition(robots, rods, robots, rods, touch=touch))
    torch.testing.assert_close(s, torch.tensor([20.0, -30.0]))


def test_episode_tracker_spans_batches():
    env = make_standin_env(num_envs=2, seed=0, episode_length=5)
    tracker = EpisodeTracker()
    td = env.rollout(3, break_when_any_done=False)
    assert tracker.update(td)["length"] == []
    td = env.rollout(4, tensordict=td[:, -1]["next"].clone(), auto_reset=False,
                     break_when_any_done=False)
    finished = tracker.update(td)
    assert finished["length"] == [5.0, 5.0]  # 3 steps in the first batch + 2 in the second


def test_evaluate_counts_episodes_and_renders_the_first():
    torch.manual_seed(0)
    env = make_standin_env(num_envs=2, seed=0, episode_length=4)
    result = evaluate(make_policy(10), env, episodes=3, max_steps=10, render_frames=2,
                      render_stride=1)
    assert len(result.episodes) == 3 and all(e["length"] == 4 for e in result.episodes)
    assert len(result.frames) == 2 and result.frames[0].dtype.name == "uint8"
    assert 0 <= result.summary()["reward"] <= 1


def _unequal_episodes_env():
    """A stand-in env whose env 0 runs episodes of 2 actions and env 1 of 9; counts its steps."""
    env = make_standin_env(num_envs=2, seed=0, episode_length=100)
    env.steps_taken = 0
    step = env._step

    def _step(td):
        out = step(td)
        env.steps_taken += 1
        done = (env._count.reshape(-1) >= torch.tensor([2, 9])).reshape(2, 1)
        out.set("truncated", done)
        out.set("done", done.clone())
        return out

    env._step = _step
    return env


def test_evaluate_keeps_every_env_busy_and_counts_the_first_episodes_started():
    torch.manual_seed(0)
    env = _unequal_episodes_env()
    result = evaluate(make_policy(10), env, episodes=4, max_steps=50)
    # episodes 0 (env 0), 1 (env 1), then 2 and 3 in env 0 while env 1 is still in episode 1:
    # the long episode is counted (it started second), and the call ends when it ends
    assert [e["length"] for e in result.episodes] == [2.0, 9.0, 2.0, 2.0]
    assert env.steps_taken == 9  # not 2 rounds x 9 waiting for the slowest env


def test_evaluate_starts_a_new_episode_where_it_cut_one_at_max_steps():
    torch.manual_seed(0)
    env = make_standin_env(num_envs=1, seed=0, episode_length=5)
    result = evaluate(make_policy(10), env, episodes=3, max_steps=3)
    # without the reset after a cut, the env's own bound (5) would end the second episode at 2
    assert [e["length"] for e in result.episodes] == [3.0, 3.0, 3.0]


def test_summary_skips_nan_and_files_are_written(tmp_path):
    result = EvalResult([{"success": 1.0, "time_to_success": 10.0},
                         {"success": 0.0, "time_to_success": float("nan")}])
    summary = result.summary()
    assert summary == {"episodes": 2.0, "success": 0.5, "time_to_success": 10.0}
    write_metrics(result, tmp_path / "m.json", tmp_path / "m.csv", info={"n": 1})
    assert (tmp_path / "m.csv").read_text().splitlines()[0] == "episode,success,time_to_success"
