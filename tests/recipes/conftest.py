"""Shared fixtures of the recipe tests: tiny trained runs reused by the study recipes."""

import importlib.util
import sys
from pathlib import Path

import pytest

RECIPES = Path(__file__).resolve().parents[2] / "recipes"

# 6 robots, 2 envs, updates every 5 actions, 2 updates, 1 evaluation episode of 10 actions.
TINY_TRAIN = ["--n-agents", "6", "--num-envs", "2", "--steps-per-batch", "5", "--total-steps", "20",
              "--final-eval-episodes", "1", "--final-eval-steps", "10", "--final-eval-envs", "1",
              "--checkpoint-every", "0", "--render-every", "0", "--histogram-every", "0",
              "--no-progress"]


def load_recipe(name):
    """Import recipes/<name>.py as a module (recipes are scripts, not a package)."""
    spec = importlib.util.spec_from_file_location(f"recipe_{name}", RECIPES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses resolve their annotations through sys.modules
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="session")
def recipe():
    """``recipe(name)``: the recipe module (test files cannot import conftest)."""
    return load_recipe


@pytest.fixture(scope="session")
def tiny_rotation_run(tmp_path_factory):
    """A rotation policy trained for 20 actions (6 robots, team reward): a real run directory."""
    run_dir = tmp_path_factory.mktemp("tiny") / "rotation"
    load_recipe("rotation").main(["quick", *TINY_TRAIN, "--reward", "team", "--episode-length", "8",
                                  "--run-dir", str(run_dir)])
    return run_dir


@pytest.fixture(scope="session")
def tiny_transport_run(tmp_path_factory):
    """A transport policy trained for 20 actions (6 robots, team reward)."""
    run_dir = tmp_path_factory.mktemp("tiny") / "transport"
    load_recipe("transport").main(["quick", *TINY_TRAIN, "--reward", "team", "--episode-length",
                                   "8", "--run-dir", str(run_dir)])
    return run_dir
