"""Env contract: specs, seeding, partial and given-state resets, termination, rewards, collectors.

Physics (900 substeps per action) is the cost here, so the tests use few robots, few envs and
short rollouts.
"""

from __future__ import annotations

import functools
import subprocess
import sys

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs import ParallelEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs, step_mdp

from swarm_rl import keys as K
from swarm_rl.envs import SimModel, SwarmEnv, make_env
from swarm_rl.envs.physics import step
from swarm_rl.envs.transforms import MalfunctionTransform

SPEC_CASES = [
    ("rotation", {}),
    ("transport", {}),
    ("transport", {"obstacles": "random"}),
    ("transport", {"obstacles": "target_across_tube", "obstacle_vision": False, "success": "every"}),
    ("rotation", {"obstacles": "wall_close", "arena": True}),
    ("rotation", {"physics": "experiment", "noise": False}),
    ("multi_rod", {}),
    ("multi_rod", {"group_map": "teams", "n_rods": 2, "sense_in_obs": False}),
]


def random_policy(env: SwarmEnv, seed: int):
    """A reproducible random policy over every agent group (independent of torch's global RNG)."""
    gen = torch.Generator().manual_seed(seed)

    def policy(td):
        for group, agents in env.group_map.items():
            td.set((group, K.ACTION), torch.randint(0, 4, (env.num_envs, len(agents)), generator=gen))
        return td

    return policy


def constant_policy(env: SwarmEnv, action: int = 0):
    def policy(td):
        for group, agents in env.group_map.items():
            td.set((group, K.ACTION), torch.full((env.num_envs, len(agents)), action, dtype=torch.int64))
        return td

    return policy


def state_td(env: SwarmEnv, robots, rods, **extra) -> TensorDict:
    """A reset TensorDict carrying a given physical state for every env."""
    state = {"robots": torch.as_tensor(robots, dtype=torch.float64),
             "rods": torch.as_tensor(rods, dtype=torch.float64)}
    state.update({k: torch.as_tensor(v) for k, v in extra.items()})
    return TensorDict({K.STATE: TensorDict(state, batch_size=env.batch_size)}, batch_size=env.batch_size)


@pytest.mark.parametrize("task, options", SPEC_CASES)
def test_check_env_specs(task, options):
    env = make_env(task, n_agents=6, num_envs=2, seed=0, **options)
    check_env_specs(env, seed=0)


def test_keys_shapes_and_dtypes():
    env = make_env("transport", n_agents=5, num_envs=3, seed=0, obstacles="random")
    td = env.rollout(2, random_policy(env, 0))
    nxt = td["next"]
    assert env.obs_dim == 40  # robots, rod, target, obstacles: 4 blocks of 10 cones
    expect = {
        (K.AGENTS, K.OBSERVATION): ((3, 2, 5, 40), torch.float32),
        (K.AGENTS, K.REWARD): ((3, 2, 5, 1), torch.float32),
        (K.AGENTS, K.TEAM_REWARD): ((3, 2, 5, 1), torch.float32),
        (K.AGENTS, K.PRESENT): ((3, 2, 5), torch.bool),
        (K.AGENTS, K.TOUCH): ((3, 2, 5), torch.bool),
        (K.AGENTS, K.OVERRIDDEN): ((3, 2, 5), torch.bool),
        (K.AGENTS, K.ROD_DISTANCE): ((3, 2, 5), torch.float32),
        (K.AGENTS, K.APPLIED_ACTION): ((3, 2, 5), torch.int64),
        K.ROBOTS: ((3, 2, 5, 3), torch.float64),
        K.RODS: ((3, 2, 1, 3), torch.float64),
        K.TARGET: ((3, 2, 3), torch.float64),
        K.OBSTACLES: ((3, 2, 7, 2), torch.float64),
        K.NOISE_KEY: ((3, 2), torch.int64),
        K.PERFORMANCE: ((3, 2, 1), torch.float32),
        K.SUCCESS: ((3, 2, 1), torch.bool),
        "done": ((3, 2, 1), torch.bool),
        "terminated": ((3, 2, 1), torch.bool),
        "truncated": ((3, 2, 1), torch.bool),
    }
    for key, (shape, dtype) in expect.items():
        assert nxt[key].shape == shape and nxt[key].dtype == dtype, key
    assert td[K.AGENTS, K.ACTION].shape == (3, 2, 5)
    assert (td[K.NOISE_KEY][:, 0] == 0).all() and (nxt[K.NOISE_KEY] != 0).all()
    assert "reward" not in env.reset()[K.AGENTS].keys()  # rewards come with steps only


