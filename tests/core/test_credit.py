"""Contract of the reward transforms on hand-built TensorDicts with a stub physics model.

The stub is a cheap deterministic model with the ResimModel interface (it lays the request out
with ``CounterfactualRequest.worlds()`` and simulates it in one call), so the counterfactual
bookkeeping (packing, guard, removal modes, success and no-op rules) is checked against a plain
per-robot loop without the 900-substep engine. The physics-backed oracle tests are in
test_credit_physics.py, the env-backed ones in test_credit_env.py. B envs, N robots, R rods.
"""

from __future__ import annotations

import dataclasses
import math
import pickle

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from swarm_rl import keys as K
from swarm_rl.credit import (
    COMPUTED,
    N_CANDIDATES,
    P_VIRTUAL,
    RESCALED,
    CounterfactualCredit,
    CreditConfig,
    ResimModel,
    TeamReward,
    TorqueReward,
    counterfactual_credit,
    make_reward,
)


class StubModel:
    """Rod angle turns by sum_i w_i(action_i) * lever_i / (1 + 0.2 * n_present): robots push
    with a lever (their x), stationary robots only add drag, so "passive" differs from "remove".
    Rod centre moves with the summed forward pushes (for the transport-like performance)."""

    def __init__(self, records_noise=True):
        self.records_noise = records_noise
        self.calls = []

    def __repr__(self):
        return "StubModel()"

    def counterfactual_performance(self, request):
        w = request.worlds()
        after = self.simulate(w.robots, w.rods, w.actions, present=w.present,
                              obstacles=w.obstacles, noise_keys=w.noise_keys)
        return w.split(self.performance(w.rods, after, target=w.target, sense=w.sense))

    def simulate(self, robots, rods, actions, *, present=None, obstacles=None, noise_keys=None):
        self.calls.append(dict(W=robots.shape[0], present=present.copy(), actions=actions.copy(),
                               noise_keys=None if noise_keys is None else noise_keys.copy()))
        push = np.select([actions == 1, actions == 2, actions == 3], [1.0, 0.5, -0.5], 0.0)
        push = push * present
        drag = 1.0 + 0.2 * present.sum(-1)  # (W,)
        out = rods.copy()
        out[..., 2] += (push * robots[..., 0] * 0.01).sum(-1)[:, None] / drag[:, None]
        out[..., 0] += (push * 0.1).sum(-1)[:, None] / drag[:, None]
        if noise_keys is not None:
            out[..., 2] += 1e-3 * (noise_keys % 7)[:, None]
        return out

    def performance(self, rods_before, rods_after, *, target=None, sense=None):
        if target is not None:  # transport-like: decrease of the x distance to the target
            return (np.abs(rods_before[..., 0] - target[:, None, 0])
                    - np.abs(rods_after[..., 0] - target[:, None, 0]))
        dphi = rods_after[..., 2] - rods_before[..., 2]
        return dphi * sense if sense is not None else np.abs(dphi)

    def success(self, rods, *, target):
        return np.abs(rods[:, 0, 0] - target[:, 0]) < 1.0


