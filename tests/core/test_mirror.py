"""The mirror wrapper is exact: on the mirror image of a world, the mirrored policy makes the
mirror image of the policy's choice (observations from the real perception, envs.sensing)."""

import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

import swarm_rl
from swarm_rl.envs.sensing import observe
from swarm_rl.envs.tasks import start_grid
from swarm_rl.mirror import MIRROR_KEY, MirroredPolicy, ObservationLayout, mirror_observation, swap_turns
from swarm_rl.models import make_policy

ROTATION = ObservationLayout(cones=5, blocks=2)


def _world(seed, n=30):
    """One world (1, N, 3) robots around two rods (1, 2, 3), robots jittered off the grid."""
    rng = np.random.default_rng(seed)
    robots = start_grid(n, rng)[None]
    robots[..., :2] += rng.normal(0.0, 3.0, (1, n, 2))
    rods = np.array([[[rng.normal(0, 5), rng.normal(0, 5), rng.uniform(0, 2 * np.pi)],
                      [150.0, 20.0, 0.3]]])
    return robots, rods, rng.integers(0, 2, n)


def _reflect_x(poses):
    """Reflection across the x axis: (x, y, theta) -> (x, -y, -theta); exact in floating point."""
    return poses * np.array([1.0, -1.0, -1.0])


def _reversed(obs, cones):
    return obs.reshape(*obs.shape[:-1], -1, cones)[..., ::-1].reshape(obs.shape)