def test_seeded_rollouts_reproduce_exactly():
    def run(seed):
        env = make_env("rotation", n_agents=6, num_envs=2, seed=seed)
        return env.rollout(4, random_policy(env, 1))

    a, b, c = run(3), run(3), run(4)
    assert (a == b).all()
    assert not torch.equal(a["next", K.ROBOTS], c["next", K.ROBOTS])
    env = make_env("rotation", n_agents=6, num_envs=2, seed=9)
    env.set_seed(3)
    assert (env.rollout(4, random_policy(env, 1)) == a).all()


def test_partial_reset_changes_only_marked_envs():
    env = make_env("rotation", n_agents=5, num_envs=3, seed=0, max_steps=3)
    td = env.reset()
    for _ in range(2):
        td = step_mdp(env.step(random_policy(env, 0)(td)))
    before = td.clone()
    td.set("_reset", torch.tensor([[True], [False], [True]]))
    after = env.reset(td, set_state=False)
    for key in (K.ROBOTS, K.RODS, (K.AGENTS, K.OBSERVATION)):
        assert torch.equal(after[key][1], before[key][1]), key
    for key in (K.ROBOTS, (K.AGENTS, K.OBSERVATION)):  # (the rod may not have moved yet)
        assert not torch.equal(after[key][0], before[key][0]), key
        assert not torch.equal(after[key][2], before[key][2]), key
    # the step counters restarted only for envs 0 and 2: env 1 truncates one step later
    nxt = env.step(random_policy(env, 1)(after))["next"]
    assert nxt["truncated"].squeeze(-1).tolist() == [False, True, False]


def test_partial_reset_leaves_other_envs_random_streams_alone():
    def final_state(reset_env0: bool):
        env = make_env("rotation", n_agents=4, num_envs=2, seed=5)
        td = env.reset()
        td = step_mdp(env.step(constant_policy(env, 1)(td)))
        if reset_env0:
            td.set("_reset", torch.tensor([[True], [False]]))
            td = env.reset(td, set_state=False)
        return env.step(constant_policy(env, 1)(td))["next", K.ROBOTS][1]

    assert torch.equal(final_state(False), final_state(True))


def test_reset_from_a_given_state_starts_exactly_there():
    env = make_env("rotation", n_agents=3, num_envs=2, seed=0, noise=False)
    robots = np.array([[[-8.0, 10.0, 0.0], [30.0, 0.0, np.pi], [0.0, 80.0, 1.0]]] * 2)
    robots[1, :, 1] -= 20.0
    rods = np.array([[[0.0, 0.0, np.pi / 2]], [[5.0, 0.0, 2.0]]])
    td = env.reset(state_td(env, robots, rods), set_state=True)
    np.testing.assert_array_equal(td[K.ROBOTS].numpy(), robots)
    np.testing.assert_array_equal(td[K.RODS].numpy(), rods)
    nxt = env.step(constant_policy(env, 1)(td))["next"]
    want_robots, want_rods = step(robots, rods, np.ones((2, 3), dtype=np.int64), env.params)
    np.testing.assert_array_equal(nxt[K.ROBOTS].numpy(), want_robots)
    np.testing.assert_array_equal(nxt[K.RODS].numpy(), want_rods)
    # a plain reset(td) honours the state too (TorchRL's transition behaviour, with its warning)
    with pytest.warns(FutureWarning, match="set_state"):
        td = env.reset(state_td(env, robots, rods))
    np.testing.assert_array_equal(td[K.ROBOTS].numpy(), robots)
    # the same through a transform stack (set_state=True is forwarded to the base env)
    tenv = TransformedEnv(make_env("rotation", n_agents=3, num_envs=2, seed=0), MalfunctionTransform(0.0))
    np.testing.assert_array_equal(tenv.reset(state_td(tenv, robots, rods), set_state=True)[K.ROBOTS].numpy(),
                                  robots)
    with pytest.raises(ValueError, match="shape"):
        env.reset(state_td(env, robots[:, :2], rods), set_state=True)


