"""The study recipes' configs: the shared bases in swarm_rl.config (counts checked by name, the
quick preset factory) as each study recipe uses them."""

from pathlib import Path

import pytest

from swarm_rl.config import (QUICK_STUDY_TRAIN, ROTATION_DEFAULT_TRAIN, ROTATION_STUDY_TRAIN,
                             PolicyStudyConfig, TrainingStudyConfig, check_at_least_one)

# (recipe, config class, a count field of the shared base, a count field of the recipe's own)
STUDIES = [("robustness", "RobustnessConfig", "episodes", None),
           ("scalability", "ScalabilityConfig", "train_episode_length", None),
           ("transport_study", "TransportStudyConfig", "eval_envs", "density_episodes"),
           ("obstacles", "ObstaclesConfig", "final_eval_steps", "rotation_episode_length"),
           ("reward_comparison", "RewardComparisonConfig", "n_agents", "episode_length")]


def test_check_at_least_one_names_the_first_bad_field():
    cfg = PolicyStudyConfig(episodes=1, max_steps=1)
    check_at_least_one(cfg, ("episodes", "max_steps"))
    object.__setattr__(cfg, "max_steps", 0)
    with pytest.raises(ValueError, match="max_steps must be >= 1, got 0"):
        check_at_least_one(cfg, ("episodes", "max_steps"))


@pytest.mark.parametrize("name, cls_name, base_field, own_field", STUDIES)
def test_counts_of_the_base_and_of_the_study_are_checked(recipe, name, cls_name, base_field,
                                                         own_field):
    cls = getattr(recipe(name), cls_name)
    for field in filter(None, (base_field, own_field)):
        with pytest.raises(ValueError, match=f"{field} must be >= 1, got 0"):
            cls(**{field: 0})


@pytest.mark.parametrize("name, cls_name, base_field, own_field", STUDIES)
def test_quick_preset_is_small_and_named_after_the_study(recipe, name, cls_name, base_field,
                                                         own_field):
    module = recipe(name)
    quick = module.PRESETS["quick"][1]
    assert isinstance(quick, getattr(module, cls_name))
    assert quick.study_dir.name.endswith("-quick")
    assert quick.train.total_steps <= 240  # a smoke test: a few updates, never a study's budget
    assert module.PRESETS["paper"][1].train.total_steps >= 37_000


def test_quick_factory_defaults_and_overrides():
    cfg = PolicyStudyConfig.quick("x", episodes=3)
    assert (cfg.study_dir, cfg.train, cfg.episodes, cfg.max_steps) == (
        Path("runs/studies/x-quick"), QUICK_STUDY_TRAIN, 3, 30)
    cfg = TrainingStudyConfig.quick("y", n_agents=4)
    assert (cfg.seeds, cfg.n_agents, cfg.final_eval_episodes) == ((0,), 4, 2)
    with pytest.raises(ValueError, match="seeds must be non-empty"):
        TrainingStudyConfig(seeds=())


def test_rotation_studies_train_the_default_rotation_preset(recipe):
    assert recipe("rotation").PRESETS["default"][1].train == ROTATION_DEFAULT_TRAIN
    assert ROTATION_STUDY_TRAIN.total_steps == ROTATION_DEFAULT_TRAIN.total_steps
    assert ROTATION_STUDY_TRAIN.render_every == 0
    for name in ("robustness", "scalability", "reward_comparison"):
        assert recipe(name).PRESETS["paper"][1].train == ROTATION_STUDY_TRAIN