def _td(robots, rods, actions, present=None, *, team=None, sense=None, target=None, touch=None,
        success=None, rod_distance=None, noise_key=None, model=None, obs=None):
    """Root and next TensorDicts of one step as the env writes them, with the stub's real step."""
    model = model or StubModel()
    robots = np.asarray(robots, np.float64)
    rods = np.asarray(rods, np.float64)
    B, N = robots.shape[:2]
    actions = np.asarray(actions, np.int64)
    present = np.ones((B, N), bool) if present is None else np.asarray(present, bool)
    rods_after = model.simulate(robots, rods, actions, present=present)
    model.calls.clear()
    perf = model.performance(rods, rods_after, target=target,
                             sense=None if sense is None else np.asarray(sense, np.float64))
    touch = np.abs(robots[..., 0]) < 10 if touch is None else np.asarray(touch, bool)
    agents = {K.ACTION: torch.as_tensor(actions), K.PRESENT: torch.as_tensor(present)}
    state = {"robots": torch.as_tensor(robots), "rods": torch.as_tensor(rods)}
    if target is not None:
        state["target"] = torch.as_tensor(np.asarray(target, np.float64))
    if sense is not None:
        state["sense"] = torch.as_tensor(np.asarray(sense, np.float32))
    root = TensorDict({K.AGENTS: TensorDict(agents, [B, N]), K.STATE: TensorDict(state, [B])}, [B])
    nagents = {K.TOUCH: torch.as_tensor(touch), K.REWARD: torch.full((B, N, 1), -7.0),
               K.APPLIED_ACTION: torch.as_tensor(actions), K.PRESENT: torch.as_tensor(present)}
    if team is not None:
        nagents[K.TEAM] = torch.as_tensor(np.asarray(team, np.int64))
    if rod_distance is not None:
        nagents[K.ROD_DISTANCE] = torch.as_tensor(np.asarray(rod_distance, np.float32))
    if obs is not None:
        nagents[K.OBSERVATION] = torch.as_tensor(np.asarray(obs, np.float32))
    nstate = {"robots": torch.as_tensor(robots), "rods": torch.as_tensor(rods_after)}
    if noise_key is not None:
        nstate["noise_key"] = torch.as_tensor(np.asarray(noise_key, np.int64))
    nxt = {K.AGENTS: TensorDict(nagents, [B, N]), K.STATE: TensorDict(nstate, [B]),
           K.PERFORMANCE: torch.as_tensor(perf, dtype=torch.float32)}
    if success is not None:
        nxt[K.SUCCESS] = torch.as_tensor(np.asarray(success, bool)).reshape(B, 1)
    return root, TensorDict(nxt, [B])


def _oracle(model, robots, rods, actions, present, perf, cand, touch, *, team=None, sense=None,
            target=None, removal="remove", scale=10.0, bonus=0.0, guard=10.0):
    """Plain loop: one simulate call per world, the robot deleted from the arrays for "remove"."""
    B, N = present.shape
    team = np.zeros((B, N), int) if team is None else team
    out = np.zeros((B, N))
    for b in range(B):
        if np.where(present[b], actions[b], 0).sum() <= 0:
            continue
        sl = slice(b, b + 1)
        sim = (lambda r, a, p: model.performance(rods[sl], model.simulate(
            r, rods[sl], a, present=p), target=None if target is None else target[sl],
            sense=None if sense is None else sense[sl])[0])
        keep = present[b]
        pv = sim(robots[sl][:, keep], actions[sl][:, keep], present[sl][:, keep])  # (R,)
        p_wo = pv[team[b]].copy()
        for i in range(N):
            if not (cand[b, i] and present[b, i]):
                continue
            if removal == "remove":
                k = keep.copy()
                k[i] = False
                p_wo[i] = sim(robots[sl][:, k], actions[sl][:, k], present[sl][:, k])[team[b, i]]
            else:
                a = actions[sl].copy()
                a[0, i] = 0
                p_wo[i] = sim(robots[sl][:, keep], a[:, keep], present[sl][:, keep])[team[b, i]]
        for r in range(perf.shape[1]):
            mine = team[b] == r
            fallback = pv[r] == 0 or bool(np.any(np.abs(p_wo[mine & cand[b]] / pv[r]) >= guard))
            for i in np.flatnonzero(mine):
                c = (perf[b, r] - p_wo[i]) if fallback else perf[b, r] * (pv[r] - p_wo[i]) / pv[r]
                out[b, i] = scale * c + bonus * touch[b, i]
    return np.where(present, out, 0.0)


def _random_step(rng, B=3, N=6, R=1):
    robots = np.concatenate([rng.uniform(-20, 20, (B, N, 2)), rng.uniform(0, 6, (B, N, 1))], -1)
    rods = np.zeros((B, R, 3))
    rods[..., 2] = math.pi / 2
    actions = rng.integers(0, 4, (B, N))
    present = rng.random((B, N)) > 0.15
    return robots, rods, actions, present


