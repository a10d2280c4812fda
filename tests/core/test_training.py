"""The training loop on a stand-in env: learning, targets, masks, resume, NaN stops, workers."""

import dataclasses
import json
import math

import pytest
import torch
from swarm_standin import make_standin_env
from torchrl.envs.utils import ExplorationType, set_exploration_type

from swarm_rl import checkpoint as ckpt
from swarm_rl.models import LOG_PROB_KEY
from swarm_rl.training import (ADVANTAGE_KEY, VALID_KEY, VALUE_KEY, VALUE_TARGET_KEY,
                               NonFiniteError, PPOConfig, TrainConfig, _Run, train)

TINY = TrainConfig(num_envs=2, steps_per_batch=6, total_steps=24, checkpoint_every=1,
                   progress=False, histogram_every=1)


def _run(tmp_path, cfg=TINY, **kwargs):
    return train(cfg, make_standin_env, run_dir=tmp_path, task="rotation",
                 env_options={"n_agents": 4}, **kwargs)


def test_ippo_learns_the_standin_task(tmp_path):
    torch.manual_seed(0)
    cfg = dataclasses.replace(TINY, num_envs=4, steps_per_batch=12, total_steps=4 * 12 * 30,
                              checkpoint_every=0, ppo=PPOConfig(lr_actor=3e-3))
    history = _run(tmp_path, cfg).history
    first = sum(h["rollout/reward"] for h in history[:5]) / 5
    last = sum(h["rollout/reward"] for h in history[-5:]) / 5
    # A uniform policy earns 0.25 per step; the task is a lookup from obs[0], easily learnt.
    assert first < 0.4 and last > 0.6, (first, last)


def test_mappo_and_paper_preset_run_and_log_every_namespace(tmp_path):
    ppo = PPOConfig.paper().resolve({"gamma": 0.99, "lr_critic": 1e-3})
    cfg = dataclasses.replace(TINY, algorithm="mappo", ppo=ppo, eval_every=2, render_every=2,
                              eval_steps=5, render_frames=2, render_stride=1)
    result = _run(tmp_path, cfg)
    assert result.counters["frames"] == 24 and result.counters["updates"] == 2
    row = result.history[-1]
    for key in ("rollout/abs_omega", "rollout/torque", "rollout/touch_fraction",
                "rollout/rod_centre_distance", "rollout/reward", "train/loss_objective",
                "train/loss_entropy", "train/loss_critic", "train/entropy", "train/kl_approx",
                "train/clip_fraction", "train/explained_variance", "train/grad_norm_actor",
                "train/grad_norm_critic", "train/lr_actor", "train/lr_critic"):
        assert key in row and math.isfinite(row[key]), key
    assert 1 <= row["train/actor_epochs"] <= 50
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(tmp_path / "tb"), size_guidance={"images": 0})
    events.Reload()
    tags = events.Tags()
    assert "eval/abs_omega" in tags["scalars"] and "eval/frames" in tags["images"]
    assert "rollout/robot_position_along_rod" in tags["histograms"]
    config = json.loads((tmp_path / "config.json").read_text())
    assert config["train"]["ppo"]["clip_epsilon"] == 0.03 and config["train"]["ppo"]["gamma"] == 0.99


def test_paper_preset_values_and_resolution():
    paper = PPOConfig.paper()
    assert (paper.clip_epsilon, paper.bonus, paper.bonus_coeff) == (0.03, "uniform", 0.01)
    assert (paper.actor_epochs, paper.critic_epochs, paper.critic_minibatch) == (50, 1, 1)
    assert paper.kl_stop == pytest.approx(0.03) and paper.critic_target == "discounted_return"
    assert not paper.resolved
    torque = paper.resolve({"gamma": 0.999, "lr_critic": 0.1})
    assert (torque.gamma, torque.lr_critic) == (0.999, 0.1)
    assert dataclasses.replace(paper, gamma=0.9).resolve({"gamma": 0.999, "lr_critic": 1e-3}).gamma == 0.9
    assert PPOConfig().resolve({}) == PPOConfig()  # nothing left at None: nothing needed
    with pytest.raises(ValueError, match="lr_critic is None"):
        paper.resolve({"gamma": 0.99})
    with pytest.raises(ValueError, match="unknown PPOConfig default"):
        paper.resolve({"gamma": 0.99, "lr_critic": 1e-3, "lr": 1.0})
    with pytest.raises(ValueError, match="resolve"):
        _run("unused", dataclasses.replace(TINY, ppo=paper))


