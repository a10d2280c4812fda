"""The layering of STYLE.md: the import-linter contract covers every core module."""

from __future__ import annotations

import pathlib

import pytest

tomllib = pytest.importorskip("tomllib")  # Python >= 3.11

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_core_contract_lists_every_core_module():
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())
    contracts = config["tool"]["importlinter"]["contracts"]
    core = next(c for c in contracts if c["name"].startswith("The core never imports"))
    modules = {"swarm_rl"} | {f"swarm_rl.{p.stem}" for p in (ROOT / "swarm_rl").glob("*.py")
                              if p.stem != "__init__"}
    missing = modules - set(core["source_modules"])
    assert not missing, f"add {sorted(missing)} to the core contract in pyproject.toml"
    assert set(core["forbidden_modules"]) == {"swarm_rl.envs", "swarm_rl.rigs"}