@pytest.mark.parametrize("cones, cone_angle, with_target", [(5, math.pi, False), (10, 6.2832, True)])
def test_observation_of_the_mirrored_world_is_the_reversed_observation(cones, cone_angle, with_target):
    # This pins the cone layout the wrapper assumes: cone k <-> cone K-1-k within every block.
    for seed in range(5):
        robots, rods, team = _world(seed)
        target = np.array([[40.0, -25.0, 1.1]]) if with_target else None
        obs, touch = observe(robots, rods, cones=cones, cone_angle=cone_angle, team=team, target=target)
        obs_m, touch_m = observe(_reflect_x(robots), _reflect_x(rods), cones=cones,
                                 cone_angle=cone_angle, team=team,
                                 target=None if target is None else _reflect_x(target))
        # exact: negating y and theta is exact, and the perception is odd in the bearing bit for bit
        np.testing.assert_array_equal(obs_m, _reversed(obs, cones))
        np.testing.assert_array_equal(touch_m, touch)
        layout = ObservationLayout(cones=cones, blocks=obs.shape[-1] // cones)
        np.testing.assert_array_equal(mirror_observation(torch.from_numpy(obs), layout).numpy(), obs_m)


def test_reflection_across_any_line_reverses_the_cones():
    robots, rods, team = _world(7)
    angle, point = 0.7, np.array([12.0, -30.0])

    def reflect(poses):  # across the line through `point` at `angle`
        c, s = math.cos(2 * angle), math.sin(2 * angle)
        rel = poses[..., :2] - point
        xy = np.stack([c * rel[..., 0] + s * rel[..., 1], s * rel[..., 0] - c * rel[..., 1]], -1) + point
        return np.concatenate([xy, (2 * angle - poses[..., 2])[..., None]], -1)

    obs, _ = observe(robots, rods, cones=5, cone_angle=math.pi, team=team)
    obs_m, _ = observe(reflect(robots), reflect(rods), cones=5, cone_angle=math.pi, team=team)
    # float rounding of the reflected coordinates (~1e-13 um) moves cone weights continuously;
    # 1e-5 is far above that and far below any cone value that matters
    np.testing.assert_allclose(obs_m, _reversed(obs, 5), rtol=0, atol=1e-5)


def _policy(seed):
    torch.manual_seed(seed)
    return make_policy(10)


def _td(obs, mask=None):
    agents = {"observation": torch.as_tensor(obs)}
    if mask is not None:
        agents["mirror"] = torch.as_tensor(mask)
    n = obs.shape[1]
    return TensorDict({"agents": TensorDict(agents, [1, n])}, [1])


@pytest.mark.parametrize("mode", [ExplorationType.DETERMINISTIC, ExplorationType.RANDOM])
def test_mirrored_policy_on_the_mirrored_world_makes_the_mirrored_choice(mode):
    policy = _policy(0)
    mirrored = MirroredPolicy(policy, ROTATION, mask_key=None)
    robots, rods, team = _world(3)
    obs, _ = observe(robots, rods, cones=5, cone_angle=math.pi, team=team)
    obs_m, _ = observe(_reflect_x(robots), _reflect_x(rods), cones=5, cone_angle=math.pi, team=team)
    turns = 0
    with torch.no_grad(), set_exploration_type(mode):
        for seed in range(5):
            torch.manual_seed(seed)
            plain = policy(_td(obs))
            torch.manual_seed(seed)
            out = mirrored(_td(obs_m))
            a = plain["agents", "action"]
            torch.testing.assert_close(out["agents", "action"], swap_turns(a), rtol=0, atol=0)
            torch.testing.assert_close(out["agents", "action_log_prob"], plain["agents", "action_log_prob"],
                                       rtol=0, atol=0)
            torch.testing.assert_close(out["agents", "logits"], plain["agents", "logits"][..., [0, 1, 3, 2]],
                                       rtol=0, atol=0)
            np.testing.assert_array_equal(out["agents", "observation"].numpy(), obs_m)  # left as it came
            turns += int((a >= 2).sum())
    assert turns > 0, "the policy chose no turn: the swap was not exercised"


def test_the_mask_selects_which_robots_are_mirrored():
    policy = _policy(1)
    wrapper = swarm_rl.MirroredPolicy(policy, ROTATION)  # reads MIRROR_KEY
    robots, rods, team = _world(4)
    obs, _ = observe(robots, rods, cones=5, cone_angle=math.pi, team=team)
    obs_m, _ = observe(_reflect_x(robots), _reflect_x(rods), cones=5, cone_angle=math.pi, team=team)
    mask = np.arange(30)[None] % 3 == 0
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        on_world = policy(_td(obs))["agents", "action"]
        on_mirror = policy(_td(obs_m))["agents", "action"]
        out = wrapper(_td(obs_m, mask))["agents", "action"]
    m = torch.from_numpy(mask)
    torch.testing.assert_close(out[m], swap_turns(on_world)[m], rtol=0, atol=0)
    torch.testing.assert_close(out[~m], on_mirror[~m], rtol=0, atol=0)


def test_layout_permutation_and_trailing_inputs():
    layout = ObservationLayout(cones=3, blocks=2, trailing=("pseudoscalar", "scalar"))
    obs = torch.arange(8.0)[None]
    mirrored = mirror_observation(obs, layout)
    torch.testing.assert_close(mirrored, torch.tensor([[2.0, 1.0, 0.0, 5.0, 4.0, 3.0, -6.0, 7.0]]))
    torch.testing.assert_close(mirror_observation(mirrored, layout), obs)  # an involution
    assert layout.obs_dim == 8
    torch.testing.assert_close(swap_turns(torch.tensor([0, 1, 2, 3])), torch.tensor([0, 1, 3, 2]))


def test_bad_input_is_refused_clearly():
    with pytest.raises(ValueError, match="cones"):
        ObservationLayout(cones=0, blocks=2)
    with pytest.raises(ValueError, match="trailing"):
        ObservationLayout(cones=5, blocks=2, trailing=("sense",))
    with pytest.raises(ValueError, match="11 inputs.*10"):
        mirror_observation(torch.zeros(1, 11), ROTATION)
    wrapper = MirroredPolicy(_policy(0), ROTATION)
    with pytest.raises(KeyError, match="mirror"):
        wrapper(_td(np.zeros((1, 3, 10), np.float32)))
    with pytest.raises(TypeError, match="bool"):
        wrapper(_td(np.zeros((1, 3, 10), np.float32), np.zeros((1, 3), np.int64)))
    td = _td(np.zeros((1, 3, 10), np.float32))
    td["flags"] = torch.zeros(1, dtype=torch.bool)  # a root entry: [B], not [B, N]
    with pytest.raises(ValueError, match="shape"):
        MirroredPolicy(_policy(0), ROTATION, mask_key="flags")(td)
    assert MIRROR_KEY == ("agents", "mirror")
