"""Per-call cost of the drive input, as the rig emulator calls it: one world, every tracking frame.

    python benchmarks/drive.py [--n 30] [--substeps 15] [--calls 2000] [--rounds 5]

The experiment preset, N robots on the start grid (MODEL.md §5) around one rod, each driven
forward, turning or stationary; microseconds per ``physics.drive`` call (best of ``--rounds``,
process CPU time) with and without noise, next to ``physics.step`` with action ids over the same
number of substeps, and a call with zero substeps' worth of work (1 substep) for the fixed cost.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from physics import start_grid  # benchmarks/physics.py
from swarm_rl.envs.physics import PhysicsParams, drive, step


def per_call_us(fn, calls: int, rounds: int) -> float:
    fn()  # warm up (compilation, caches)
    best = math.inf
    for _ in range(rounds):
        t0 = time.process_time()
        for _ in range(calls):
            fn()
        best = min(best, time.process_time() - t0)
    return best / calls * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=30)
    ap.add_argument("--substeps", type=int, default=15)
    ap.add_argument("--calls", type=int, default=2000)
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    robots = start_grid(args.n, rng)[None]
    rods = np.array([[[0.0, 0.0, math.pi / 2]]])
    actions = rng.integers(0, 4, size=(1, args.n))
    p = PhysicsParams.experiment(n_substeps=args.substeps)
    speed = np.choose(actions, [0.0, p.v_forward_um_s, p.v_turn_um_s, p.v_turn_um_s])
    turn = np.choose(actions, [0.0, 0.0, p.omega_turn_rad_s, -p.omega_turn_rad_s])
    gen = np.random.default_rng(1)
    per_k = {k: p.replace(n_substeps=k) for k in (1, args.substeps)}
    rows = {
        "drive, noisy": lambda k: drive(robots, rods, speed, turn, p, n_substeps=k, rng=gen),
        "drive, noiseless": lambda k: drive(robots, rods, speed, turn, p, n_substeps=k),
        "step (action ids), noisy": lambda k: step(robots, rods, actions, per_k[k], rng=gen),
    }
    print(f"experiment preset, 1 world x {args.n} robots + 1 rod, us per call "
          f"(best of {args.rounds} x {args.calls} calls, process CPU time)")
    print(f"{'':28} {args.substeps:>4} substeps {1:>4} substep")
    for name, fn in rows.items():
        full = per_call_us(lambda: fn(args.substeps), args.calls, args.rounds)
        fixed = per_call_us(lambda: fn(1), args.calls, args.rounds)
        print(f"{name:28} {full:13.1f} {fixed:12.1f}", flush=True)


if __name__ == "__main__":
    main()
