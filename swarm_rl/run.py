"""Loading a trained run for deployment: the policy and the env options it was trained with.

``swarm_rl.load_run(path)`` reads a run directory (or its ``checkpoint.pt``) written by
``swarm_rl.training.train`` and rebuilds the shared per-robot policy, ready for the sim env, the
rig env or ``recipes/evaluate.py``.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any, NamedTuple

from tensordict.nn import TensorDictModule

from swarm_rl import checkpoint as ckpt
from swarm_rl.models import ModelConfig, make_policy


class LoadedRun(NamedTuple):
    """``(policy, env_options)``; unpacks as a pair."""

    policy: TensorDictModule
    """``("agents", "observation")`` [*, N, obs] -> ``("agents", "action")`` [*, N] (and its
    logits and log-probability); actions are sampled, as in the authors' evaluation, unless
    called under ``set_exploration_type(ExplorationType.DETERMINISTIC)``."""
    env_options: dict[str, Any]
    """``task``, ``n_agents`` and the options the training env was built with: enough to rebuild
    it with ``swarm_rl.envs.make_env(**env_options)``."""


def load_run(path: str | os.PathLike, *, expect: dict[str, Any] | None = None) -> LoadedRun:
    """Load the policy of a run directory or checkpoint file.

    ``expect`` (e.g. ``{"task": "rotation", "obs_dim": 10}``) is checked against the
    checkpoint's metadata; a mismatch, like a corrupt or truncated file, raises
    ``swarm_rl.checkpoint.CheckpointError``.
    """
    state = ckpt.load_checkpoint(path, expect=expect)
    meta = state["meta"]
    try:
        model = ModelConfig(**{**meta["model"], "hidden": tuple(meta["model"]["hidden"])})
        policy = make_policy(int(meta["obs_dim"]), model)
        policy.load_state_dict(state["policy"])
    except (KeyError, TypeError, ValueError, RuntimeError) as e:
        raise ckpt.CheckpointError(f"{path}: the policy in this checkpoint cannot be rebuilt: "
                                   f"{type(e).__name__}: {e}") from e
    policy.eval()
    env_options = {"task": meta["task"], "n_agents": meta["n_agents"],
                   **dict(meta.get("env_options", {}))}
    return LoadedRun(policy, env_options)


def train_and_evaluate(task, cfg, make_env, report: tuple[str, ...], *,
                       model_factory=None) -> dict[str, float]:
    """A recipe's whole job: train ``task`` with ``cfg`` (a :class:`swarm_rl.config.RecipeConfig`:
    its fields and ``env_options()``), then evaluate the final policy into ``run_dir/eval.*``.

    Injected by the recipe (the core never imports the env): ``task``, the task's class (anything
    with a ``name`` and ``training_defaults(reward)``, the ``gamma``/``lr_critic`` that fill what
    ``cfg.train.ppo`` leaves at None); ``make_env(task_name, **options, num_envs=, seed=)``;
    ``model_factory`` (``env -> model``), the credit transform's physics model (needed by the
    counterfactual reward). Prints a one-line summary of the ``report`` metrics; returns the
    summary.
    """
    import dataclasses
    import functools
    from pathlib import Path

    from swarm_rl.evaluation import evaluate_to_files, format_summary
    from swarm_rl.models import group_policy
    from swarm_rl.training import RewardFactory, train

    name, env_options = task.name, cfg.env_options()
    tag = f"{cfg.reward}-{cfg.train.algorithm}-n{cfg.n_agents}-seed{cfg.train.seed}"
    run_dir = cfg.run_dir or Path("runs") / name / tag
    credit = {"scale": cfg.credit_scale} if cfg.reward == "counterfactual" else {}
    ppo = cfg.train.ppo.resolve(task.training_defaults(cfg.reward))
    train_cfg = dataclasses.replace(cfg.train, ppo=ppo)
    factory = RewardFactory(cfg.reward, credit,
                            model_factory if cfg.reward == "counterfactual" else None)
    result = train(train_cfg, functools.partial(make_env, name, **env_options),
                   run_dir=run_dir, task=name, env_options=env_options,
                   transform_factory=factory, resume=cfg.resume, recipe_config=cfg)
    eval_env = make_env(name, **{**env_options, "max_steps": cfg.final_eval_steps},
                        num_envs=min(cfg.final_eval_envs, cfg.final_eval_episodes),
                        seed=cfg.train.seed + 1)
    policy = group_policy(load_run(run_dir).policy, eval_env)
    summary = evaluate_to_files(policy, eval_env, run_dir / "eval",
                                episodes=cfg.final_eval_episodes, max_steps=cfg.final_eval_steps,
                                info={"checkpoint": str(result.checkpoint), "counters": result.counters})
    print(f"{run_dir}: {result.counters['frames']} frames, {result.counters['episodes']} episodes; "
          f"eval over {cfg.final_eval_episodes} x {cfg.final_eval_steps} actions: "
          + format_summary(summary, report))
    return summary
