"""Scalability (paper Fig. 6D, S12): a rotation policy trained at 30 robots evaluated without
retraining at 5 to 200 robots; optionally retrained at each size.

    python recipes/scalability.py quick                               # smoke test, seconds
    python recipes/scalability.py paper --run runs/rotation/counterfactual-ippo-n30-seed0
    python recipes/scalability.py paper --retrain --ray-address auto  # + one training per size

Writes scalability.csv (per size: rod |omega| and net rotation rate normalised to the training
size, spread over episodes, robots present and touching the rod; with --retrain also the
retrained policies' rows), scalability.png (``plots`` extra) and tb/ (``scalability/*`` against
N) into the study directory. Wiring only: ``swarm_rl.studies``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from swarm_rl.config import ROTATION_STUDY_TRAIN, PolicyStudyConfig, recipe_main

PAPER = ((9, 20, 35), (0.5, 1.0, 1.0))
"""The paper's normalised performance against N where it gives numbers (MODEL.md §12.6: trained
at about 35; about half at 9, unchanged at 20, maximal at the training size; beyond twice the
training size it only says "decreases")."""


@dataclass(frozen=True)
class ScalabilityConfig(PolicyStudyConfig):
    """A trained rotation policy at other swarm sizes."""

    sizes: tuple[int, ...] = (5, 9, 15, 20, 30, 45, 60, 100, 200)
    """Evaluation swarm sizes N."""
    retrain: bool = False
    """Also train a policy at each size (a sweep: local workers or Ray) and evaluate it there."""
    physics: Literal["reference", "experiment"] | None = None
    """Physics preset of the evaluation; None = the one the policy was trained with."""
    study_dir: Path = Path("runs/studies/scalability")
    """Study directory."""
    train_n_agents: int = 30
    """Training size of the policy trained when no run is given (and the normalisation size)."""

    _RULES = (("sizes", lambda s: bool(s) and all(isinstance(n, int) and 1 <= n <= 1000 for n in s),
               "ints in [1, 1000]"),)


PRESETS = {
    "quick": ("Smoke test: a tiny policy trained at 6, evaluated at 3, 6 and 12 robots.",
              ScalabilityConfig.quick("scalability", sizes=(3, 6, 12), train_n_agents=6)),
    "paper": ("The study: sizes 5-200, 10 episodes of 1000 actions, a policy of the default "
              "rotation preset at 30 robots (trained first unless --run is given).",
              ScalabilityConfig(train=ROTATION_STUDY_TRAIN)),
}

ROW_LINE = ("N={n_agents}{how}: |omega| {abs_omega_mean:.4g} -> {normalised:.3f}, touching "
            "{touching:.1f} robots")
"""What the recipe prints per swarm size (``how``: whether retrained there)."""


def run(cfg: ScalabilityConfig) -> list[dict]:
    """Get the policy (and the retrained ones), evaluate; returns the rows."""
    from swarm_rl import load_run, studies
    from swarm_rl.envs import make_env
    from swarm_rl.envs.model import SimModelFactory
    from swarm_rl.envs.tasks import task_class
    from swarm_rl.sweep import write_rows
    from swarm_rl.training import seed_everything

    retrain = [n for n in cfg.sizes if n != cfg.train_n_agents] if cfg.retrain else []
    run = studies.policy_run(cfg.study_dir, cfg.run, task=task_class("rotation"), make_env=make_env,
                             model_factory=SimModelFactory(), train=cfg.train,
                             n_agents=cfg.train_n_agents, episode_length=cfg.train_episode_length,
                             eval_steps=cfg.max_steps, sweep=cfg.sweep, retrain=retrain)
    policy, options = load_run(run, expect={"task": "rotation"})
    options = {k: v for k, v in options.items() if k not in ("task", "n_agents")}
    options["max_steps"] = cfg.max_steps
    if cfg.physics is not None:
        options["physics"] = cfg.physics

    def make_eval_env(n: int, seed: int):
        return make_env("rotation", n_agents=n, **options, num_envs=min(cfg.eval_envs, cfg.episodes),
                        seed=seed)

    seed_everything(cfg.eval_seed)  # the policy samples its actions from torch's generator
    trained_at = int(load_run(run).env_options["n_agents"])
    rows = studies.size_sweep(policy, make_eval_env, cfg.sizes, reference_size=trained_at,
                              episodes=cfg.episodes, max_steps=cfg.max_steps, seed=cfg.eval_seed)
    for r in rows:
        r.update({"policy": str(run), "trained_at": trained_at, "retrained": False})
    retrained = []
    if cfg.retrain:
        for n in cfg.sizes:
            path = run if (n == trained_at) else cfg.study_dir / f"retrained-n{n}"
            if not (path / "checkpoint.pt").exists():
                continue
            (row,) = studies.size_sweep(load_run(path).policy, make_eval_env, [n], reference_size=n,
                                        episodes=cfg.episodes, max_steps=cfg.max_steps,
                                        seed=cfg.eval_seed)
            row.update({"policy": str(path), "trained_at": n, "retrained": True})
            retrained.append(row)
        base = next((r["abs_omega_mean"] for r in retrained if r["n_agents"] == trained_at), None)
        for r in retrained:  # normalised to the policy trained (and evaluated) at trained_at
            r["normalised"] = r["abs_omega_mean"] / base if base else float("nan")
            r["normalised_to"] = trained_at
    write_rows(rows + retrained, cfg.study_dir / "scalability.csv")
    studies.log_study_scalars(cfg.study_dir, "scalability/normalised_abs_omega",
                              [(r["n_agents"], r["normalised"]) for r in rows])
    studies.log_study_scalars(cfg.study_dir, "scalability/touching_robots",
                              [(r["n_agents"], r["touching"]) for r in rows])
    series = {f"trained at {trained_at}, not retrained": (
        [r["n_agents"] for r in rows], [r["normalised"] for r in rows],
        [r["normalised_std"] for r in rows])}
    if retrained:
        studies.log_study_scalars(cfg.study_dir, "scalability/retrained_normalised_abs_omega",
                                  [(r["n_agents"], r["normalised"]) for r in retrained])
        series["retrained at each N"] = ([r["n_agents"] for r in retrained],
                                         [r["normalised"] for r in retrained], None)
    png = studies.plot_lines(cfg.study_dir / "scalability.png", series, xlabel="swarm size N",
                             ylabel=f"|omega| / |omega| at N = {trained_at}", logx=True,
                             title="Scalability", reference=(*PAPER, "paper Fig. 6D (trained at ~35)"))
    studies.print_rows([{**r, "how": " (retrained)" if r["retrained"] else ""}
                        for r in rows + retrained], ROW_LINE)
    print(studies.outputs_line(cfg.study_dir / "scalability.csv", png))
    return rows + retrained


main = recipe_main(PRESETS, "scalability.py", run)  # parse the CLI, then run

if __name__ == "__main__":
    main(exit_on_error=True)
