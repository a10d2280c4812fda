"""Action transforms for the sim env: malfunctioning robots (the paper's Fig. 6A robustness test).

Sits between the policy and ``SwarmEnv``: the policy's action stays in the rollout (its log-prob
is what PPO needs), while the env receives, runs and reports (``applied_action``) the altered one.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from torchrl.envs import Transform

from swarm_rl import keys as K

__all__ = ["MalfunctionTransform"]


class MalfunctionTransform(Transform):
    """Each step, replace the actions of a fresh random fraction ``p`` of the robots with
    uniformly random actions (one of the ``n_actions``, possibly the same one).

    Exactly ``round(p * N)`` robots of every env (and every agent group) are picked, anew at
    every step, as in the paper ("a different set of robots in every time step").

    Args:
        p: malfunction fraction in [0, 1].
        action_keys: the action entries to alter; default every group's ``action`` of the parent
            env (``("agents", "action")`` when used standalone).
        n_actions: number of discrete actions.
        seed: seed of the transform's own ``torch.Generator`` (None: nondeterministic).
    """

    def __init__(self, p: float, *, action_keys: Sequence | None = None, n_actions: int = 4,
                 seed: int | None = None):
        if not isinstance(p, (int, float)) or isinstance(p, bool) or not 0.0 <= p <= 1.0:
            raise ValueError(f"p must be a number in [0, 1], got {p!r}")
        keys = None if action_keys is None else [k if isinstance(k, str) else tuple(k) for k in action_keys]
        super().__init__(in_keys_inv=keys or [], out_keys_inv=keys or [])
        self.p = float(p)
        self.n_actions = int(n_actions)
        self._explicit_keys = keys is not None
        self.generator = torch.Generator()
        if seed is None:
            self.generator.seed()
        else:
            self.generator.manual_seed(seed)

    def _action_keys(self) -> list:
        if self._explicit_keys:
            return self.in_keys_inv
        parent = self.parent
        return list(parent.action_keys) if parent is not None else [(K.AGENTS, K.ACTION)]

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        for key in self._action_keys():
            action = tensordict.get(key, None)
            if action is not None:
                tensordict.set(key, self.corrupt(action))
        return tensordict

    def corrupt(self, action: torch.Tensor) -> torch.Tensor:
        """Actions [..., N] -> a copy with round(p N) random entries per row replaced at random."""
        n = action.shape[-1]
        k = int(round(self.p * n))
        if k == 0:
            return action
        scores = torch.rand(action.shape, generator=self.generator)
        picked = torch.zeros(action.shape, dtype=torch.bool)
        picked.scatter_(-1, scores.argsort(-1)[..., :k], True)
        random = torch.randint(0, self.n_actions, action.shape, generator=self.generator,
                               dtype=action.dtype)
        return torch.where(picked, random, action)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(p={self.p})"
