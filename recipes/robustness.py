"""Robustness to malfunctioning robots (paper Fig. 6C): a trained rotation policy evaluated with a
fraction p = 0, 0.1, ..., 1 of the robots acting randomly, a fresh random subset every step.

    python recipes/robustness.py quick                                # smoke test, seconds
    python recipes/robustness.py paper --run runs/rotation/counterfactual-ippo-n30-seed0
    python recipes/robustness.py paper                                # trains the policy first

Writes robustness.csv (per fraction: rod |omega| and the net rotation rate, each normalised to
p = 0 and above the all-random floor, with their spread over episodes, the measured share of
changed actions, the touching fraction and the robot-rod distance), robustness.png
(with the ``plots`` extra; the paper's points dashed) and tb/ (``robustness/*`` against 100 p)
into the study directory. Wiring only: ``swarm_rl.studies``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Literal

from swarm_rl.config import ROTATION_STUDY_TRAIN, PolicyStudyConfig, recipe_main

PAPER = ((0.0, 0.2, 0.5, 0.7, 1.0), (1.0, 1.0, 0.3, 0.0, 0.0))
"""The paper's normalised performance against the malfunction fraction (MODEL.md §12.5)."""


@dataclass(frozen=True)
class RobustnessConfig(PolicyStudyConfig):
    """A trained rotation policy under malfunctions."""

    fractions: tuple[float, ...] = tuple(round(0.1 * i, 1) for i in range(11))
    """Malfunction fractions p (each in [0, 1]); results are normalised to p = 0 (or the first)."""
    n_agents: int | None = None
    """Swarm size of the evaluation; None = the training size."""
    physics: Literal["reference", "experiment"] | None = None
    """Physics preset of the evaluation; None = the one the policy was trained with."""
    study_dir: Path = Path("runs/studies/robustness")
    """Study directory."""

    _RULES = (("fractions", lambda f: bool(f) and all(0.0 <= p <= 1.0 for p in f),
               "values in [0, 1]"),)


PRESETS = {
    "quick": ("Smoke test: a tiny policy, 3 fractions, 2 short episodes each.",
              RobustnessConfig.quick("robustness", fractions=(0.0, 0.5, 1.0), train_n_agents=8)),
    "paper": ("The study: fractions 0 to 1 in steps of 0.1, 10 episodes of 1000 actions each, of "
              "a policy of the default rotation preset (trained first unless --run is given).",
              RobustnessConfig(train=ROTATION_STUDY_TRAIN)),
}

ROW_LINE = ("p={fraction:.1f}: |omega| {abs_omega_mean:.4g} -> {normalised:.3f} +- {normalised_std:.2f}, "
            "net {net_normalised:.3f}, above random {above_random:.3f}, changed actions "
            "{action_changed:.3f}, touching {touch_fraction:.2f}, rod distance {rod_distance:.1f} um")
"""What the recipe prints per malfunction fraction."""


def run(cfg: RobustnessConfig) -> list[dict]:
    """Get the policy, sweep the fractions, write the outputs; returns the rows."""
    from torchrl.envs import TransformedEnv

    from swarm_rl import load_run, studies
    from swarm_rl.envs import make_env
    from swarm_rl.envs.model import SimModelFactory
    from swarm_rl.envs.tasks import task_class
    from swarm_rl.envs.transforms import MalfunctionTransform
    from swarm_rl.sweep import write_rows
    from swarm_rl.training import seed_everything

    run = studies.policy_run(cfg.study_dir, cfg.run, task=task_class("rotation"), make_env=make_env,
                             model_factory=SimModelFactory(), train=cfg.train,
                             n_agents=cfg.train_n_agents, episode_length=cfg.train_episode_length,
                             eval_steps=cfg.max_steps,
                             sweep=replace(cfg.sweep, workers=min(cfg.sweep.workers, 1)))
    policy, options = load_run(run, expect={"task": "rotation"})
    options = {**options, "max_steps": cfg.max_steps}
    options.pop("task")
    if cfg.n_agents is not None:
        options["n_agents"] = cfg.n_agents
    if cfg.physics is not None:
        options["physics"] = cfg.physics

    def make_eval_env(p: float, seed: int):
        env = make_env("rotation", **options, num_envs=min(cfg.eval_envs, cfg.episodes), seed=seed)
        return TransformedEnv(env, MalfunctionTransform(p, seed=seed)) if p > 0 else env

    seed_everything(cfg.eval_seed)  # the policy samples its actions from torch's generator
    rows = studies.malfunction_sweep(policy, make_eval_env, cfg.fractions, episodes=cfg.episodes,
                                     max_steps=cfg.max_steps, seed=cfg.eval_seed)
    for r in rows:
        r["policy"] = str(run)
    write_rows(rows, cfg.study_dir / "robustness.csv")
    studies.log_study_scalars(cfg.study_dir, "robustness/normalised_abs_omega",
                              [(round(100 * r["fraction"]), r["normalised"]) for r in rows])
    studies.log_study_scalars(cfg.study_dir, "robustness/normalised_net_omega",
                              [(round(100 * r["fraction"]), r["net_normalised"]) for r in rows])
    x = [r["fraction"] for r in rows]
    png = studies.plot_lines(cfg.study_dir / "robustness.png", {
        "rod |omega| (mean +- std over episodes)": (x, [r["normalised"] for r in rows],
                                                   [r["normalised_std"] for r in rows]),
        "net rotation rate": (x, [r["net_normalised"] for r in rows],
                              [r["net_normalised_std"] for r in rows])},
        xlabel="malfunction fraction", ylabel="performance / performance at p = 0",
        title=f"Robustness ({options['n_agents']} robots)", reference=(*PAPER, "paper Fig. 6C"))
    studies.print_rows(rows, ROW_LINE)
    print(studies.outputs_line(cfg.study_dir / "robustness.csv", png))
    return rows


main = recipe_main(PRESETS, "robustness.py", run)  # parse the CLI, then run

if __name__ == "__main__":
    main(exit_on_error=True)
