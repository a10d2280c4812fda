"""Loading a trained run for deployment: the policy and the env options it was trained with.

``swarm_rl.load_run(path)`` reads a run directory (or its ``checkpoint.pt``) written by
``swarm_rl.training.train`` and rebuilds the shared per-robot policy, ready for the sim env, the
rig env or ``recipes/evaluate.py``.
"""

from __future__ import annotations

import os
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