@pytest.mark.parametrize("removal", ["remove", "passive"])
@pytest.mark.parametrize("candidates", ["touch", "all"])
def test_batched_equals_loop_oracle_one_call(removal, candidates):
    rng = np.random.default_rng(0)
    robots, rods, actions, present = _random_step(rng, B=4, N=7)
    actions[1] = 0  # env 1: no-op guard
    model = StubModel()
    root, nxt = _td(robots, rods, actions, present, model=model)
    t = CounterfactualCredit(model, removal=removal, candidates=candidates)
    out = t._step(root, nxt)
    touch = nxt[K.AGENTS, K.TOUCH].numpy()
    cand = touch if candidates == "touch" else np.ones_like(touch)
    perf = nxt[K.PERFORMANCE].numpy().astype(np.float64)
    want = _oracle(StubModel(), robots, rods, actions, present, perf, cand, touch, removal=removal)
    got = out[K.AGENTS, K.REWARD].numpy()[..., 0]
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)  # float32 reward
    # all re-simulations in one call: 3 active virtual worlds + one per present candidate
    n_cand = (cand & present)[[0, 2, 3]].sum()
    assert len(model.calls) == 1 and model.calls[0]["W"] == 3 + n_cand
    assert out[N_CANDIDATES].tolist() == [int((cand & present)[b].sum()) if b != 1 else 0
                                           for b in range(4)]
    assert out[COMPUTED].tolist() == [True, False, True, True]
    assert torch.equal(out[K.AGENTS, K.TEAM_REWARD], torch.full((4, 7, 1), -7.0))


def test_passive_is_not_cumulative():
    robots = np.array([[[5.0, 0, 0], [-8.0, 0, 0], [3.0, 0, 0]]])
    rods = np.array([[[0.0, 0, 1.0]]])
    actions = np.array([[1, 1, 2]])
    model = StubModel()
    root, nxt = _td(robots, rods, actions, model=model, touch=[[True, True, True]])
    CounterfactualCredit(model, removal="passive")._step(root, nxt)
    acts = model.calls[0]["actions"]
    # world 0 virtual, worlds 1..3: exactly one robot set to 0 each
    np.testing.assert_array_equal(acts, [[1, 1, 2], [0, 1, 2], [1, 0, 2], [1, 1, 0]])
    assert model.calls[0]["present"].all()


def test_lone_pusher_gets_all_performance():
    robots = np.array([[[5.0, 0, 0], [0.0, 0, 0]]])
    rods = np.array([[[0.0, 0, 1.0]]])
    model = StubModel()
    root, nxt = _td(robots, rods, [[1, 1]], [[True, False]], model=model)
    out = CounterfactualCredit(model, candidates="all")._step(root, nxt)
    perf = float(nxt[K.PERFORMANCE][0, 0])
    assert perf > 0
    np.testing.assert_allclose(out[K.AGENTS, K.REWARD][0, :, 0].numpy(), [10 * perf, 0.0],
                               rtol=1e-6)


def test_non_candidates_get_exactly_zero_when_rescaled():
    rng = np.random.default_rng(1)
    robots, rods, actions, present = _random_step(rng, B=2, N=5)
    present[:] = True
    actions[:] = 1
    touch = np.zeros((2, 5), bool)
    touch[:, 0] = True
    root, nxt = _td(robots, rods, actions, touch=touch)
    out = CounterfactualCredit(StubModel())._step(root, nxt)
    rescaled = out[RESCALED][:, 0]
    reward = out[K.AGENTS, K.REWARD][..., 0]
    assert (reward[rescaled][:, 1:] == 0).all()


