"""The simulator's credit model: world packing, explicit lock-step runs, coarse physics, scoring.

The credit oracle tests (tests/core/test_credit_physics.py) check the credit itself; these check
the seam: same bits with the runs given or found, bad layouts refused, the task object's
scoring options, and the cheaper model's physics.
"""

from __future__ import annotations

import math
import pickle

import numpy as np
import pytest

from swarm_rl.credit import CounterfactualRequest
from swarm_rl.envs import make_env
from swarm_rl.envs.model import SimModel, SimModelFactory
from swarm_rl.envs.physics import PhysicsParams, step


def _packed_worlds(w=10, n=9):
    """w copies of one packed start (robots against the vertical rod), one run."""
    rng = np.random.default_rng(0)
    y = np.linspace(-40, 40, n)
    side = np.where(np.arange(n) % 2, 1.0, -1.0)
    one = np.stack([6.2 * side, y, np.where(side < 0, 0.0, math.pi) + rng.normal(0, 0.3, n)], -1)
    robots = np.repeat(one[None], w, 0)
    rods = np.repeat(np.array([[[0.0, 0.0, math.pi / 2]]]), w, 0)
    actions = np.repeat(rng.integers(0, 4, (1, n)), w, 0)
    present = np.ones((w, n), bool)
    present[np.arange(1, w), np.arange(w - 1) % n] = False  # one robot removed per world
    return robots, rods, actions, present


def test_given_runs_give_the_same_bits_as_found_runs():
    params = PhysicsParams.reference(n_substeps=60)
    robots, rods, actions, present = _packed_worlds()
    found = step(robots, rods, actions, params, None, present)
    given = step(robots, rods, actions, params, None, present, same_start_runs=np.array([0, 10]))
    alone = step(robots, rods, actions, params, None, present, lockstep=False)
    for a, b, c in zip(found, given, alone):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a, c)


@pytest.mark.parametrize("runs", [[0, 5], [1, 10], [0, 5, 5, 10], [0.0, 10.0]])
def test_bad_run_layouts_are_refused(runs):
    robots, rods, actions, present = _packed_worlds()
    with pytest.raises(ValueError, match="same_start_runs"):
        step(robots, rods, actions, PhysicsParams.reference(n_substeps=2), None, present,
             same_start_runs=np.asarray(runs))


def test_a_run_of_different_starts_is_refused():
    robots, rods, actions, present = _packed_worlds()
    robots[-1, 0, 0] += 1.0
    with pytest.raises(ValueError, match="do not share their start state"):
        step(robots, rods, actions, PhysicsParams.reference(n_substeps=2), None, present,
             same_start_runs=np.array([0, 10]))


def test_counterfactual_performance_equals_one_world_at_a_time():
    params = PhysicsParams.reference(n_substeps=60)
    robots, rods, actions, present = _packed_worlds(w=1)
    model = SimModel(params, "rotation")
    request = CounterfactualRequest(robots=robots, rods=rods, actions=actions, present=present,
                                    removed_env=np.zeros(9, np.int64),
                                    removed_robot=np.arange(9))
    virtual, removals = model.counterfactual_performance(request)
    assert virtual.shape == (1, 1) and removals.shape == (9, 1)
    _, after = step(robots, rods, actions, params, None, present)
    assert virtual[0, 0] == model.performance(rods, after)[0, 0]
    for i in range(9):
        keep = present.copy()
        keep[0, i] = False
        _, after = step(robots, rods, actions, params, None, keep, lockstep=False)
        assert removals[i, 0] == model.performance(rods, after)[0, 0]  # bit for bit


def test_coarse_params_keep_the_action_duration():
    p = PhysicsParams.reference()
    coarse = p.coarse_params(90)
    assert coarse.n_substeps == 90 and coarse.action_duration_s == pytest.approx(p.action_duration_s)
    assert coarse.fr_rod == p.fr_rod and coarse.name == p.name
    for bad in (0, 2.5, True):
        with pytest.raises(ValueError, match="n_substeps must be an integer >= 1"):
            p.coarse_params(bad)


def test_model_factory_scores_with_the_env_task():
    env = make_env("transport", n_agents=3, success="every", fr_rod=2.5, seed=0)
    model = SimModelFactory(50)(env)
    assert model.task == "transport" and model.scoring == {"success": "every", "success_dist_um": 6.0}
    assert model.params.fr_rod == 2.5 and model.params.n_substeps == 50
    rods = np.array([[[7.0, 0.0, math.pi / 2]]])
    target = np.array([[0.0, 0.0, math.pi / 2]])
    assert not model.success(rods, target=target)[0]  # 7 um: "every" < 6 fails, "mean" < 8 would pass
    assert SimModel(env.params, "transport").success(rods, target=target)[0]
    pickle.loads(pickle.dumps(SimModelFactory(50)))
    with pytest.raises(ValueError, match="scoring options only with a task name"):
        SimModel(env.params, env.task, success="mean")
    with pytest.raises(ValueError, match="does not terminate"):
        SimModel(env.params, "rotation").success(rods, target=target)