@pytest.mark.parametrize("kwargs", [{"clip_epsilon": 0}, {"bonus": "shannon"}, {"gamma": 1.5},
                                    {"actor_minibatch": 0}, {"critic_target": "td0"}])
def test_ppo_config_rejects_bad_values(kwargs):
    with pytest.raises(ValueError):
        PPOConfig(**kwargs)


def test_train_config_rejects_bad_values():
    with pytest.raises(ValueError, match="algorithm"):
        TrainConfig(algorithm="qmix")
    with pytest.raises(ValueError, match="collector"):
        TrainConfig(collector="threads")


def _prepared_run(tmp_path, ppo):
    run = _Run(dataclasses.replace(TINY, ppo=ppo), make_standin_env, tmp_path, "rotation", {},
               None, None, None)
    env = make_standin_env(num_envs=2, seed=0, episode_length=4)
    run._build(env)
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        data = env.rollout(7, run.policy, break_when_any_done=False)  # [B=2, T=7], one reset inside
    return run, data


@pytest.mark.parametrize("bootstrap_terminal", [False, True])
def test_critic_targets_are_discounted_returns_bootstrapped_at_the_batch_end(tmp_path, bootstrap_terminal):
    gamma = 0.9
    ppo = dataclasses.replace(PPOConfig.paper(), gamma=gamma, lr_critic=1e-3,
                              normalize_advantage=False, bootstrap_terminal=bootstrap_terminal)
    run, data = _prepared_run(tmp_path, ppo)
    data["next", "terminated"][:, 3] = True  # step 3 ends in a termination (a "success")
    data = run._advantages(data)
    reward = data["next", "agents", "reward"]
    v_next = data["next", *VALUE_KEY]
    done = data["next", "done"].unsqueeze(-1)  # [B, T, 1, 1]
    term = data["next", "terminated"].unsqueeze(-1)
    target = torch.empty_like(reward)
    ret = v_next[:, -1]
    for t in reversed(range(reward.shape[1])):
        # Monte-Carlo return, restarted at episode ends; bootstrapped at the batch end and at
        # truncations (and, with bootstrap_terminal, even at terminations, as the authors did).
        boot = v_next[:, t] if bootstrap_terminal else torch.where(term[:, t], 0.0, v_next[:, t])
        ret = reward[:, t] + gamma * torch.where(done[:, t], boot, ret)
        target[:, t] = ret
    torch.testing.assert_close(data[VALUE_TARGET_KEY], target)


def test_lambda_return_targets_are_advantage_plus_value(tmp_path):
    base = PPOConfig(normalize_advantage=False, lmbda=0.5)
    run, data = _prepared_run(tmp_path, base)
    data = run._advantages(data)
    lam = data[ADVANTAGE_KEY] + data[VALUE_KEY]
    torch.testing.assert_close(data[VALUE_TARGET_KEY], lam)
    run, data = _prepared_run(tmp_path, dataclasses.replace(base, critic_target="discounted_return"))
    data = run._advantages(data)
    assert not torch.allclose(data[VALUE_TARGET_KEY], data[ADVANTAGE_KEY] + data[VALUE_KEY])


def test_overridden_and_absent_robots_are_masked_out_of_the_loss(tmp_path):
    run, data = _prepared_run(tmp_path, PPOConfig())
    data["next", "agents", "overridden"][0, :, 1] = True
    data["agents", "present"][1, :, 2] = False
    data = run._advantages(data)
    valid = data[VALID_KEY]
    assert not valid[0, :, 1].any() and not valid[1, :, 2].any() and valid[0, :, 0].all()
    flat = data.reshape(-1)
    before = run.loss(flat)["loss_objective"]
    flat[ADVANTAGE_KEY] = torch.where(valid.reshape(-1, 4, 1), flat[ADVANTAGE_KEY], 1e6)
    torch.testing.assert_close(run.loss(flat)["loss_objective"], before)


