"""A tiny stand-in for the swarm env, with the same multi-agent key contract (swarm_rl.keys).

Used by the core tests so that models, training loop and checkpoints are tested without the
physics engine. The task is trivially learnable: robot i is rewarded 1 when it picks action 1
while its observation's first entry is positive and action 2 otherwise; a "rod" turns by the
mean reward so that the rotation metrics have something to read. B = envs, N = robots.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from swarm_rl import keys as K


class StandInSwarmEnv(EnvBase):
    """Batched multi-agent env with the swarm key layout; cheap enough for unit tests."""

    def __init__(self, *, n_agents=4, num_envs=2, obs_dim=10, episode_length=12, seed=None,
                 task="rotation", nan_at_step=None):
        super().__init__(batch_size=torch.Size([num_envs]))
        self.n_agents, self.obs_dim, self.episode_length = n_agents, obs_dim, episode_length
        self.task, self.nan_at_step = task, nan_at_step
        B, N = num_envs, n_agents
        self.observation_spec = Composite(
            agents=Composite(
                observation=Unbounded((B, N, obs_dim), dtype=torch.float32),
                present=Categorical(2, (B, N), dtype=torch.bool),
                touch=Categorical(2, (B, N), dtype=torch.bool),
                overridden=Categorical(2, (B, N), dtype=torch.bool),
                shape=(B, N),
            ),
            state=Composite(
                robots=Unbounded((B, N, 3), dtype=torch.float64),
                rods=Unbounded((B, 1, 3), dtype=torch.float64),
                shape=(B,),
            ),
            performance=Unbounded((B, 1), dtype=torch.float32),
            step_count=Bounded(0, 10**9, (B, 1), dtype=torch.int64),
            shape=(B,),
        )
        self.action_spec = Composite(
            agents=Composite(action=Categorical(4, (B, N)), shape=(B, N)), shape=(B,)
        )
        self.reward_spec = Composite(
            agents=Composite(reward=Unbounded((B, N, 1)), shape=(B, N)), shape=(B,)
        )
        self.done_spec = Composite(
            done=Categorical(2, (B, 1), dtype=torch.bool),
            terminated=Categorical(2, (B, 1), dtype=torch.bool),
            truncated=Categorical(2, (B, 1), dtype=torch.bool),
            shape=(B,),
        )
        self._gen = torch.Generator().manual_seed(0 if seed is None else seed)
        self._obs = torch.zeros(B, N, obs_dim)
        self._robots = torch.zeros(B, N, 3, dtype=torch.float64)
        self._rods = torch.zeros(B, 1, 3, dtype=torch.float64)
        self._count = torch.zeros(B, 1, dtype=torch.int64)

    def _set_seed(self, seed):
        self._gen.manual_seed(0 if seed is None else int(seed))

    def _observe(self, mask):
        n = int(mask.sum())
        self._obs[mask] = torch.randn(n, self.n_agents, self.obs_dim, generator=self._gen)

    def _pack(self, **extra):
        B, N = self.batch_size[0], self.n_agents
        obs = self._obs.clone()
        if self.nan_at_step is not None and bool((self._count == self.nan_at_step).any()):
            obs[0, 0, 0] = float("nan")
        touch = self._robots[..., 0].abs() < 1.0
        return TensorDict(
            {
                "agents": TensorDict(
                    {"observation": obs, "present": torch.ones(B, N, dtype=torch.bool),
                     "touch": touch, "overridden": torch.zeros(B, N, dtype=torch.bool)},
                    batch_size=(B, N),
                ),
                "state": TensorDict({"robots": self._robots.clone(), "rods": self._rods.clone()},
                                    batch_size=(B,)),
                "step_count": self._count.clone(),
                **extra,
            },
            batch_size=(B,),
        )

    def _reset(self, tensordict=None, **kwargs):
        B, N = self.batch_size[0], self.n_agents
        mask = torch.ones(B, dtype=torch.bool)
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict["_reset"].reshape(B)
        self._observe(mask)
        self._count[mask] = 0
        self._robots[mask] = torch.randn(int(mask.sum()), N, 3, generator=self._gen).double() * 3
        self._rods[mask] = 0.0
        out = self._pack(performance=torch.zeros(B, 1))
        out.update(self.full_done_spec.zero())
        return out

    def _step(self, tensordict):
        action = tensordict[K.AGENTS, K.ACTION]
        good = torch.where(self._obs[..., 0] > 0, 1, 2)
        reward = (action == good).float().unsqueeze(-1)
        omega = reward.mean(dim=(1, 2)) * 0.05  # rad per action
        self._rods[:, 0, 2] = (self._rods[:, 0, 2] + omega.double()) % (2 * math.pi)
        heading = self._robots[..., 2] + (action == 2).double() * 0.3 - (action == 3).double() * 0.3
        self._robots[..., 2] = heading
        self._robots[..., 0] += (action == 1).double() * torch.cos(heading)
        self._robots[..., 1] += (action == 1).double() * torch.sin(heading)
        self._count += 1
        self._observe(torch.ones(self.batch_size[0], dtype=torch.bool))
        truncated = self._count >= self.episode_length
        out = self._pack(performance=omega.float().unsqueeze(-1))
        out.set(("agents", "reward"), reward)
        out.set("terminated", torch.zeros_like(truncated))
        out.set("truncated", truncated)
        out.set("done", truncated.clone())
        return out

    def render(self):
        return torch.full((16, 16, 3), 128, dtype=torch.uint8).numpy()


def make_standin_env(num_envs=2, seed=0, *, n_agents=4, obs_dim=10, **kwargs):
    """Env factory with the signature the training loop expects: (num_envs, seed) -> EnvBase."""
    return StandInSwarmEnv(n_agents=n_agents, num_envs=num_envs, obs_dim=obs_dim, seed=seed,
                           **kwargs)
