"""Obstacles (paper Fig. S14): rotation and transport trained with obstacles that the robots
perceive (an extra block of cones), evaluated, with a video of one episode each.

    python recipes/obstacles.py quick                          # smoke test
    python recipes/obstacles.py paper                          # both tasks, 3 seeds each
    python recipes/obstacles.py paper --transport-layout target_inside_tube --ray-address auto

Writes one run directory per training (with video.mp4), runs.csv, obstacles.csv (per task: eval
|omega| or success rate, mean and std over seeds), learning_curves.png (``plots`` extra) and tb/
into the study directory. Wiring only: ``swarm_rl.studies``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Literal

from swarm_rl.config import (ROTATION_STUDY_TRAIN, TRANSPORT_DEFAULT_TRAIN, TrainingStudyConfig,
                             recipe_main)

Layout = Literal["random", "wall", "wall_close", "target_inside_tube", "target_across_tube"]


@dataclass(frozen=True)
class ObstaclesConfig(TrainingStudyConfig):
    """Rotation and transport with obstacles."""

    tasks: tuple[Literal["rotation", "transport"], ...] = ("rotation", "transport")
    """Tasks to train."""
    rotation_layout: Layout = "wall_close"
    """Obstacles of the rotation task (the authors' rotation_with_obstacles: a wall 40 um left
    of the rod, the robots starting behind it)."""
    transport_layout: Layout = "random"
    """Obstacles of the transport task (the authors' transport_with_obstacles: seven points)."""
    obstacle_vision: bool = True
    """Robots perceive obstacles (the paper's Fig. S14; the authors' shipped configs had it off)."""
    rotation_episode_length: int = 370
    """Actions per rotation training episode."""
    transport_episode_length: int = 1000
    """Maximum actions per transport training episode."""
    transport_success: Literal["mean", "every"] = "every"
    """Success rule of transport (``every``: each rod segment within 6 um, which implies ``mean``'s
    centre-and-angle rule; the default transport preset's)."""
    transport_total_steps: int | None = None
    """Training budget of transport (env steps); None = the same as rotation's total_steps."""
    video_steps: int = 400
    """Actions of the video episode of each run (0 = no video)."""
    study_dir: Path = Path("runs/studies/obstacles")
    """Study directory."""

    _COUNTS = (*TrainingStudyConfig._COUNTS, "rotation_episode_length", "transport_episode_length")
    _RULES = (*TrainingStudyConfig._RULES, ("tasks", bool, "non-empty"),
              ("video_steps", lambda n: n >= 0, ">= 0"))


PRESETS = {
    "quick": ("Smoke test: 6 robots, both tasks, one seed, 80 actions each, a 10-action video.",
              ObstaclesConfig.quick("obstacles", n_agents=6, rotation_episode_length=20,
                                    transport_episode_length=20, final_eval_steps=20,
                                    video_steps=10)),
    "paper": ("The study: 30 robots, rotation (100 x 370 actions) and transport (60 000 "
              "actions) with perceived obstacles, 3 seeds each, 10 evaluation episodes.",
              ObstaclesConfig(transport_total_steps=TRANSPORT_DEFAULT_TRAIN.total_steps,
                              train=ROTATION_STUDY_TRAIN)),
}


def run(cfg: ObstaclesConfig) -> list[dict]:
    """Train each task and seed, aggregate; returns the per-task rows."""
    from swarm_rl import studies
    from swarm_rl.envs import make_env
    from swarm_rl.envs.model import SimModelFactory
    from swarm_rl.envs.tasks import task_class
    from swarm_rl.sweep import RunSpec, run_study, write_rows

    def spec(task: str, seed: int) -> RunSpec:
        layout = cfg.rotation_layout if task == "rotation" else cfg.transport_layout
        length = cfg.rotation_episode_length if task == "rotation" else cfg.transport_episode_length
        train = replace(cfg.train, progress=False)
        options = {"max_steps": length, "obstacles": layout, "obstacle_vision": cfg.obstacle_vision}
        if task == "transport":  # the transport recipe's success rule, discount and budget
            options["success"] = cfg.transport_success
            train = replace(train, ppo=replace(train.ppo, gamma=0.995), key_metric="performance",
                            total_steps=cfg.transport_total_steps or train.total_steps)
        return RunSpec(f"{task}-{layout}-seed{seed}", studies.train_run, dict(
            task=task_class(task), make_env=make_env, model_factory=SimModelFactory(),
            train=train, seed=seed, n_agents=cfg.n_agents, env_options=options,
            eval_episodes=cfg.final_eval_episodes, eval_steps=cfg.final_eval_steps,
            eval_envs=cfg.final_eval_envs, video_steps=cfg.video_steps, layout=layout))

    rows = run_study([spec(t, s) for t in cfg.tasks for s in cfg.seeds], cfg.study_dir, cfg.sweep)
    ok = [r for r in rows if r["status"] == "ok"]
    summary = studies.group_spread(ok, "task", ["eval_abs_omega", "eval_success",
                                                "eval_time_to_success", "eval_rod_distance", "final"])
    for row in summary:
        row["layout"] = cfg.rotation_layout if row["task"] == "rotation" else cfg.transport_layout
    write_rows(summary, cfg.study_dir / "obstacles.csv")
    series = {}
    for task in cfg.tasks:
        done = [r for r in ok if r["task"] == task]
        if done:
            metric = "abs_omega" if task == "rotation" else "performance"
            ep, mean, std = studies.mean_curve([studies.read_curve(cfg.study_dir / r["name"] / "curve.csv",
                                                                   metric) for r in done])
            series[f"{task} ({metric}, {len(done)} seeds)"] = (ep, mean, std)
            studies.log_study_scalars(cfg.study_dir, f"obstacles/{task}_{metric}", list(zip(ep, mean)))
    png = studies.plot_lines(cfg.study_dir / "learning_curves.png", series, xlabel="training episode",
                             ylabel="per-action performance", title="With obstacles (mean +- std)")
    for row in summary:
        what = (f"success {row['eval_success_mean']:.2f} +- {row['eval_success_std']:.2f}"
                if row["task"] == "transport" else
                f"|omega| {row['eval_abs_omega_mean']:.4g} +- {row['eval_abs_omega_std']:.2g}")
        print(f"{row['task']} ({row['layout']}): {what} over {row['runs']} seeds")
    print(studies.outputs_line(cfg.study_dir / "obstacles.csv", png))
    return summary


main = recipe_main(PRESETS, "obstacles.py", run)  # parse the CLI, then run

if __name__ == "__main__":
    main(exit_on_error=True)
