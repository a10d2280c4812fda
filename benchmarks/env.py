"""Env overhead: SwarmEnv steps per second next to bare physics steps on the same states.

    python benchmarks/env.py [--n 30 100] [--b 1 32] [--steps 2] [--rounds 40] [--task rotation]

Blocks of ``env.step`` + ``step_mdp`` (what a collector does, with uniformly random actions)
alternate with blocks of bare ``physics.step`` calls on exactly the same pre-step states and
actions, so that machine load hits both alike. The overhead is the env's own cost
(observations, touch, scoring, TensorDict packing) relative to the physics.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from torchrl.envs.utils import step_mdp

from swarm_rl import keys as K
from swarm_rl.envs import make_env
from swarm_rl.envs.physics import step


def bench(task: str, n: int, b: int, steps: int, rounds: int = 40) -> tuple[float, float, float]:
    """Seconds per env step and per bare physics step (both for all B worlds), and the median
    over rounds of each round's overhead (env - physics) / physics.

    Alternating blocks: ``steps`` env steps (keeping each step's input TensorDict), then
    ``steps`` bare physics steps on exactly those inputs; ``rounds`` times, after a warm-up.
    Drawing the random actions (the policy's work) and reading back the inputs are not timed.
    A round's two blocks run seconds apart, so its ratio is robust to this shared machine's
    speed drifting between rounds (the ratio of the totals is not).
    """
    env = make_env(task, n_agents=n, num_envs=b, seed=0)
    gen = torch.Generator().manual_seed(0)
    rng = np.random.default_rng(0)
    td = env.reset()
    t_env = t_phys = 0.0
    ratios = []
    for r in range(rounds + 1):  # round 0 warms up (numba compilation, caches)
        actions = torch.randint(0, 4, (steps, b, n), generator=gen)  # the "policy", not timed
        seen = []
        t0 = time.perf_counter()
        for a in actions:
            td.set((K.AGENTS, K.ACTION), a)
            seen.append(td)  # each step's input TensorDict, read back after the timed block
            td = step_mdp(env.step(td))
        t1 = time.perf_counter()
        inputs = [(x[K.ROBOTS].numpy(), x[K.RODS].numpy(), x[K.AGENTS, K.ACTION].numpy())
                  for x in seen]
        t2 = time.perf_counter()
        for robots, rods, acts in inputs:
            step(robots, rods, acts, env.params, rng)
        t3 = time.perf_counter()
        if r:
            t_env += t1 - t0
            t_phys += t3 - t2
            ratios.append((t1 - t0) / (t3 - t2) - 1.0)
    return t_env / (steps * rounds), t_phys / (steps * rounds), float(np.median(ratios))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--n", type=int, nargs="+", default=[30, 100], help="robots per env")
    parser.add_argument("--b", type=int, nargs="+", default=[1, 32], help="envs per batch")
    parser.add_argument("--steps", type=int, default=2, help="steps per timed block")
    parser.add_argument("--rounds", type=int, default=40, help="timed blocks per case")
    parser.add_argument("--task", default="rotation", choices=["rotation", "transport", "multi_rod"])
    args = parser.parse_args()
    print(f"task={args.task}, torch threads={torch.get_num_threads()}")
    print(f"{'N':>5} {'B':>4} {'env steps/s':>12} {'world-steps/s':>14} {'physics steps/s':>16} "
          f"{'physics world-steps/s':>22} {'overhead':>9} {'median/round':>13}")
    for n in args.n:
        for b in args.b:
            t_env, t_phys, median = bench(args.task, n, b, args.steps, args.rounds)
            print(f"{n:>5} {b:>4} {1 / t_env:>12.1f} {b / t_env:>14.1f} {1 / t_phys:>16.1f} "
                  f"{b / t_phys:>22.1f} {100 * (t_env - t_phys) / t_phys:>8.1f}% "
                  f"{100 * median:>12.1f}%")


if __name__ == "__main__":
    main()
