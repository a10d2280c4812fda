"""swarm_rl.envs: the simulated world (physics engine, perception, tasks, TorchRL env).

``physics`` and ``sensing`` are plain numpy/numba; the TorchRL env is imported lazily so that
importing the physics engine never loads torch.
"""

from __future__ import annotations

__all__ = ["make_env", "SwarmEnv", "SimModel"]

_LAZY = {"make_env": "swarm_rl.envs.env", "SwarmEnv": "swarm_rl.envs.env",
         "SimModel": "swarm_rl.envs.model"}


def __getattr__(name: str):
    """Import ``make_env``/``SwarmEnv`` (torch, torchrl) and ``SimModel`` on first access."""
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'swarm_rl.envs' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(list(globals()) + __all__)
