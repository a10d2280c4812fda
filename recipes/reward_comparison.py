"""Reward comparison (paper Fig. 4 and the reward discussion): rotation trained with
counterfactual, team and torque rewards over seeds, the same budget for each.

    python recipes/reward_comparison.py quick                 # smoke test: tiny, seconds
    python recipes/reward_comparison.py paper                 # 3 rewards x 3 seeds x 37000 actions
    python recipes/reward_comparison.py paper --ray-address auto   # each training a Ray task

Writes into the study directory: one run directory per training (TensorBoard, checkpoint,
history.csv, curve.csv, eval.*), runs.csv (one row per training), summary.csv (per reward: final
|omega|, episodes to onset and to 90% of final, eval |omega|, positions along the rod, mean and
std over seeds), curves.csv and learning_curves.png (with the ``plots`` extra), tb/ (the mean
curves). Rerunning resumes: finished trainings are skipped. Wiring only: ``swarm_rl.studies``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Literal

from swarm_rl.config import (QUICK_STUDY_TRAIN, ROTATION_STUDY_TRAIN, TrainingStudyConfig,
                             recipe_main)

Reward = Literal["counterfactual", "team", "torque"]


@dataclass(frozen=True)
class RewardComparisonConfig(TrainingStudyConfig):
    """Rotation with each reward scheme and seed; learning curves of rod |omega| per episode."""

    rewards: tuple[Reward, ...] = ("counterfactual", "team", "torque")
    """Reward schemes to compare."""
    episode_length: int = 370
    """Actions per training episode (the paper: 370)."""
    credit_substeps: int | None = None
    """Substeps of the counterfactual re-simulation model; None = the exact physics."""
    profile_steps: int = 200
    """Actions of the robot-position profile along the rod after training (0 = none): shows
    whether a strategy is the two-ended one or biased."""
    onset_fraction: float = 0.25
    """Onset: the first episode at which the 3-episode mean reaches this fraction of final."""
    study_dir: Path = Path("runs/studies/reward_comparison")
    """Study directory (one run directory per training inside)."""

    _COUNTS = (*TrainingStudyConfig._COUNTS, "episode_length")
    _RULES = (*TrainingStudyConfig._RULES, ("rewards", bool, "non-empty"),
              ("onset_fraction", lambda f: 0 < f < 1, "in (0, 1)"))


PRESETS = {
    "quick": ("Smoke test: 8 robots, 3 rewards x 1 seed, 240 actions each (about a minute).",
              RewardComparisonConfig.quick("reward_comparison", n_agents=8, episode_length=20,
                                           final_eval_steps=50, profile_steps=20,
                                           train=replace(QUICK_STUDY_TRAIN, total_steps=240))),
    "paper": ("The study: 30 robots, 3 rewards x 3 seeds, each the default rotation preset's "
              "100 episodes x 370 actions, evaluated on 10 x 1000 actions.",
              RewardComparisonConfig(train=ROTATION_STUDY_TRAIN)),
}

SUMMARY_LINE = ("{reward}: final {final_mean:.4g} +- {final_std:.2g}, eval {eval_abs_omega_mean:.4g} "
                "+- {eval_abs_omega_std:.2g}, onset {episodes_to_onset_mean:.3g}, 90% "
                "{episodes_to_90_mean:.3g} episodes, end fraction {end_fraction_mean:.3g} ({runs} runs)")
"""What the recipe prints per reward scheme."""


def run(cfg: RewardComparisonConfig) -> list[dict]:
    """Run the trainings, aggregate; returns summary rows."""
    from swarm_rl import studies
    from swarm_rl.envs import make_env
    from swarm_rl.envs.model import SimModelFactory
    from swarm_rl.envs.tasks import task_class
    from swarm_rl.sweep import RunSpec, run_study, write_rows

    train = replace(cfg.train, progress=False)
    specs = [RunSpec(f"{reward}-seed{seed}", studies.train_run, dict(
        task=task_class("rotation"), make_env=make_env,
            model_factory=SimModelFactory(cfg.credit_substeps), train=train, reward=reward, seed=seed,
        n_agents=cfg.n_agents, env_options={"max_steps": cfg.episode_length},
        eval_episodes=cfg.final_eval_episodes,
        eval_steps=cfg.final_eval_steps, eval_envs=cfg.final_eval_envs, profile_steps=cfg.profile_steps,
        onset_fraction=cfg.onset_fraction)) for reward in cfg.rewards for seed in cfg.seeds]
    rows = run_study(specs, cfg.study_dir, cfg.sweep)
    metrics = ["final", "episodes_to_onset", "episodes_to_90", "eval_abs_omega", "eval_net_omega",
               "eval_touch_fraction", "end_fraction", "side_imbalance",
               *[f"pos_bin{i}" for i in range(10)]]
    summary = studies.group_spread([r for r in rows if r["status"] == "ok"], "reward", metrics)
    write_rows(summary, cfg.study_dir / "summary.csv")
    curves, series = [], {}
    for reward in cfg.rewards:
        done = [r for r in rows if r["reward"] == reward and r["status"] == "ok"]
        if not done:
            continue
        ep, mean, std = studies.mean_curve([studies.read_curve(cfg.study_dir / r["name"] / "curve.csv",
                                                               "abs_omega") for r in done])
        series[f"{reward} ({len(done)} seeds)"] = (ep, mean, std)
        curves += [{"reward": reward, "episode": int(e), "abs_omega_mean": m, "abs_omega_std": s,
                    "seeds": len(done)} for e, m, s in zip(ep, mean, std)]
        studies.log_study_scalars(cfg.study_dir, f"reward_comparison/{reward}_abs_omega",
                                  list(zip(ep, mean)))
    write_rows(curves, cfg.study_dir / "curves.csv")
    png = studies.plot_lines(cfg.study_dir / "learning_curves.png", series, xlabel="training episode",
                             ylabel="rod |omega| (rad/action)", title="Rotation: reward schemes "
                             "(mean +- std over seeds)")
    studies.print_rows(summary, SUMMARY_LINE)
    print(studies.outputs_line(cfg.study_dir / "summary.csv", png))
    return summary


main = recipe_main(PRESETS, "reward_comparison.py", run)  # parse the CLI, then run

if __name__ == "__main__":
    main(exit_on_error=True)
