"""Counterfactual credit: speed next to the plain env, and a cheaper re-simulation model's agreement.

    python benchmarks/credit.py [--n 30 100] [--b 1 16] [--steps 5] [--repeats 5] [--substeps 100 50]
                                [--agree-steps 30] [--agree-tasks rotation transport]
                                [--policy RUN] [--skip-speed] [--skip-agreement]

Speed: env-steps/s and agent-steps/s of ``make_env("rotation")`` alone and wrapped in
``CounterfactualCredit`` (candidates "touch", the authors' rule), robots on the start grid or
packed against the rod (the expensive case), uniformly random actions; the exact model (the env's
own physics, 900 substeps) and cheaper models (same action duration, fewer longer substeps).
The authors' serial figures (MODEL.md §9) are printed alongside.

Agreement: over a rollout of a trained policy (``--policy RUN``, a run of ``recipes/*.py``) or of a
rod-pushing heuristic (turn towards the rod, drive, 20% random actions) from the start grid, each
step's credit under the exact and the cheap models (the same real steps, touch bonus off): Pearson
correlation over the candidates' rewards, and the fraction of "robots that matter" (|exact
reward| >= 10% of that step's largest) whose credit has the same sign.
"""

from __future__ import annotations

import argparse
import math
import os
import time

import numpy as np
import torch
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import step_mdp

from physics import packed_at_rod  # benchmarks/physics.py: the same packed layout
from swarm_rl import keys as K
from swarm_rl.credit import CounterfactualCredit
from swarm_rl.envs import make_env, simd
from swarm_rl.envs.model import SimModelFactory
from swarm_rl.envs.tasks import wrap_angle

AUTHORS_MS = {("grid", 30): 39.0, ("packed", 30): 139.0, ("grid", 100): 190.0}
"""The authors' serial CR cost per action step, ms (for 100 robots one figure is quoted, taken
here as the start grid)."""


def start(env, base, layout: str):
    """Reset; for "packed", move every env's robots against the rod (the rod starts vertical at 0)."""
    td = env.reset()
    if layout == "packed":
        n_env, n = td[K.ROBOTS].shape[:2]
        robots = np.repeat(packed_at_rod(n)[None], n_env, 0)
        # each env slightly different, as in training (identical envs would run in lock-step)
        robots += np.random.default_rng(0).normal(0.0, [0.2, 0.2, 0.1], robots.shape)
        td[K.ROBOTS] = torch.as_tensor(robots)
        td = base.reset(td, set_state=True)  # TransformedEnv.reset keeps only state-spec keys
    return td


def random_policy(td, gen):
    td[K.AGENTS, K.ACTION] = torch.randint(0, 4, td[K.AGENTS, K.PRESENT].shape, generator=gen)
    return td


def pushing_policy(td, gen, eps: float = 0.2):
    """Turn towards the nearest point of the rod axis, drive forward once within 18 degrees."""
    robots, rods = td[K.ROBOTS].numpy(), td[K.RODS].numpy()[:, :1]  # (B, N, 3), (B, 1, 3)
    axis = np.stack([np.cos(rods[..., 2]), np.sin(rods[..., 2])], -1)  # (B, 1, 2)
    rel = robots[..., :2] - rods[..., :2]
    s = np.clip((rel * axis).sum(-1, keepdims=True), -48.0, 48.0)
    goal = rods[..., :2] + s * axis - robots[..., :2]
    delta = wrap_angle(np.arctan2(goal[..., 1], goal[..., 0]) - robots[..., 2])
    action = np.where(np.abs(delta) < math.pi / 10, 1, np.where(delta > 0, 2, 3))
    rand = torch.rand(action.shape, generator=gen).numpy() < eps
    action = np.where(rand, torch.randint(0, 4, action.shape, generator=gen).numpy(), action)
    td[K.AGENTS, K.ACTION] = torch.as_tensor(action)
    return td


def time_env(env, base, layout: str, steps: int, repeats: int = 1) -> tuple[float, float]:
    """Seconds per env step (batch of B worlds) and mean candidates per world-step: the best of
    ``repeats`` identical rounds of ``steps`` steps (as timeit does: this shared machine's speed
    drifts by tens of percent over minutes; the best round is the machine at its own speed)."""
    gen = torch.Generator().manual_seed(0)
    td = start(env, base, layout)
    step_mdp(env.step(random_policy(td, gen)))  # warm up (numba compile, caches)
    best, cands = math.inf, []
    for _ in range(repeats):
        gen = torch.Generator().manual_seed(0)
        td = start(env, base, layout)
        cands, t_total = [], 0.0
        for _ in range(steps):
            td = random_policy(td, gen)
            t0 = time.perf_counter()
            td = env.step(td)
            t_total += time.perf_counter() - t0
            if (K.CREDIT, "n_candidates") in td["next"].keys(True):
                cands.append(td["next", K.CREDIT, "n_candidates"].float().mean().item())
            td = step_mdp(td)
        best = min(best, t_total / steps)
    return best, float(np.mean(cands)) if cands else 0.0


