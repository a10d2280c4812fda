"""Transport study (paper Fig. 5E, S11, S13): success rate against swarm size and action
budget, and the learned strategy as a density map in (centre distance, angle difference) from one
fixed start and from the collinear start.

    python recipes/transport_study.py quick                            # smoke test
    python recipes/transport_study.py paper --run runs/transport/counterfactual-ippo-n30-seed0
    python recipes/transport_study.py paper --retrain                  # + one training per size

Writes success_vs_size.csv, success_vs_budget.csv, density.csv (visit fractions per bin, per
start), strategy.csv (median angle difference far from and near the target, per start), the
PNGs (``plots`` extra) and tb/ (``transport/*``) into the study directory. Wiring only:
``swarm_rl.studies``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Literal

import numpy as np

from swarm_rl.config import (QUICK_STUDY_TRAIN, TRANSPORT_DEFAULT_TRAIN, PolicyStudyConfig,
                             recipe_main)


@dataclass(frozen=True)
class TransportStudyConfig(PolicyStudyConfig):
    """A trained transport policy: success against N and budget; the strategy's density map."""

    sizes: tuple[int, ...] = (25, 35, 55)
    """Swarm sizes of the success-rate evaluation (the paper's Fig. S13)."""
    retrain: bool = False
    """Also train a policy at each size and evaluate it there (a sweep)."""
    budgets: tuple[int, ...] = (500, 1000, 1500, 2000, 2500, 3000)
    """Action budgets: success within each, from the episodes' times to success."""
    episodes: int = 100
    """Evaluation episodes per size (the paper: 100)."""
    max_steps: int = 3000
    """Evaluation bound in actions (>= every budget; the paper: 3000)."""
    density_episodes: int = 200
    """Episodes from the fixed start and from the collinear start (the paper: 200)."""
    density_max_steps: int = 1000
    """Action bound of those episodes."""
    eval_envs: int = 10
    """Envs simulated together."""
    eval_seed: int = 0
    """Seed of the evaluation envs (and of the fixed start) and of the action sampling."""
    near_um: float = 25.0
    """Distance that splits 'far' from 'near' in strategy.csv (the paper: rotation starts at
    about 25 um from the target centre)."""
    study_dir: Path = Path("runs/studies/transport")
    """Study directory."""
    train_episode_length: int = 1000
    """Maximum actions per training episode."""
    train_success: Literal["mean", "every"] = "every"
    """Success criterion of the policy trained when no run is given (that of the default
    transport preset); the evaluation uses the policy's own."""

    _COUNTS = (*PolicyStudyConfig._COUNTS, "density_episodes", "density_max_steps")
    _RULES = (("sizes", bool, "non-empty"), ("budgets", bool, "non-empty"))

    def __post_init__(self) -> None:
        super().__post_init__()
        if max(self.budgets) > self.max_steps:
            raise ValueError(f"every budget must be <= max_steps={self.max_steps}, got {self.budgets}")


PRESETS = {
    "quick": ("Smoke test: a tiny policy, 2 sizes, few short episodes.",
              TransportStudyConfig.quick("transport", sizes=(4, 8), budgets=(10, 20), max_steps=20,
                                         density_episodes=2, density_max_steps=10, train_n_agents=6,
                                         train=replace(QUICK_STUDY_TRAIN, key_metric="performance",
                                                       ppo=TRANSPORT_DEFAULT_TRAIN.ppo))),
    "paper": ("The study: N = 25, 35, 55 on 100 episodes of <= 3000 actions, budgets 500-3000, "
              "200 episodes from a fixed and from the collinear start, of a policy of the default "
              "transport preset (trained first unless --run is given).",
              TransportStudyConfig(train=replace(TRANSPORT_DEFAULT_TRAIN, render_every=0))),
}