def test_guard_switches_rescaling_off_for_all():
    # two opposite pushers: P^v ~ 0 relative to each P^{\i} -> fallback c_i = P - P^{\i}
    robots = np.array([[[10.0, 0, 0], [-9.5, 0, 0], [0.2, 0, 0]]])
    rods = np.array([[[0.0, 0, 1.0]]])
    actions = np.array([[1, 1, 1]])
    model = StubModel()
    root, nxt = _td(robots, rods, actions, model=model, touch=[[True, True, False]])
    out = CounterfactualCredit(model)._step(root, nxt)
    assert not bool(out[RESCALED][0, 0])
    perf = nxt[K.PERFORMANCE].numpy().astype(np.float64)
    want = _oracle(StubModel(), robots, rods, actions, np.ones((1, 3), bool), perf,
                   np.array([[True, True, False]]), np.zeros((1, 3), bool))
    np.testing.assert_allclose(out[K.AGENTS, K.REWARD][..., 0].numpy(), want, rtol=1e-5)
    pv = out[P_VIRTUAL][0, 0]
    # the non-candidate gets the common term P - P^v (P is float32 in the TensorDict)
    assert out[K.AGENTS, K.REWARD][0, 2, 0] == pytest.approx(10 * (perf[0, 0] - float(pv)), abs=1e-5)


def test_success_and_touch_bonus_in_transport():
    rng = np.random.default_rng(2)
    robots, rods, actions, present = _random_step(rng, B=3, N=4)
    actions[:] = 1
    target = np.array([[30.0, 0, 0], [30.0, 0, 0], [0.2, 0, 0]])
    model = StubModel()
    root, nxt = _td(robots, rods, actions, present, target=target, model=model,
                    success=[False, False, True])
    out = CounterfactualCredit(model)._step(root, nxt)
    reward = out[K.AGENTS, K.REWARD][..., 0].numpy()
    np.testing.assert_array_equal(reward[2], np.where(present[2], 500.0, 0.0))
    assert model.calls[0]["W"] == 2 + int((nxt[K.AGENTS, K.TOUCH].numpy() & present)[:2].sum())
    perf = nxt[K.PERFORMANCE].numpy().astype(np.float64)
    touch = nxt[K.AGENTS, K.TOUCH].numpy()
    want = _oracle(StubModel(), robots, rods, actions, present, perf, touch, touch, target=target,
                   bonus=0.1)
    np.testing.assert_allclose(reward[:2], want[:2], rtol=1e-5, atol=1e-6)


def test_no_op_guard_uses_present_robots_and_applied_actions():
    robots = np.array([[[5.0, 0, 0], [3.0, 0, 0]]])
    rods = np.array([[[0.0, 0, 1.0]]])
    model = StubModel()
    root, nxt = _td(robots, rods, [[0, 1]], [[True, False]], model=model)
    out = CounterfactualCredit(model)._step(root, nxt)
    assert not model.calls and (out[K.AGENTS, K.REWARD] == 0).all()
    # the policy asked for stationary but the physics ran "forward" (e.g. an arena override)
    root, nxt = _td(robots, rods, [[1, 0]], [[True, True]], model=model)
    root[K.AGENTS, K.ACTION] = torch.zeros(1, 2, dtype=torch.int64)
    CounterfactualCredit(model)._step(root, nxt)
    assert model.calls and model.calls[0]["actions"][0].tolist() == [1, 0]


def test_multi_rod_uses_team_rod_and_sense():
    rng = np.random.default_rng(3)
    robots, rods, actions, present = _random_step(rng, B=2, N=6, R=2)
    rods[:, 1, 0] = 200.0
    team = (robots[..., 1] > 0).astype(np.int64)
    sense = np.array([[1.0, -1.0], [-1.0, 1.0]])

    class TwoRod(StubModel):  # each team (y > 0: team 1) pushes only its own rod
        def simulate(self, robots, rods, actions, *, present=None, obstacles=None, noise_keys=None):
            out = rods.copy()
            for r in range(2):
                p = present & ((robots[..., 1] > 0) == r)
                out[:, r] = super().simulate(robots, rods[:, r:r + 1], actions, present=p)[:, 0]
            self.calls[-2:] = [dict(W=robots.shape[0])]
            return out

    model = TwoRod()
    root, nxt = _td(robots, rods, actions, present, team=team, sense=sense, model=model)
    out = CounterfactualCredit(model, candidates="all")._step(root, nxt)
    perf = nxt[K.PERFORMANCE].numpy().astype(np.float64)
    touch = np.ones((2, 6), bool)
    want = _oracle(TwoRod(), robots, rods, actions, present, perf, touch, touch, team=team,
                   sense=sense)
    np.testing.assert_allclose(out[K.AGENTS, K.REWARD][..., 0].numpy(), want, rtol=1e-5, atol=1e-6)
    assert out[P_VIRTUAL].shape == (2, 2) and out[RESCALED].shape == (2, 2)