def test_noise_key_replays_the_step_through_the_sim_model():
    env = make_env("transport", n_agents=6, num_envs=2, seed=1, obstacles="random")
    model = env.sim_model()
    assert isinstance(model, SimModel) and model.records_noise
    td = env.rollout(3, random_policy(env, 2))
    root, nxt = td[:, -1], td["next"][:, -1]
    args = (root[K.ROBOTS].numpy(), root[K.RODS].numpy(), nxt[K.AGENTS, K.APPLIED_ACTION].numpy())
    kwargs = dict(present=root[K.AGENTS, K.PRESENT].numpy(), obstacles=root[K.OBSTACLES].numpy())
    robots, rods = model.simulate(*args, noise_keys=nxt[K.NOISE_KEY].numpy(), return_robots=True, **kwargs)
    np.testing.assert_array_equal(robots, nxt[K.ROBOTS].numpy())  # bit-exact
    np.testing.assert_array_equal(rods, nxt[K.RODS].numpy())
    perf = model.performance(root[K.RODS].numpy(), rods, target=root[K.TARGET].numpy())
    np.testing.assert_allclose(perf, nxt[K.PERFORMANCE].numpy(), rtol=1e-6)  # float32 storage
    noiseless, _ = model.simulate(*args, return_robots=True, **kwargs)
    assert not np.array_equal(noiseless, robots)
    # a key of 0 marks a noiseless step: mixed batches replay world by world
    keys = nxt[K.NOISE_KEY].numpy().copy()
    keys[1] = 0
    mixed, _ = model.simulate(*args, noise_keys=keys, return_robots=True, **kwargs)
    np.testing.assert_array_equal(mixed[0], robots[0])
    np.testing.assert_array_equal(mixed[1], noiseless[1])
    quiet = make_env("rotation", n_agents=2, num_envs=1, seed=0, noise=False)
    assert (quiet.rollout(2, random_policy(quiet, 0))["next", K.NOISE_KEY] == 0).all()


def test_noise_keys_are_nonzero_and_each_env_draws_from_its_own_generator():
    env, twin = (make_env("rotation", n_agents=2, num_envs=3, seed=4) for _ in range(2))
    env.reset()
    twin.reset()

    class ZeroFirst:  # a bit generator whose first raw draw is 0 (a noiseless-step marker)
        def __init__(self):
            self.draws = iter([0, 0, 7])
            self.bit_generator = self

        def random_raw(self):
            return next(self.draws)

    expected = twin._draw_keys()
    env._rngs[1] = ZeroFirst()
    keys = env._draw_keys()
    assert keys.dtype == np.uint64 and (expected != 0).all()
    assert keys.tolist() == [expected[0], 7, expected[2]]  # zeros drawn again, env by env


def test_team_reward_is_100_times_the_performance():
    env = make_env("rotation", n_agents=5, num_envs=2, seed=0)
    nxt = env.rollout(2, random_policy(env, 0))["next"]
    want = 100.0 * nxt[K.PERFORMANCE].unsqueeze(-2).expand(-1, -1, 5, 1)
    torch.testing.assert_close(nxt[K.AGENTS, K.REWARD], want)
    torch.testing.assert_close(nxt[K.AGENTS, K.TEAM_REWARD], want)
    assert (nxt[K.PERFORMANCE] >= 0).all()


def test_multi_rod_teams_senses_and_rewards():
    env = make_env("multi_rod", n_agents=7, num_envs=2, seed=0, n_rods=2, senses=(1, -1))
    assert env.obs_dim == 11  # robots, own rod, sense
    td = env.rollout(2, random_policy(env, 0))
    nxt = td["next"]
    team = nxt[K.AGENTS, K.TEAM][0, 0]
    assert team.tolist() == [0, 0, 0, 0, 1, 1, 1]
    np.testing.assert_array_equal(nxt[K.SENSE][0, 0].numpy(), [1.0, -1.0])
    assert nxt[K.PERFORMANCE].shape == (2, 2, 2)
    torch.testing.assert_close(nxt[K.AGENTS, K.REWARD][..., 0], 100.0 * nxt[K.PERFORMANCE][..., team])
    np.testing.assert_array_equal(nxt[K.AGENTS, K.OBSERVATION][0, 0, :, -1].numpy(),
                                  [1, 1, 1, 1, -1, -1, -1])
    model = env.sim_model()
    perf = model.performance(td[K.RODS][:, -1].numpy(), nxt[K.RODS][:, -1].numpy(),
                             sense=td[K.SENSE][:, -1].numpy())
    np.testing.assert_allclose(perf, nxt[K.PERFORMANCE][:, -1].numpy(), rtol=1e-6)

    teams = make_env("multi_rod", n_agents=7, num_envs=2, seed=0, n_rods=2, group_map="teams")
    assert {g: len(a) for g, a in teams.group_map.items()} == {"team0": 4, "team1": 3}
    nxt = teams.rollout(1, random_policy(teams, 0))["next"]
    assert nxt["team0", K.REWARD].shape == (2, 1, 4, 1) and nxt["team1", K.OBSERVATION].shape == (2, 1, 3, 11)
    assert (nxt["team1", K.TEAM] == 1).all()


