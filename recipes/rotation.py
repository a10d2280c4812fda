"""Train a swarm to rotate the rod (MODEL.md §4.1 mode 3), then evaluate it.

    python recipes/rotation.py quick                     # learns in a few minutes on 2 cores
    python recipes/rotation.py paper --reward team       # the authors' settings, team reward
    python recipes/rotation.py quick --help              # every setting

Writes TensorBoard logs, config.json, checkpoint.pt and eval.json/eval.csv into the run
directory (``tensorboard --logdir runs``). Wiring only: the algorithm is ``swarm_rl.training``.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import tyro

from swarm_rl.training import PPOConfig, TrainConfig


@dataclass(frozen=True)
class RotationRecipeConfig:
    """Rotation task: reward the swarm for the rod's |dphi| per action."""

    reward: Literal["counterfactual", "team", "torque"] = "counterfactual"
    """Reward scheme: counterfactual credit (the paper's), the team reward, or the hand-made torque reward."""
    n_agents: int = 30
    """Swarm size N."""
    physics: Literal["reference", "experiment"] = "reference"
    """Physics preset: the authors' model, or the lab-calibrated one."""
    episode_length: int = 370
    """Actions per training episode (the paper: 370)."""
    credit_scale: float = 10.0
    """Counterfactual credit prefactor (the authors' CR_prefact)."""
    credit_substeps: int | None = None
    """Substeps of the counterfactual re-simulation model; None = the exact physics. 50 agrees
    with the exact credits to a correlation of 0.99998 at a fraction of the cost
    (benchmarks/credit.py)."""
    run_dir: Path | None = None
    """Run directory; None = runs/rotation/<reward>-<algorithm>-n<N>-seed<seed>."""
    resume: bool = False
    """Continue the run in run_dir from its checkpoint (counters, optimisers, RNG)."""
    final_eval_episodes: int = 10
    """Evaluation after training: episodes (the paper: 10), written to eval.json / eval.csv."""
    final_eval_steps: int = 1000
    """Evaluation after training: actions per episode (the paper: 1000)."""
    final_eval_envs: int = 5
    """Evaluation after training: envs simulated together."""
    train: Annotated[TrainConfig, tyro.conf.OmitArgPrefixes] = field(default_factory=TrainConfig)
    """Training loop, PPO, networks, collection, logging (flags without a prefix)."""

    def __post_init__(self) -> None:
        for name in ("n_agents", "episode_length", "final_eval_episodes", "final_eval_steps",
                     "final_eval_envs"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")


PRESETS = {
    "quick": ("Shows learning in a few minutes on 2 cores (20 robots, TorchRL-style PPO).",
              RotationRecipeConfig(n_agents=20, final_eval_episodes=4, final_eval_steps=400,
                             final_eval_envs=4,
                             train=TrainConfig(num_envs=4, steps_per_batch=15, total_steps=9_600,
                                               checkpoint_every=20, histogram_every=10,
                                               render_every=40, ppo=PPOConfig()))),
    "default": ("The learning target's setup: 30 robots, 100 episodes of 370 actions, tuned PPO.",
                RotationRecipeConfig(train=TrainConfig(num_envs=4, steps_per_batch=15,
                                                 total_steps=37_000, checkpoint_every=20,
                                                 histogram_every=10, render_every=50,
                                                 ppo=PPOConfig()))),
    "paper": ("The authors' settings: 30 robots, one env, updates every 60 actions, their PPO.",
              RotationRecipeConfig(train=TrainConfig(num_envs=1, steps_per_batch=60, total_steps=37_000,
                                               checkpoint_every=12, histogram_every=6,
                                               render_every=60, ppo=PPOConfig.paper()))),
}


def main(args: list[str] | None = None) -> dict:
    """Parse the CLI (a preset name, then overrides), train, evaluate; returns the eval summary."""
    cfg = tyro.extras.overridable_config_cli(PRESETS, args=args, prog="rotation.py")
    from swarm_rl.envs import make_env  # imported after parsing, so --help stays fast
    from swarm_rl.run import train_and_evaluate

    env_options = {"n_agents": cfg.n_agents, "physics": cfg.physics, "max_steps": cfg.episode_length}
    return train_and_evaluate("rotation", cfg, make_env, env_options,
                              report=("abs_omega", "rod_distance", "torque", "touch_fraction"))


if __name__ == "__main__":
    from swarm_rl.checkpoint import CheckpointError
    from swarm_rl.training import NonFiniteError

    try:
        main()
    except (NonFiniteError, CheckpointError, FileExistsError) as e:
        sys.exit(f"error: {e}")
