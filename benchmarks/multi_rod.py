"""Multi-rod demo figures: per rod its commanded sense, turned angle and mean |omega|, next to
the same policy's mean |omega| on a single rod with as many robots as one team.

    python benchmarks/multi_rod.py RUN [--actions 25 100] [--senses=+1-1+1,-1-1+1,+1-1]
                                   [--robots-per-rod 30] [--seeds 0] [--physics experiment]
                                   [--single-episodes 10] [--video]

RUN is a rotation run (recipes/rotation.py). Each multi-rod case runs recipes/multi_rod_demo.py
on the simulator (outputs in RUN/demo/...); the single-rod baseline is swarm_rl.evaluation on
the rotation env, episodes as long as the demo, same physics. Prints one markdown table.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
from pathlib import Path

RECIPES = Path(__file__).resolve().parents[1] / "recipes"


def _recipe(name):
    spec = importlib.util.spec_from_file_location(f"recipe_{name}", RECIPES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def _senses(text: str) -> list[str]:
    """'+1-1+1' -> ['+1', '-1', '+1']."""
    out, i = [], 0
    while i < len(text):
        if text[i] not in "+-" or text[i + 1:i + 2] != "1":
            raise argparse.ArgumentTypeError(f"senses must look like +1-1+1, got {text!r}")
        out.append(text[i:i + 2])
        i += 2
    return out


def single_rod_omega(run: Path, physics: str, n_agents: int, actions: int, episodes: int) -> float:
    """Mean |omega| (rad/action) of the policy on the rotation task's single rod."""
    from swarm_rl import load_run
    from swarm_rl.envs import make_env
    from swarm_rl.evaluation import evaluate

    import torch

    torch.manual_seed(0)  # the policy samples its actions
    policy, options = load_run(run, expect={"task": "rotation"})
    options = {**options, "n_agents": n_agents, "physics": physics, "max_steps": actions}
    options.pop("task")
    env = make_env("rotation", **options, num_envs=min(5, episodes), seed=1)
    return evaluate(policy, env, episodes=episodes, max_steps=actions).summary()["abs_omega"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--actions", type=int, nargs="+", default=[25, 100])
    parser.add_argument("--senses", type=lambda text: [_senses(case) for case in text.split(",")],
                        default="+1-1+1,-1-1+1,+1-1",
                        help="cases, comma-separated, one sense per rod (write --senses=-1... when the "
                             "first starts with a minus)")
    parser.add_argument("--robots-per-rod", type=int, default=30)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--physics", choices=["experiment", "reference"], default="experiment")
    parser.add_argument("--single-episodes", type=int, default=10)
    parser.add_argument("--video", action="store_true", help="also write demo.mp4 for every case")
    parser.add_argument("--extra", nargs=argparse.REMAINDER, default=[],
                        help="further flags for multi_rod_demo.py (e.g. --sense.prior 1)")
    args = parser.parse_args()
    demo = _recipe("multi_rod_demo")
    rows = []
    for actions in args.actions:
        single = single_rod_omega(args.run, args.physics, args.robots_per_rod, actions, args.single_episodes)
        print(f"single rod, {args.robots_per_rod} robots, {args.single_episodes} x {actions} actions: "
              f"mean |omega| {single:.4f} rad/action", flush=True)
        for senses in args.senses:
            for seed in args.seeds:
                result = demo.main([str(args.run), "--backend", "sim", "--directions", *senses,
                                    "--actions", str(actions), "--robots-per-rod", str(args.robots_per_rod),
                                    "--physics", args.physics, "--seed", str(seed), "--overwrite",
                                    *([] if args.video else ["--no-video"]), *args.extra])
                for rod in result.rods:
                    rows.append((len(senses), "".join(senses), actions, seed, rod, single))
    print(f"\n| rods | senses | actions | seed | rod | commanded | turned (rad) | mean abs omega (rad/action) "
          f"| / single rod | switches | sense ok |\n|---|---|---|---|---|---|---|---|---|---|---|")
    for n, senses, actions, seed, rod, single in rows:
        print(f"| {n} | {senses} | {actions} | {seed} | {rod.rod} | {rod.commanded:+d} | {rod.turned_rad:+.3f} "
              f"| {rod.mean_abs_omega:.4f} | {rod.mean_abs_omega / single:.2f} | {rod.switches} "
              f"| {'yes' if rod.in_commanded_sense else 'NO'} |")


if __name__ == "__main__":
    main()
