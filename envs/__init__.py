"""swarm_rl.envs: the simulated world (physics engine, perception, tasks, TorchRL env).

``physics`` and ``sensing`` are plain numpy/numba; the TorchRL env is imported lazily so that
importing the physics engine never loads torch.
"""

from __future__ import annotations

from swarm_rl.exports import lazy_exports

__all__ = ["make_env", "SwarmEnv", "SimModel"]

__getattr__, __dir__ = lazy_exports(globals(), {"make_env": "swarm_rl.envs.env",
                                                "SwarmEnv": "swarm_rl.envs.env",
                                                "SimModel": "swarm_rl.envs.model"})