def run(cfg: TransportStudyConfig) -> dict:
    """Get the policies, evaluate, write the outputs; returns the tables."""
    from swarm_rl import load_run, studies
    from swarm_rl.envs import make_env
    from swarm_rl.envs.model import SimModelFactory
    from swarm_rl.envs.tasks import task_class
    from swarm_rl.evaluation import evaluate
    from swarm_rl.sweep import write_rows
    from swarm_rl.training import seed_everything

    run = studies.policy_run(cfg.study_dir, cfg.run, task=task_class("transport"), make_env=make_env,
                             model_factory=SimModelFactory(), train=cfg.train,
                             n_agents=cfg.train_n_agents, episode_length=cfg.train_episode_length,
                             eval_steps=cfg.max_steps, sweep=cfg.sweep,
                             retrain=cfg.sizes if cfg.retrain else (),
                             env_options={"success": cfg.train_success})
    policy, options = load_run(run, expect={"task": "transport"})
    options = {k: v for k, v in options.items() if k not in ("task", "n_agents")}

    def env_at(n: int, steps: int, episodes: int):
        return make_env("transport", n_agents=n, **{**options, "max_steps": steps},
                        num_envs=min(cfg.eval_envs, episodes), seed=cfg.eval_seed)

    seed_everything(cfg.eval_seed)  # the policy samples its actions from torch's generator
    size_rows, budget_rows = [], []
    policies = [("not retrained", policy, str(run))]
    policies += [(f"retrained-n{n}", load_run(cfg.study_dir / f"retrained-n{n}").policy,
                  f"retrained-n{n}") for n in cfg.sizes
                 if cfg.retrain and (cfg.study_dir / f"retrained-n{n}" / "checkpoint.pt").exists()]
    for label, pol, source in policies:
        for n in cfg.sizes:
            if label.startswith("retrained") and label != f"retrained-n{n}":
                continue
            result = evaluate(pol, env_at(n, cfg.max_steps, cfg.episodes), episodes=cfg.episodes,
                              max_steps=cfg.max_steps)
            success = [e["success"] for e in result.episodes]
            s = studies.spread(success)
            size_rows.append({"policy": source, "retrained": label != "not retrained", "n_agents": n,
                              "success_rate": s["mean"], "success_sem": s["sem"],
                              "episodes": s["n"], "time_to_success": result.summary()["time_to_success"]})
            for b in studies.success_within([e["time_to_success"] for e in result.episodes], cfg.budgets):
                budget_rows.append({"policy": source, "n_agents": n, **b})
    write_rows(size_rows, cfg.study_dir / "success_vs_size.csv")
    write_rows(budget_rows, cfg.study_dir / "success_vs_budget.csv")
    base = [r for r in size_rows if not r["retrained"]]
    studies.log_study_scalars(cfg.study_dir, "transport/success_rate_vs_n",
                              [(r["n_agents"], r["success_rate"]) for r in base])

    # density maps: one fixed (seeded random) start and the collinear start of Fig. S11
    train_n = int(load_run(run).env_options["n_agents"])
    env = env_at(train_n, cfg.density_max_steps, cfg.density_episodes)
    fixed = env.reset()
    maps, density_rows, strategy_rows = {}, [], []
    for label, start in (("fixed start", fixed), ("collinear start", studies.collinear_start(fixed))):
        trajectories, outcomes = studies.fixed_start_rollouts(
            policy, env, start, episodes=cfg.density_episodes, max_steps=cfg.density_max_steps)
        hist, d_edges, a_edges = studies.density_map(trajectories)
        maps[f"{label}: {np.mean([o['success'] for o in outcomes]):.0%} success"] = (hist, d_edges, a_edges)
        for i, j in zip(*np.nonzero(hist)):
            density_rows.append({"start": label, "distance_um": d_edges[i], "angle_deg": a_edges[j],
                                 "fraction": hist[i, j]})
        points = np.concatenate(trajectories)
        far, near = points[points[:, 0] > cfg.near_um], points[points[:, 0] <= cfg.near_um]
        strategy_rows.append({
            "start": label, "episodes": len(outcomes),
            "success_rate": float(np.mean([o["success"] for o in outcomes])),
            "start_distance_um": float(trajectories[0][0, 0]),
            "start_angle_deg": float(trajectories[0][0, 1]),
            "median_angle_far_deg": float(np.median(far[:, 1])) if len(far) else float("nan"),
            "median_angle_near_deg": float(np.median(near[:, 1])) if len(near) else float("nan"),
            "far_steps": len(far), "near_steps": len(near)})
    write_rows(density_rows, cfg.study_dir / "density.csv")
    write_rows(strategy_rows, cfg.study_dir / "strategy.csv")
    png = studies.plot_density(cfg.study_dir / "density.png", maps, title="Transport strategy "
                               f"({cfg.density_episodes} episodes per start)")
    studies.plot_lines(cfg.study_dir / "success.png", {
        f"N = {n}": ([r["budget"] for r in budget_rows if r["n_agents"] == n and r["policy"] == str(run)],
                     [r["success_rate"] for r in budget_rows if r["n_agents"] == n and r["policy"] == str(run)],
                     None) for n in cfg.sizes}, xlabel="action budget", ylabel="success rate",
        title="Transport success (not retrained)")
    studies.print_rows(size_rows, "N={n_agents} ({policy}): success {success_rate:.2f} +- "
                                  "{success_sem:.2f} over {episodes} episodes")
    studies.print_rows(strategy_rows, "{start}: success {success_rate:.2f}; median angle difference "
                                      "{median_angle_far_deg:.1f} deg beyond " f"{cfg.near_um:g} um, "
                                      "{median_angle_near_deg:.1f} deg within")
    print(studies.outputs_line(cfg.study_dir / "success_vs_size.csv", png))
    return {"size": size_rows, "budget": budget_rows, "strategy": strategy_rows}


main = recipe_main(PRESETS, "transport_study.py", run)  # parse the CLI, then run

if __name__ == "__main__":
    main(exit_on_error=True)