def test_near_candidates_and_replay_noise():
    rng = np.random.default_rng(4)
    robots, rods, actions, present = _random_step(rng, B=2, N=4)
    actions[:] = 1
    dist = np.array([[1.0, 70.0, 59.0, 61.0], [100.0, 0.0, 0.0, 0.0]])
    model = StubModel()
    root, nxt = _td(robots, rods, actions, present, rod_distance=dist, noise_key=[3, 12],
                    model=model)
    out = CounterfactualCredit(model, candidates="near", noise="replay")._step(root, nxt)
    want = (dist <= 60.0) & present
    assert out[N_CANDIDATES].tolist() == want.sum(-1).tolist()
    call = model.calls[0]
    # every world replays its env's key, env by env: [virtual 0, candidates of 0..., virtual 1,
    # candidates of 1...] (worlds with one start state are adjacent, for the lock-step engine)
    np.testing.assert_array_equal(call["noise_keys"],
                                  [3] * (1 + int(want[0].sum())) + [12] * (1 + int(want[1].sum())))


def test_replay_needs_recorded_noise():
    with pytest.raises(ValueError, match="records_noise"):
        CounterfactualCredit(StubModel(records_noise=False), noise="replay")


@pytest.mark.parametrize("bad", [dict(removal="non_ex"), dict(candidates="close"),
                                 dict(noise="mixed"), dict(scale=float("nan")),
                                 dict(cutoff_um=0.0), dict(guard_ratio=-1.0)])
def test_bad_options_are_errors(bad):
    with pytest.raises(ValueError):
        CounterfactualCredit(StubModel(), **bad)


def test_unknown_option_lists_valid_ones():
    with pytest.raises(ValueError, match="valid"):
        CounterfactualCredit(StubModel(), scael=3.0)
    with pytest.raises(TypeError, match="ResimModel"):
        CounterfactualCredit(object())
    with pytest.raises(ValueError, match="valid"):
        make_reward("difference")
    with pytest.raises(ValueError, match="model"):
        make_reward("counterfactual")


def test_config_object_and_overrides():
    t = CounterfactualCredit(StubModel(), CreditConfig(scale=3.0), candidates="all")
    assert t.config == CreditConfig(scale=3.0, candidates="all")
    assert isinstance(StubModel(), ResimModel)


def test_team_reward_selections():
    rng = np.random.default_rng(5)
    robots, rods, actions, present = _random_step(rng, B=2, N=4)
    dist = rng.uniform(0, 100, (2, 4))
    root, nxt = _td(robots, rods, actions, present, rod_distance=dist)
    perf = nxt[K.PERFORMANCE].numpy()[:, :1]
    touch = nxt[K.AGENTS, K.TOUCH].numpy()
    for selection, s in (("team", 1.0), ("close", dist <= 60), ("touch", touch)):
        out = make_reward("team", selection=selection)._step(root.clone(), nxt.clone())
        want = np.where(present, 100.0 * perf * s, 0.0)
        np.testing.assert_allclose(out[K.AGENTS, K.REWARD][..., 0].numpy(), want, rtol=1e-6)


