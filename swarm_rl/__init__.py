"""swarm_rl: multi-agent reinforcement learning for individually controlled swarm microrobots.

The core package (keys, credit transforms, models, training, checkpoints) sits at the bottom of
the layering; the simulated world is ``swarm_rl.envs`` and the hardware backend ``swarm_rl.rigs``.
Nothing heavy is imported here, so ``import swarm_rl.envs.physics`` stays free of torch; the
exports below are imported on first access.
"""

__version__ = "0.1.0"

from swarm_rl.exports import lazy_exports

__all__ = ["load_run", "MirroredPolicy", "ObservationLayout", "mirror_observation", "swap_turns"]

__getattr__, __dir__ = lazy_exports(globals(), {
    "load_run": "swarm_rl.run", "MirroredPolicy": "swarm_rl.mirror",
    "ObservationLayout": "swarm_rl.mirror", "mirror_observation": "swarm_rl.mirror",
    "swap_turns": "swarm_rl.mirror"})