def test_uniform_bonus_is_the_authors_loss_term(tmp_path):
    run, data = _prepared_run(tmp_path, dataclasses.replace(PPOConfig.paper(), gamma=0.99,
                                                            lr_critic=1e-3))
    flat = run._advantages(data).reshape(-1)
    out = run.loss(flat)
    logp = torch.log_softmax(run.policy.module[0](flat.clone())["agents", "logits"], -1)
    # MODEL.md §6.3: loss = L_clip - 0.01 * mean over samples and all 4 actions of log pi(a|s)
    torch.testing.assert_close(out["loss_entropy"], -0.01 * logp.mean())
    assert LOG_PROB_KEY in flat.keys(True)


def test_resume_continues_counters_and_refuses_to_overwrite(tmp_path):
    first = _run(tmp_path)
    assert first.counters == {"frames": 24, "updates": 2, "episodes": 2, "restarts": 0}
    with pytest.raises(FileExistsError, match="resume"):
        _run(tmp_path)
    longer = dataclasses.replace(TINY, total_steps=48)
    second = _run(tmp_path, longer, resume=True)
    assert second.counters["frames"] == 48 and second.counters["updates"] == 4
    assert second.counters["restarts"] == 1
    saved = ckpt.load_checkpoint(tmp_path)
    assert saved["counters"]["updates"] == 4
    with pytest.raises(ckpt.CheckpointError, match="algorithm"):
        _run(tmp_path, dataclasses.replace(longer, algorithm="mappo"), resume=True)
    with pytest.raises(ckpt.CheckpointError, match="task"):
        train(longer, make_standin_env, run_dir=tmp_path, task="transport", resume=True)


def test_resume_from_a_corrupt_checkpoint_fails_cleanly(tmp_path):
    _run(tmp_path)
    path = tmp_path / ckpt.FILENAME
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(ckpt.CheckpointError, match="truncated or corrupt"):
        _run(tmp_path, dataclasses.replace(TINY, total_steps=48), resume=True)


def test_nan_in_observations_stops_training_and_keeps_the_last_good_checkpoint(tmp_path):
    def factory(num_envs, seed):
        return make_standin_env(num_envs=num_envs, seed=seed, episode_length=100, nan_at_step=15)

    cfg = dataclasses.replace(TINY, total_steps=60)
    with pytest.raises(NonFiniteError, match="agents/observation at index.*update 3"):
        train(cfg, factory, run_dir=tmp_path, task="rotation")
    assert ckpt.load_checkpoint(tmp_path)["counters"]["updates"] == 2


def test_nan_in_a_loss_is_named(tmp_path, monkeypatch):
    from torchrl.objectives.multiagent import IPPOLoss

    original = IPPOLoss.forward

    def poisoned(self, td):
        out = original(self, td)
        out["loss_objective"] = out["loss_objective"] * float("nan")
        return out

    monkeypatch.setattr(IPPOLoss, "forward", poisoned)
    with pytest.raises(NonFiniteError, match="actor loss.*epoch 1 of update 1"):
        _run(tmp_path)
    assert not (tmp_path / ckpt.FILENAME).exists()


def test_multisync_collector_with_two_worker_processes(tmp_path):
    cfg = dataclasses.replace(TINY, collector="multisync", num_workers=2, total_steps=48)
    result = _run(tmp_path, cfg)
    # Each update sees 2 workers x 2 envs x 6 steps.
    assert result.counters == {"frames": 48, "updates": 2, "episodes": 4, "restarts": 0}


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["distributed", "rpc"])
def test_torchrl_distributed_collectors_on_local_processes(tmp_path, backend):
    # TorchRL's torch.distributed / RPC collectors, launched as local processes ("mp"); on a
    # cluster the same config takes distributed_launcher="submitit" (SLURM).
    cfg = dataclasses.replace(TINY, collector="distributed", distributed_backend=backend,
                              num_workers=2, total_steps=48)
    result = _run(tmp_path, cfg)
    assert result.counters["frames"] == 48 and result.counters["updates"] == 2
