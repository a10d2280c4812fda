"""Counterfactual credit on the real physics engine against a plain per-robot loop oracle.

The batched transform packs all re-simulations of all envs into one SimModel call with presence
masks; the oracle calls ``physics.step`` once per counterfactual with the robot deleted from the
arrays. Both must agree to floating-point precision for rotation, transport and multi-rod, with
and without obstacles. B envs, N robots, R rods, K obstacle points.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from swarm_rl import keys as K
from swarm_rl.credit import RESCALED, CounterfactualCredit, CreditConfig, counterfactual_credit
from swarm_rl.envs import physics
from swarm_rl.envs.model import SimModel
from swarm_rl.envs.sensing import observe
from swarm_rl.envs.tasks import task_performance

FR_ROD = {"rotation": 4.0, "transport": 3.0, "multi_rod": 4.0}
# Reward tolerance: float32 rewards; deleting a robot vs masking it may reorder float sums.
RTOL, ATOL = 1e-5, 1e-5


def _params(task):
    return physics.PhysicsParams.reference(fr_rod=FR_ROD[task])


def _scene(task, rng, B=2, N=6, obstacles=False):
    """Robots packed against the rod(s) pushing, plus one far away; rods vertical."""
    R = 2 if task == "multi_rod" else 1
    rods = np.zeros((B, R, 3))
    rods[..., 2] = math.pi / 2
    if R == 2:
        rods[:, 1, 0] = 150.0
    robots = np.zeros((B, N, 3))
    team = np.zeros((B, N), np.int64)
    for b in range(B):
        for i in range(N - 1):
            r = i % R
            side = 1.0 if rng.random() < 0.5 else -1.0
            robots[b, i] = (rods[b, r, 0] + side * 6.2, rng.uniform(-45, 45),
                            (0.0 if side < 0 else math.pi) + rng.normal(0, 0.4))
            team[b, i] = r
        robots[b, N - 1] = (-300.0, 300.0, rng.uniform(0, 2 * math.pi))
    actions = rng.integers(0, 4, (B, N))
    actions[:, 0] = 1
    present = np.ones((B, N), bool)
    present[-1, 2] = False
    extra = {}
    if task == "transport":
        extra["target"] = np.array([[40.0, 20.0, 1.0]] * B)
    if task == "multi_rod":
        extra["sense"] = np.array([[1.0, -1.0]] * B)
    if obstacles:
        extra["obstacles"] = np.tile([[12.0, 40.0], [-12.0, -44.0], [5.0, 60.0]], (B, 1, 1))
    return robots, rods, actions, present, team, extra


def _packed(rods, team, rng):
    """Robots (B, N, 3) against their team's rod, facing it, at random places along it; the last
    one far away. rods (B, R, 3), team (B, N)."""
    B, N = team.shape
    robots = np.zeros((B, N, 3))
    for b in range(B):
        for i in range(N):
            X, Y, phi = rods[b, team[b, i]]
            side = 1.0 if rng.random() < 0.5 else -1.0
            s = rng.uniform(-45, 45)
            normal = phi + math.pi / 2
            robots[b, i] = (X + s * math.cos(phi) + side * 6.2 * math.cos(normal),
                            Y + s * math.sin(phi) + side * 6.2 * math.sin(normal),
                            normal + (math.pi if side > 0 else 0.0) + rng.normal(0, 0.4))
        robots[b, -1] = (-300.0, 300.0, 0.0)
    return robots


def _step_tds(task, robots, rods, actions, present, team, extra, *, seed=0):
    """A noisy real step and the root/next TensorDicts the env would write for it."""
    params = _params(task)
    robots_after, rods_after, info = physics.step(
        robots, rods, actions, params, np.random.default_rng(seed), present,
        extra.get("obstacles"), return_info=True)
    perf = task_performance(task, rods, rods_after, target=extra.get("target"),
                            sense=extra.get("sense"))
    _, touch = observe(robots_after, rods_after, cones=5, cone_angle=math.pi, present=present)
    B, N = present.shape
    t = (lambda a, dtype=None: torch.as_tensor(np.asarray(a), dtype=dtype))
    state = {"robots": t(robots), "rods": t(rods)}
    state.update({k: t(v) for k, v in extra.items()})
    root = TensorDict({K.AGENTS: TensorDict({K.ACTION: t(actions), K.PRESENT: t(present)}, [B, N]),
                       K.STATE: TensorDict(state, [B])}, [B])
    nxt = TensorDict({
        K.AGENTS: TensorDict({K.TOUCH: t(touch), K.REWARD: torch.zeros(B, N, 1),
                              K.APPLIED_ACTION: t(actions), K.TEAM: t(team)}, [B, N]),
        K.STATE: TensorDict({"robots": t(robots_after), "rods": t(rods_after),
                             "noise_key": t(info.noise_keys.view(np.int64))}, [B]),
        K.PERFORMANCE: t(perf, torch.float32),
        K.SUCCESS: torch.zeros(B, 1, dtype=torch.bool)}, [B])
    return root, nxt


def _oracle(task, robots, rods, actions, present, team, extra, perf, cand, touch, *,
            scale=10.0, bonus=0.0, guard=10.0):
    """MODEL.md §4.2 as a plain loop: one physics.step per counterfactual, robot deleted."""
    params = _params(task)
    B, N = present.shape
    out = np.zeros((B, N))

    def sim(b, keep):
        sl = slice(b, b + 1)
        obst = extra.get("obstacles")
        _, after = physics.step(robots[sl][:, keep], rods[sl], actions[sl][:, keep], params,
                                None, None, None if obst is None else obst[sl])
        return task_performance(task, rods[sl], after,
                                target=None if "target" not in extra else extra["target"][sl],
                                sense=None if "sense" not in extra else extra["sense"][sl])[0]

    for b in range(B):
        if np.where(present[b], actions[b], 0).sum() <= 0:
            continue
        pv = sim(b, present[b])
        p_wo = pv[team[b]].copy()
        for i in np.flatnonzero(cand[b] & present[b]):
            keep = present[b].copy()
            keep[i] = False
            p_wo[i] = sim(b, keep)[team[b, i]]
        for r in range(len(pv)):
            mine = team[b] == r
            ratios = np.abs(p_wo[mine & cand[b] & present[b]] / pv[r]) if pv[r] != 0 else []
            fallback = pv[r] == 0 or bool(np.any(np.asarray(ratios) >= guard))
            for i in np.flatnonzero(mine):
                c = perf[b, r] - p_wo[i] if fallback else perf[b, r] * (pv[r] - p_wo[i]) / pv[r]
                out[b, i] = scale * c + bonus * touch[b, i]
    return np.where(present, out, 0.0)


@pytest.mark.parametrize("obstacles", [False, True])
@pytest.mark.parametrize("task", ["rotation", "transport", "multi_rod"])
def test_batched_credit_equals_loop_oracle(task, obstacles):
    rng = np.random.default_rng(10)
    robots, rods, actions, present, team, extra = _scene(task, rng, obstacles=obstacles)
    root, nxt = _step_tds(task, robots, rods, actions, present, team, extra)
    transform = CounterfactualCredit(SimModel(_params(task), task), candidates="all")
    out = transform._step(root, nxt)
    perf = nxt[K.PERFORMANCE].numpy().astype(np.float64)
    touch = nxt[K.AGENTS, K.TOUCH].numpy()
    want = _oracle(task, robots, rods, actions, present, team, extra, perf,
                   np.ones_like(present), touch, bonus=0.1 if task == "transport" else 0.0)
    got = out[K.AGENTS, K.REWARD][..., 0].numpy()
    np.testing.assert_allclose(got, want, rtol=RTOL, atol=ATOL)
    assert np.abs(want).max() > 1e-3  # the scene produces real credit


def test_touch_candidates_equal_oracle_and_far_robot_gets_no_contribution():
    rng = np.random.default_rng(11)
    robots, rods, actions, present, team, extra = _scene("rotation", rng)
    root, nxt = _step_tds("rotation", robots, rods, actions, present, team, extra)
    out = CounterfactualCredit(SimModel(_params("rotation"), "rotation"))._step(root, nxt)
    touch = nxt[K.AGENTS, K.TOUCH].numpy()
    assert not touch[:, -1].any() and touch.any()
    want = _oracle("rotation", robots, rods, actions, present, team, extra,
                   nxt[K.PERFORMANCE].numpy().astype(np.float64), touch, touch)
    np.testing.assert_allclose(out[K.AGENTS, K.REWARD][..., 0].numpy(), want, rtol=RTOL, atol=ATOL)


def test_far_robot_removed_gives_exactly_no_contribution():
    rng = np.random.default_rng(12)
    robots, rods, actions, present, team, extra = _scene("rotation", rng, B=1)
    actions[0, -1] = 1  # it drives, but far from everything
    root, nxt = _step_tds("rotation", robots, rods, actions, present, team, extra)
    t = CounterfactualCredit(SimModel(_params("rotation"), "rotation"), candidates="all")
    res = t.compute(root, nxt)
    # removing it changes nothing at all: P^{\i} = P^v bit for bit
    assert res.p_without[0, -1] == res.p_virtual[0, 0]
    out = t._step(root, nxt)
    p, pv = float(nxt[K.PERFORMANCE][0, 0]), res.p_virtual[0, 0]
    no_contribution = 0.0 if bool(out[RESCALED][0, 0]) else 10.0 * (p - pv)
    assert float(out[K.AGENTS, K.REWARD][0, -1, 0]) == pytest.approx(no_contribution, abs=1e-6)
    if bool(out[RESCALED][0, 0]):
        assert float(out[K.AGENTS, K.REWARD][0, -1, 0]) == 0.0


def test_swapping_two_identical_robots_swaps_their_credit():
    rng = np.random.default_rng(13)
    robots, rods, actions, present, team, extra = _scene("rotation", rng, B=1, N=5)
    root, nxt = _step_tds("rotation", robots, rods, actions, present, team, extra)
    model = SimModel(_params("rotation"), "rotation")
    res = CounterfactualCredit(model, candidates="all").compute(root, nxt)
    perm = np.arange(5)
    perm[[0, 2]] = [2, 0]
    sw = (lambda a: a[:, perm])
    root2, nxt2 = root.clone(), nxt.clone()
    root2[K.STATE, "robots"] = torch.as_tensor(sw(robots))
    root2[K.AGENTS] = root[K.AGENTS][:, perm]
    nxt2[K.AGENTS] = nxt[K.AGENTS][:, perm]
    res2 = CounterfactualCredit(model, candidates="all").compute(root2, nxt2)
    np.testing.assert_allclose(res2.reward, sw(res.reward), rtol=1e-9, atol=1e-9)
    assert res.reward[0, 0] != pytest.approx(res.reward[0, 2])  # the two robots differ


def test_lone_pusher_gets_all_of_the_performance():
    robots = np.array([[[-6.2, 20.0, 0.0], [200.0, 0.0, 0.0], [-200.0, 50.0, 1.0]]])
    rods = np.array([[[0.0, 0.0, math.pi / 2]]])
    actions = np.array([[1, 1, 2]])
    present = np.ones((1, 3), bool)
    team = np.zeros((1, 3), np.int64)
    root, nxt = _step_tds("rotation", robots, rods, actions, present, team, {})
    out = CounterfactualCredit(SimModel(_params("rotation"), "rotation"),
                               candidates="all")._step(root, nxt)
    p = float(nxt[K.PERFORMANCE][0, 0])
    assert p > 1e-3
    np.testing.assert_allclose(out[K.AGENTS, K.REWARD][0, :, 0].numpy(), [10.0 * p, 0.0, 0.0],
                               rtol=1e-6, atol=0)


def test_replay_reproduces_the_real_step():
    rng = np.random.default_rng(14)
    robots, rods, actions, present, team, extra = _scene("rotation", rng)
    root, nxt = _step_tds("rotation", robots, rods, actions, present, team, extra, seed=5)
    model = SimModel(_params("rotation"), "rotation")
    t = CounterfactualCredit(model, candidates="all", noise="replay")
    res = t.compute(root, nxt)
    perf = nxt[K.PERFORMANCE].numpy().astype(np.float64)
    # the virtual world replays the real step: P^v = P (to float32, the TensorDict's precision)
    np.testing.assert_allclose(res.p_virtual, perf, rtol=1e-6)
    # the far robot does not interact: its counterfactual is the real step too
    np.testing.assert_allclose(res.p_without[:, -1], perf[:, 0], rtol=1e-6)
    # and with zero noise the virtual world differs from the noisy real step
    res0 = CounterfactualCredit(model, candidates="all").compute(root, nxt)
    assert not np.allclose(res0.p_virtual, perf, rtol=1e-6)


def test_passive_mode_equals_oracle_with_action_zero():
    rng = np.random.default_rng(15)
    robots, rods, actions, present, team, extra = _scene("rotation", rng, B=1, N=5)
    actions[:] = 1
    root, nxt = _step_tds("rotation", robots, rods, actions, present, team, extra)
    model = SimModel(_params("rotation"), "rotation")
    res = CounterfactualCredit(model, candidates="all", removal="passive").compute(root, nxt)
    params = _params("rotation")
    for i in range(5):
        a = actions.copy()
        a[0, i] = 0  # only robot i passive, the others keep their actions
        _, after = physics.step(robots, rods, a, params, None, present)
        assert res.p_without[0, i] == pytest.approx(
            task_performance("rotation", rods, after)[0, 0], rel=1e-12, abs=1e-15)


def test_pure_function_single_call_world_count():
    rng = np.random.default_rng(16)
    robots, rods, actions, present, team, extra = _scene("rotation", rng, B=3)
    actions[1] = 0  # no-op env
    root, nxt = _step_tds("rotation", robots, rods, actions, present, team, extra)
    touch = nxt[K.AGENTS, K.TOUCH].numpy()

    class Counting(SimModel):
        n_calls = 0

        def simulate(self, *args, **kwargs):
            Counting.n_calls += 1
            return super().simulate(*args, **kwargs)

    res = counterfactual_credit(Counting(_params("rotation"), "rotation"), CreditConfig(),
                                robots=robots, rods=rods, actions=actions, present=present,
                                performance=nxt[K.PERFORMANCE].numpy(), candidates=touch,
                                touch=touch)
    assert Counting.n_calls == 1
    assert res.n_worlds == 2 + int((touch & present)[[0, 2]].sum())
    assert (res.reward[1] == 0).all() and res.p_virtual[1, 0] == 0.0


@pytest.mark.parametrize("task,options", [("rotation", {"obstacles": "wall_close"}),
                                          ("transport", {}), ("multi_rod", {})])
def test_env_rollout_credit_equals_loop_oracle(task, options):
    from torchrl.envs import TransformedEnv
    from torchrl.envs.utils import step_mdp

    from swarm_rl.envs import make_env

    base = make_env(task, n_agents=6, num_envs=2, seed=3, **options)
    env = TransformedEnv(base, CounterfactualCredit(base.sim_model(), candidates="all"))
    start = env.reset()  # then move the robots against their rods, so that credit is not all 0
    team = start.get((K.AGENTS, K.TEAM), torch.zeros(2, 6, dtype=torch.int64)).numpy()
    start[K.ROBOTS] = torch.as_tensor(_packed(start[K.RODS].numpy(), team, np.random.default_rng(17)))
    # (the base env: TransformedEnv.reset keeps only state-spec keys, and the state is observed)
    td = base.reset(start, set_state=True)
    gen = torch.Generator().manual_seed(0)
    n_big = 0
    for t in range(3):
        td[K.AGENTS, K.ACTION] = torch.randint(0, 4, (2, 6), generator=gen)
        td = env.step(td)
        root, nxt = td, td["next"]
        extra = {k[1]: root[k].numpy() for k in (K.TARGET, K.OBSTACLES, K.SENSE)
                 if k in root.keys(True)}
        team = nxt.get((K.AGENTS, K.TEAM), torch.zeros(2, 6, dtype=torch.int64)).numpy()
        want = _oracle(task, root[K.ROBOTS].numpy(), root[K.RODS].numpy(),
                       nxt[K.AGENTS, K.APPLIED_ACTION].numpy(), root[K.AGENTS, K.PRESENT].numpy(),
                       team, extra, nxt[K.PERFORMANCE].numpy().astype(np.float64),
                       np.ones((2, 6), bool), nxt[K.AGENTS, K.TOUCH].numpy(),
                       bonus=0.1 if task == "transport" else 0.0)
        np.testing.assert_allclose(nxt[K.AGENTS, K.REWARD][..., 0].numpy(), want,
                                   rtol=RTOL, atol=ATOL)
        n_big += int((np.abs(want) > 1e-3).sum())
        td = step_mdp(td)
    assert n_big >= 6  # the robots pushed: real credit was compared
