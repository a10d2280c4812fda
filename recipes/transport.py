"""Train a swarm to transport the rod onto a target segment (MODEL.md §4.1 mode 7), then
evaluate it.

    python recipes/transport.py quick                    # a few minutes on 2 cores
    python recipes/transport.py default                  # the learning target's setup
    python recipes/transport.py paper                    # the authors' settings
    python recipes/transport.py quick --help             # every setting

Writes TensorBoard logs, config.json, checkpoint.pt and eval.json/eval.csv into the run
directory (``tensorboard --logdir runs``). Wiring only: the algorithm is ``swarm_rl.training``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

# Only the torch-free configs before parsing, so that --help stays fast.
from swarm_rl.config import (TRANSPORT_DEFAULT_TRAIN, PPOConfig, RecipeConfig, TrainConfig,
                             recipe_main)


@dataclass(frozen=True)
class TransportRecipeConfig(RecipeConfig):
    """Transport task: the target segment lies 50 um away in a random direction and orientation;
    episodes end on success."""

    episode_length: int = 1000
    """Maximum actions per training episode (the paper's training episodes: Poisson(1000))."""
    success: Literal["mean", "every"] = "mean"
    """Success criterion: mean segment distance < 8 um (the paper's text) or every segment
    < 6 um (the authors' code)."""
    final_eval_episodes: int = 100
    """Evaluation after training: episodes (the paper: 100), written to eval.json / eval.csv."""
    final_eval_steps: int = 3000
    """Evaluation after training: maximum actions per episode (the paper: 3000)."""
    final_eval_envs: int = 10
    """Evaluation after training: envs simulated together."""

    def env_options(self) -> dict:
        return {**super().env_options(), "success": self.success}


REPORT = ("success", "time_to_success", "length", "rod_distance", "touch_fraction")
"""The eval metrics the recipe prints."""

_PPO = TRANSPORT_DEFAULT_TRAIN.ppo  # gamma 0.995: longer episodes than rotation's
PRESETS = {
    "quick": ("A few minutes on 2 cores: 20 robots, short episodes; shows the rod approaching "
              "the target (rollout/performance), not yet a high success rate.",
              TransportRecipeConfig(n_agents=20, episode_length=300, final_eval_episodes=4,
                              final_eval_steps=600, final_eval_envs=4,
                              train=TrainConfig(num_envs=4, steps_per_batch=15, total_steps=14_400,
                                                checkpoint_every=20, histogram_every=10,
                                                render_every=40, key_metric="performance",
                                                ppo=_PPO))),
    "default": ("The learning target's setup: 30 robots, tuned PPO, 60 000 actions in episodes "
                "of up to 1000 that end when every segment is within 6 um (success under both "
                "criteria).",
                TransportRecipeConfig(success="every", train=TRANSPORT_DEFAULT_TRAIN)),
    "paper": ("The authors' settings: 30 robots, one env, updates every 60 actions, their PPO, "
              "200 training episodes of about 1000 actions.",
              TransportRecipeConfig(train=TrainConfig(num_envs=1, steps_per_batch=60,
                                                total_steps=200_000, checkpoint_every=20,
                                                histogram_every=20, render_every=100,
                                                key_metric="success_rate", ppo=PPOConfig.paper()))),
}


def run(cfg: TransportRecipeConfig) -> dict:
    """Train, then evaluate; returns the eval summary."""
    from swarm_rl.envs import make_env
    from swarm_rl.envs.model import SimModelFactory
    from swarm_rl.envs.tasks import task_class
    from swarm_rl.run import train_and_evaluate

    return train_and_evaluate(task_class("transport"), cfg, make_env, REPORT,
                              model_factory=SimModelFactory(cfg.credit_substeps))


main = recipe_main(PRESETS, "transport.py", run)  # train, then evaluate; returns the eval summary

if __name__ == "__main__":
    main(exit_on_error=True)
