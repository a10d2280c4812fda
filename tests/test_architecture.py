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
    modules = {f"swarm_rl.{p.stem}" for p in (ROOT / "swarm_rl").glob("*.py") if p.stem != "__init__"}
    missing = modules - set(core["source_modules"])
    assert not missing, f"add {sorted(missing)} to the core contract in pyproject.toml"
    assert set(core["forbidden_modules"]) == {"swarm_rl.envs", "swarm_rl.rigs"}
    # the package root has a contract of its own: as a package it would take in envs and rigs
    root = next(c for c in contracts if c["name"].startswith("The package root"))
    assert root["source_modules"] == ["swarm_rl"] and root["as_packages"] is False
    assert set(root["forbidden_modules"]) == {"swarm_rl.envs", "swarm_rl.envs.**", "swarm_rl.rigs",
                                              "swarm_rl.rigs.**"}


def test_test_modules_have_unique_basenames():
    # pytest's default ("prepend") import mode imports test files by basename: two test_x.py in
    # different folders make the whole-suite run fail at collection.
    names = [p.name for p in (ROOT / "tests").rglob("test_*.py")]
    dupes = sorted({n for n in names if names.count(n) > 1})
    assert not dupes, f"test files sharing a basename: {dupes}"


def test_importing_the_rig_package_loads_no_torch():
    # Everything below rigs/env.py is numpy/OpenCV for a lab's own scripts; the TorchRL face is a
    # lazy export.
    import subprocess
    import sys

    code = ("import sys, swarm_rl.rigs as r; r.Calibration; r.ActionLoop; "
            "assert 'torch' not in sys.modules, 'torch loaded'; r.make_rig_env; "
            "assert 'torch' in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=300)
