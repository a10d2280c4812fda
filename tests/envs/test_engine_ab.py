"""benchmarks/engine_ab.py's copies of the engine: each version must run its own kernels (a copy
that imported the installed engine would time as equal to it)."""

import importlib
import importlib.util
import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture()
def engine_ab(monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    env = dict(os.environ)
    spec = importlib.util.spec_from_file_location("engine_ab_under_test", ROOT / "benchmarks" / "engine_ab.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert dict(os.environ) == env  # importing it sets nothing for the tests after it (numba threads)
    return mod


def test_a_copy_imports_its_own_modules_only(engine_ab, tmp_path, monkeypatch):
    name = "_engine_ab_under_test"
    engine_ab._export("work", tmp_path, name)
    texts = {p.name: p.read_text() for p in (tmp_path / name).glob("*.py")}
    assert {"physics.py", "kernels.py", "lockstep.py", "forces.py"} <= set(texts)
    assert not any("swarm_rl.envs" in t for t in texts.values())
    assert texts["__init__.py"] == ""  # the engine alone: not the torch env's lazy exports
    monkeypatch.syspath_prepend(str(tmp_path))
    try:
        physics = importlib.import_module(f"{name}.physics")
        engine_ab._check_own(physics, name)
        assert Path(physics._lockstep.__file__).parent == tmp_path / name
    finally:
        for key in [k for k in sys.modules if k == name or k.startswith(name + ".")]:
            del sys.modules[key]


def test_a_copy_that_uses_the_installed_engine_is_refused(engine_ab):
    import swarm_rl.envs.physics as installed

    with pytest.raises(SystemExit, match="not its own copy"):
        engine_ab._check_own(installed, "_engine_ab_other")