def test_team_reward_success_and_multi_rod():
    rng = np.random.default_rng(7)
    robots, rods, actions, present = _random_step(rng, B=2, N=4, R=2)
    team = np.array([[0, 0, 1, 1], [1, 0, 1, 0]])
    root, nxt = _td(robots, rods, actions, present, team=team, sense=[[1.0, -1.0]] * 2,
                    success=[True, False])
    perf = nxt[K.PERFORMANCE].numpy()
    out = TeamReward(factor=2.0)._step(root.clone(), nxt.clone())[K.AGENTS, K.REWARD][..., 0]
    want = np.where(present, [[500.0] * 4, 2.0 * perf[1, team[1]]], 0.0)
    np.testing.assert_allclose(out.numpy(), want, rtol=1e-6)
    out = TeamReward(factor=2.0, success_reward=None)._step(root, nxt)[K.AGENTS, K.REWARD][..., 0]
    np.testing.assert_allclose(out[0].numpy(), np.where(present[0], 2.0 * perf[0, team[0]], 0.0),
                               rtol=1e-6)


def test_torque_reward_formula_and_gate():
    # rod vertical at the origin turning +0.1 rad (CCW); robots touching it on the left
    robots = np.array([[[-6.0, 30.0, 0.0], [6.0, 30.0, math.pi],
                        [-6.0, -30.0, 0.0], [60.0, 0.0, math.pi]]])
    rods = np.array([[[0.0, 0.0, math.pi / 2]]])
    root, nxt = _td(robots, rods, [[1, 1, 1, 1]], touch=[[True, True, True, False]],
                    obs=np.zeros((1, 4, 10)))
    nxt[K.STATE, "rods"] = torch.as_tensor(rods + [0.0, 0.0, 0.1])
    obs = torch.zeros(1, 4, 10)
    obs[0, :3, 7] = 1.0  # central rod cone (cone 3 of the rod block) sees the rod...
    obs[0, 1, 7] = 0.0  # ...except robot 1, which sees it only off-centre
    obs[0, 1, 6] = 1.0
    obs[0, 3, 7] = 1.0  # robot 3 sees it but does not touch
    nxt[K.AGENTS, K.OBSERVATION] = obs
    out = TorqueReward()._step(root, nxt)
    theta, x, y = robots[0, :, 2], robots[0, :, 0], robots[0, :, 1]
    tau = np.cos(theta) * (0 - y) - np.sin(theta) * (0 - x)
    want = np.array([1, 0, 1, 0]) * (0.1 / (2 * math.pi)) * tau
    np.testing.assert_allclose(out[K.AGENTS, K.REWARD][0, :, 0].numpy(), want, rtol=1e-5)
    # robot 0 pushes the top end to the right (clockwise, tau < 0) while the rod turns CCW, so it
    # is punished; robot 2 pushes the bottom end to the right (CCW) and is rewarded.
    assert want[0] < 0 < want[2]


def test_torque_gate_for_ten_cones_uses_cones_5_and_6():
    robots = np.array([[[-6.0, -30.0, 0.0], [-6.0, -30.0, 0.0]]])
    rods = np.array([[[0.0, 0.0, math.pi / 2]]])
    root, nxt = _td(robots, rods, [[1, 1]], touch=[[True, True]])
    nxt[K.STATE, "rods"] = torch.as_tensor(rods + [0.0, 0.0, 0.1])
    obs = torch.zeros(1, 2, 30)
    obs[0, 0, 10 + 5] = 1.0  # cone 6 of the rod block (0-based 5): central
    obs[0, 1, 10 + 6] = 1.0  # cone 7: not central
    nxt[K.AGENTS, K.OBSERVATION] = obs
    reward = TorqueReward(cones=10)._step(root, nxt)[K.AGENTS, K.REWARD][0, :, 0]
    assert reward[0] > 0 and reward[1] == 0


def test_transforms_pickle_and_clone():
    for t in (CounterfactualCredit(StubModel(), scale=2.0), TeamReward(selection="touch"),
              TorqueReward(cones=10)):
        again = pickle.loads(pickle.dumps(t))
        assert repr(again) == repr(t)
        assert repr(t.clone()) == repr(t)


