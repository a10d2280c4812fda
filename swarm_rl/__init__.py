"""swarm_rl: multi-agent reinforcement learning for individually controlled swarm microrobots.

The core package (keys, credit transforms, models, training, checkpoints) sits at the bottom of
the layering; the simulated world is ``swarm_rl.envs`` and the hardware backend ``swarm_rl.rigs``.
Nothing heavy is imported here, so ``import swarm_rl.envs.physics`` stays free of torch.
"""

__version__ = "0.1.0"