def test_transport_terminates_on_success_and_criteria_differ():
    far = np.array([[[200.0, 200.0, 0.0], [-200.0, 200.0, 0.0]]])  # nowhere near the rod
    target = np.array([[50.0, 0.0, np.pi / 2]])
    for criterion, tilt, succeeds in [("mean", 0.0, True), ("mean", 0.2, True), ("every", 0.2, False),
                                      ("every", 0.0, True)]:
        env = make_env("transport", n_agents=2, num_envs=1, seed=0, noise=False, success=criterion)
        rods = np.array([[[47.0, 0.0, np.pi / 2 + tilt]]])  # 3 um beside the target, maybe tilted
        td = env.reset(state_td(env, far, rods, target=target), set_state=True)
        nxt = env.step(constant_policy(env, 0)(td))["next"]
        assert nxt[K.SUCCESS].item() is succeeds, (criterion, tilt)
        assert nxt["terminated"].item() is succeeds and nxt["done"].item() is succeeds
        assert not nxt["truncated"].item()
        assert env.sim_model().success(nxt[K.RODS].numpy(), target=target).item() is succeeds


def test_episodes_truncate_at_max_steps():
    env = make_env("rotation", n_agents=3, num_envs=2, seed=0, max_steps=3)
    td = env.rollout(10, random_policy(env, 0))  # stops at the first done
    assert td.shape == (2, 3)
    assert td["next", "truncated"][:, -1].all() and not td["next", "truncated"][:, :-1].any()
    assert not td["next", "terminated"].any()
    env = make_env("transport", n_agents=3, num_envs=1, seed=0, max_steps=2)
    td = env.rollout(10, random_policy(env, 0))
    assert td.shape == (1, 2) and td["next", "truncated"][0, -1].item()


def test_arena_overrides_robots_at_the_edge():
    env = make_env("rotation", n_agents=3, num_envs=1, seed=0, noise=False, arena=True)
    robots = np.array([[[295.0, 0.0, np.pi],  # at the edge, facing in: driven forward
                        [295.0, 50.0, 0.0],  # at the edge, facing out: turned (right is shorter)
                        [100.0, 0.0, 0.0]]])  # inside: the policy's action
    td = env.reset(state_td(env, robots, [[[0.0, 0.0, np.pi / 2]]]), set_state=True)
    nxt = env.step(constant_policy(env, 0)(td))["next"]
    assert nxt[K.AGENTS, K.APPLIED_ACTION][0].tolist() == [1, 3, 0]
    assert nxt[K.AGENTS, K.OVERRIDDEN][0].tolist() == [True, True, False]
    assert nxt[K.ROBOTS][0, 0, 0] < 295.0  # moved inward


def test_malfunction_transform():
    t = MalfunctionTransform(0.3, seed=0)
    sentinel = torch.full((4, 10), -1)
    changed = (t.corrupt(sentinel) != -1).sum(-1)
    assert changed.tolist() == [3, 3, 3, 3]  # exactly round(p N) per env, a fresh set each call
    assert not torch.equal(t.corrupt(sentinel), t.corrupt(sentinel))
    env = TransformedEnv(make_env("rotation", n_agents=8, num_envs=2, seed=0), MalfunctionTransform(1.0, seed=0))
    check_env_specs(env, seed=0)
    td = env.rollout(3, constant_policy(env.base_env, 0))
    assert (td[K.AGENTS, K.ACTION] == 0).all()  # the policy's actions stay in the rollout
    applied = td["next", K.AGENTS, K.APPLIED_ACTION]
    assert (applied != 0).float().mean() > 0.5  # ~3/4 of uniform random actions are nonzero
    with pytest.raises(ValueError, match="p must be"):
        MalfunctionTransform(1.5)