def test_pure_function_matches_transform():
    rng = np.random.default_rng(6)
    robots, rods, actions, present = _random_step(rng, B=2, N=5)
    root, nxt = _td(robots, rods, actions, present)
    touch = nxt[K.AGENTS, K.TOUCH].numpy()
    res = counterfactual_credit(StubModel(), CreditConfig(), robots=robots, rods=rods,
                                actions=actions, present=present,
                                performance=nxt[K.PERFORMANCE].numpy(), candidates=touch,
                                touch=touch)
    out = CounterfactualCredit(StubModel())._step(root, nxt)
    np.testing.assert_allclose(out[K.AGENTS, K.REWARD][..., 0].numpy(), res.reward, rtol=1e-6)


def test_a_step_without_candidates_asks_only_for_the_virtual_worlds():
    rng = np.random.default_rng(3)
    robots, rods, actions, present = _random_step(rng, B=2, N=4)
    actions[:] = 1
    model = StubModel()
    root, nxt = _td(robots, rods, actions, present, model=model, touch=np.zeros((2, 4), bool))
    out = CounterfactualCredit(model)._step(root, nxt)  # candidates = touch: none
    assert model.calls[0]["W"] == 2 and out[N_CANDIDATES].tolist() == [0, 0]
    assert out[COMPUTED].all() and torch.isfinite(out[K.AGENTS, K.REWARD]).all()


def test_request_lays_worlds_out_env_by_env():
    from swarm_rl.credit import CounterfactualRequest

    robots = np.arange(2 * 3 * 3, dtype=float).reshape(2, 3, 3)
    request = CounterfactualRequest(
        robots=robots, rods=np.zeros((2, 1, 3)), actions=np.ones((2, 3), np.int64),
        present=np.ones((2, 3), bool), removed_env=np.array([0, 0, 1]),
        removed_robot=np.array([0, 2, 1]))
    w = request.worlds()
    assert request.n_worlds == 5 and w.env_starts.tolist() == [0, 3, 5]
    assert w.virtual_rows.tolist() == [0, 3] and w.removal_rows.tolist() == [1, 2, 4]
    np.testing.assert_array_equal(w.robots[:3], np.repeat(robots[:1], 3, 0))
    np.testing.assert_array_equal(w.present, [[1, 1, 1], [0, 1, 1], [1, 1, 0], [1, 1, 1], [1, 0, 1]])
    virtual, removals = w.split(np.arange(5.0)[:, None])
    assert virtual[:, 0].tolist() == [0.0, 3.0] and removals[:, 0].tolist() == [1.0, 2.0, 4.0]
    passive = dataclasses.replace(request, removal="passive").worlds()
    assert passive.present.all() and passive.actions[1].tolist() == [0, 1, 1]
    with pytest.raises(ValueError, match="ascending"):
        dataclasses.replace(request, removed_env=np.array([1, 0, 0]))


@pytest.mark.parametrize("rule", ["touch", "all", "near"])
def test_overridden_robots_push_in_every_world_but_are_not_removed(rule):
    robots = np.array([[[5.0, 0, 0], [3.0, 0, 0], [-4.0, 0, 0]]])
    rods = np.array([[[0.0, 0, 1.0]]])
    model = StubModel()
    root, nxt = _td(robots, rods, [[1, 1, 2]], rod_distance=[[1.0, 1.0, 1.0]], model=model)
    nxt[K.AGENTS, K.OVERRIDDEN] = torch.tensor([[False, True, False]])
    out = CounterfactualCredit(model, candidates=rule)._step(root, nxt)
    (call,) = model.calls
    assert call["W"] == 1 + 2  # the virtual world and robots 0 and 2 removed, not robot 1
    assert call["present"][:, 1].all()  # the overridden robot pushes in every world
    assert out[K.CREDIT, "n_candidates"].item() == 2
    # the others' credits are those of the same step without the override flag
    root2, nxt2 = _td(robots, rods, [[1, 1, 2]], rod_distance=[[1.0, 1.0, 1.0]], model=StubModel())
    ref = CounterfactualCredit(StubModel(), candidates=rule)._step(root2, nxt2)[K.AGENTS, K.REWARD]
    torch.testing.assert_close(out[K.AGENTS, K.REWARD][0, [0, 2]], ref[0, [0, 2]])
