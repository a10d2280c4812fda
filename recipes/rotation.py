"""Train a swarm to rotate the rod (MODEL.md §4.1 mode 3), then evaluate it.

    python recipes/rotation.py quick                     # learns in a few minutes on 2 cores
    python recipes/rotation.py paper --reward team       # the authors' settings, team reward
    python recipes/rotation.py quick --help              # every setting

Writes TensorBoard logs, config.json, checkpoint.pt and eval.json/eval.csv into the run
directory (``tensorboard --logdir runs``). Wiring only: the algorithm is ``swarm_rl.training``.
"""

from __future__ import annotations

from dataclasses import dataclass

# Only the torch-free configs before parsing, so that --help stays fast.
from swarm_rl.config import PPOConfig, RecipeConfig, TrainConfig, recipe_cli


@dataclass(frozen=True)
class RotationRecipeConfig(RecipeConfig):
    """Rotation task: reward the swarm for the rod's |dphi| per action."""

    episode_length: int = 370
    """Actions per training episode (the paper: 370)."""
    final_eval_episodes: int = 10
    """Evaluation after training: episodes (the paper: 10), written to eval.json / eval.csv."""
    final_eval_steps: int = 1000
    """Evaluation after training: actions per episode (the paper: 1000)."""


REPORT = ("abs_omega", "rod_distance", "torque", "touch_fraction")
"""The eval metrics the recipe prints."""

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


def run(cfg: RotationRecipeConfig) -> dict:
    """Train, then evaluate; returns the eval summary."""
    from swarm_rl.envs import make_env
    from swarm_rl.envs.model import SimModelFactory
    from swarm_rl.envs.tasks import task_class
    from swarm_rl.run import train_and_evaluate

    return train_and_evaluate(task_class("rotation"), cfg, make_env, REPORT,
                              model_factory=SimModelFactory(cfg.credit_substeps))


def main(args: list[str] | None = None) -> dict:
    """Parse the CLI (a preset name, then overrides), train, evaluate; returns the eval summary."""
    return recipe_cli(PRESETS, "rotation.py", run, args)


if __name__ == "__main__":
    recipe_cli(PRESETS, "rotation.py", run, exit_on_error=True)
