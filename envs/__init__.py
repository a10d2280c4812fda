"""swarm_rl.envs: the simulated world (physics engine, perception, tasks, TorchRL env).

``physics`` and ``sensing`` are plain numpy/numba; the TorchRL env is imported lazily so that
importing the physics engine never loads torch.
"""