def speed(args) -> None:
    print(f"\n== speed (rotation, {os.cpu_count()} CPU cores, numba threads "
          f"{os.environ.get('NUMBA_NUM_THREADS', 'default')}, lock-step kernel with "
          f"{512 if simd.ACTIVE else 256}-bit vectors) ==")
    print(f"{'N':>4} {'layout':>7} {'B':>3} {'model':>12} {'cand':>5} {'ms/step':>9} "
          f"{'env-st/s':>9} {'agent-st/s':>10} {'x plain':>8} {'ms/env-st':>9} {'vs authors':>10}")
    for n in args.n:
        for layout in ("grid", "packed"):
            for b in args.b:
                base = make_env("rotation", n_agents=n, num_envs=b, seed=0)
                plain, _ = time_env(base, base, layout, args.steps, args.repeats)
                rows = [("plain", plain, 0.0)]
                models = [("exact", SimModelFactory()(base))]
                if layout == "packed" and n == args.n[0]:
                    models += [(f"{s} substeps", SimModelFactory(s)(base))
                               for s in args.substeps if s != base.params.n_substeps]
                for name, model in models:
                    env = TransformedEnv(base, CounterfactualCredit(model))
                    t, cand = time_env(env, base, layout, args.steps, args.repeats)
                    rows.append((name, t, cand))
                for name, t, cand in rows:
                    per_env_ms = 1e3 * t / b
                    authors = AUTHORS_MS.get((layout, n))
                    vs = f"{authors / per_env_ms:9.1f}x" if name != "plain" and authors else ""
                    print(f"{n:4d} {layout:>7} {b:3d} {name:>12} {cand:5.1f} {1e3 * t:9.1f} "
                          f"{b / t:9.1f} {b * n / t:10.0f} {t / plain:8.2f} {per_env_ms:9.2f} {vs:>10}")


def trained_policy(run: str, task: str):
    """The policy of a training run (``recipes/*.py``, checked to be for this task) and the swarm
    size it was trained with."""
    from swarm_rl import load_run

    policy, options = load_run(run, expect={"task": task})
    return (lambda td, gen: policy(td)), int(options["n_agents"])


def agreement(args, task: str) -> None:
    n, b = 30, 4
    act, source = pushing_policy, "a rod-pushing policy"
    if args.policy:  # the run's own swarm size
        act, n = trained_policy(args.policy, task)
        source = f"the trained policy of {args.policy}"
    base = make_env(task, n_agents=n, num_envs=b, seed=1)
    # touch bonus off: it is the same under both models and would inflate the correlation
    exact = CounterfactualCredit(SimModelFactory()(base), touch_bonus=0.0)
    env = TransformedEnv(base, exact)
    cheap = {s: CounterfactualCredit(SimModelFactory(s)(base), touch_bonus=0.0)
             for s in args.substeps if s != base.params.n_substeps}
    gen = torch.Generator().manual_seed(1)
    td = env.reset()
    exact_r, cheap_r, matter, cand_mask = [], {s: [] for s in cheap}, [], []
    for _ in range(args.agree_steps):
        with torch.no_grad():
            td = env.step(act(td, gen))
        nxt = td["next"]
        res = exact.compute(td, nxt)
        exact_r.append(res.reward)
        cand_mask.append(res.candidates)
        big = np.abs(res.reward) >= 0.1 * np.abs(res.reward).max(-1, keepdims=True)
        matter.append(big & res.candidates & (np.abs(res.reward) > 1e-9))
        for s, t in cheap.items():
            cheap_r[s].append(t.compute(td, nxt).reward)
        td = env.reset(step_mdp(td)) if bool(nxt["done"].any()) else step_mdp(td)
    exact_r, cand_mask, matter = map(np.stack, (exact_r, cand_mask, matter))
    print(f"\n== agreement of cheap re-simulation models with the exact one ({task}, N={n}, B={b}, "
          f"{args.agree_steps} steps of {source}; {int(cand_mask.sum())} candidate "
          f"rewards, {int(matter.sum())} that matter) ==")
    print(f"{'substeps':>8} {'dt_s':>8} {'corr(cand)':>10} {'1-corr':>9} {'corr(all)':>10} "
          f"{'same sign':>10} {'max |dr|':>9}")
    for s in cheap:
        r = np.stack(cheap_r[s])
        corr_c = np.corrcoef(exact_r[cand_mask], r[cand_mask])[0, 1]
        corr_a = np.corrcoef(exact_r.ravel(), r.ravel())[0, 1]
        same = (np.sign(exact_r[matter]) == np.sign(r[matter])).mean()
        print(f"{s:8d} {cheap[s].model.params.dt_s:8.4f} {corr_c:10.6f} {1 - corr_c:9.2e} "
              f"{corr_a:10.6f} {same:10.4f} {np.abs(r - exact_r).max():9.2e}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, nargs="+", default=[30, 100], help="swarm sizes")
    parser.add_argument("--b", type=int, nargs="+", default=[1, 16], help="envs per batch")
    parser.add_argument("--steps", type=int, default=5, help="timed env steps per round")
    parser.add_argument("--repeats", type=int, default=5, help="rounds per row; the best is shown")
    parser.add_argument("--substeps", type=int, nargs="+", default=[100, 50],
                        help="substeps of the cheaper re-simulation models (exact: 900)")
    parser.add_argument("--agree-steps", type=int, default=30, help="rollout length for agreement")
    parser.add_argument("--agree-tasks", nargs="+", default=["rotation", "transport"],
                        help="tasks of the agreement rollouts")
    parser.add_argument("--policy", default=None,
                        help="a training run (or checkpoint) whose policy drives the agreement "
                             "rollout (default: a rod-pushing heuristic); use with one task")
    parser.add_argument("--skip-speed", action="store_true")
    parser.add_argument("--skip-agreement", action="store_true")
    args = parser.parse_args()
    if not args.skip_speed:
        speed(args)
    if not args.skip_agreement:
        for task in args.agree_tasks:
            agreement(args, task)


if __name__ == "__main__":
    main()
