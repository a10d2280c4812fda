"""swarm_rl: multi-agent reinforcement learning for individually controlled swarm microrobots.

The core package (keys, credit transforms, models, training, checkpoints) sits at the bottom of
the layering; the simulated world is ``swarm_rl.envs`` and the hardware backend ``swarm_rl.rigs``.
Nothing heavy is imported here, so ``import swarm_rl.envs.physics`` stays free of torch; the
exports below are imported on first access.
"""

__version__ = "0.1.0"

__all__ = ["load_run", "MirroredPolicy", "ObservationLayout", "mirror_observation", "swap_turns"]

_LAZY = {"load_run": "swarm_rl.run", "MirroredPolicy": "swarm_rl.mirror",
         "ObservationLayout": "swarm_rl.mirror", "mirror_observation": "swarm_rl.mirror",
         "swap_turns": "swarm_rl.mirror"}


def __getattr__(name: str):
    """Import the exports (torch, torchrl) on first access."""
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'swarm_rl' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(list(globals()) + __all__)