def test_collector_rollout():
    collector = Collector(functools.partial(make_env, "rotation", n_agents=4, num_envs=2, seed=0),
                          policy=None, frames_per_batch=4, total_frames=8)
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2
    for batch in batches:
        assert batch["next", K.AGENTS, K.REWARD].shape == (2, 2, 4, 1)
        assert batch["next", K.ROBOTS].shape == (2, 2, 4, 3)


def test_multi_sync_collector_with_two_workers():
    factory = functools.partial(make_env, "transport", n_agents=3, num_envs=1)
    collector = MultiSyncCollector([factory, factory], policy=None, frames_per_batch=4, total_frames=8)
    collector.set_seed(0)
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2
    assert batches[0]["next", K.AGENTS, K.OBSERVATION].shape[-2:] == (3, 30)
    assert batches[0]["next", K.AGENTS, K.OBSERVATION].numel() == 4 * 3 * 30


@pytest.mark.slow
def test_parallel_env_auto_resets_start_fresh():
    factory = functools.partial(make_env, "rotation", n_agents=4, num_envs=2, seed=0, max_steps=2)
    env = ParallelEnv(2, factory)
    collector = Collector(env, None, frames_per_batch=12, total_frames=12)
    batch = next(iter(collector))
    collector.shutdown()
    x = batch[K.ROBOTS][..., 0]  # start grid sites have x = 5 mod 10
    assert batch["next", "truncated"][..., 1, 0].all()
    assert ((x[..., 2, :] % 10 - 5).abs() < 1e-9).all() and ((x[..., 1, :] % 10 - 5).abs() > 1e-9).any()


@pytest.mark.parametrize("n", [1, 1000])
def test_any_swarm_size_has_the_same_observation_size(n):
    env = make_env("rotation", n_agents=n, num_envs=1, seed=0)
    nxt = env.rollout(1, random_policy(env, 0))["next"]
    assert nxt[K.AGENTS, K.OBSERVATION].shape == (1, 1, n, 10)


def test_make_env_options_and_errors():
    assert make_env("rotation", n_agents=2).params.fr_rod == 4.0  # MODEL.md §8 per task
    assert make_env("transport", n_agents=2).params.fr_rod == 3.0
    env = make_env("transport", n_agents=2, physics="experiment", fr_rod=5.0, n_substeps=100)
    assert (env.params.name, env.params.fr_rod, env.params.n_substeps) == ("experiment", 5.0, 100)
    with pytest.raises(ValueError, match="valid tasks"):
        make_env("spin", n_agents=2)
    with pytest.raises(ValueError, match="max_steps"):  # the message lists the valid options
        make_env("rotation", n_agents=2, max_step=5)
    with pytest.raises(ValueError, match="unknown option"):
        make_env("rotation", n_agents=2, n_rods=2)  # a multi_rod option
    with pytest.raises(ValueError, match="physics must be"):
        make_env("rotation", n_agents=2, physics="lab")
    with pytest.raises(ValueError, match="success"):
        make_env("transport", n_agents=2, success="median")
    with pytest.raises(ValueError, match="n_agents"):
        make_env("rotation", n_agents=1001)
    with pytest.raises(ValueError, match="num_envs"):
        make_env("rotation", n_agents=2, num_envs=0)
    with pytest.raises(ValueError, match="unknown SimModel option"):
        SimModel(env.params, "rotation", success="mean")
    with pytest.raises(RuntimeError, match="before reset"):
        make_env("rotation", n_agents=2).step(constant_policy(env, 0)(TensorDict({}, [1])))


def test_render_returns_an_rgb_frame():
    env = make_env("transport", n_agents=5, num_envs=2, seed=0, obstacles="wall", arena=True)
    env.reset()
    frame = env.render(1, size_px=128)
    assert frame.shape == (128, 128, 3) and frame.dtype == np.uint8 and frame.min() < 255
    with pytest.raises(IndexError):
        env.render(2)


def test_importing_the_physics_does_not_load_torch():
    code = ("import sys, swarm_rl.envs.physics, swarm_rl.envs.sensing, swarm_rl.envs.tasks, "
            "swarm_rl.envs.model; assert 'torch' not in sys.modules, 'torch loaded'; "
            "import swarm_rl.envs as e; e.make_env; assert 'torch' in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True)
