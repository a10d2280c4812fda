"""512-bit builds of the lane-parallel kernels (envs/simd.py): same bits, wider vectors, opt-out."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest
from numba import njit
from numba.core.registry import CPUDispatcher

from swarm_rl.envs import lockstep, sensing, simd

wide_only = pytest.mark.skipif(not simd.ACTIVE, reason="needs a CPU with AVX-512F (or opted out)")


@njit(error_model="numpy")
def _scaled(a, out):
    for k in range(a.shape[0]):
        out[k] = (a[k] * 3.0 + 1.0) / (a[k] + 2.0)


@njit(error_model="numpy")
def _calls_scaled(a):
    out = np.empty_like(a)  # an @overload numba compiles for the default target
    _scaled(a, out)
    return out


@wide_only
def test_wide_copy_same_bits_and_512_bit_vectors():
    a = np.random.default_rng(0).uniform(-1.0, 5.0, 1000)
    w = simd.wide(_calls_scaled)
    assert isinstance(w, simd._DISPATCHER) and simd.wide(_calls_scaled) is w
    assert np.array_equal(w(a), _calls_scaled(a))  # callees and overloads compile too
    assert simd._COPIES[_scaled] is not _scaled
    sig = next(iter(simd._COPIES[_scaled].overloads))
    assert "zmm" in simd._COPIES[_scaled].inspect_asm(sig)  # (numba's default on Intel: ymm)


def test_kernels_are_wide_where_active():
    for fn in (lockstep.simulate_groups, sensing._observe_parallel, sensing._observe_rows):
        if simd.ACTIVE:
            assert isinstance(fn, simd._DISPATCHER)
            assert fn.targetctx.codegen()._tm_features.endswith(",-prefer-256-bit")
        else:
            assert isinstance(fn, CPUDispatcher)


def test_wide_leaves_plain_functions_and_the_default_build_alone():
    def plain(x):
        return x

    assert simd.wide(plain) is plain
    from swarm_rl.envs import kernels

    assert isinstance(kernels.simulate, CPUDispatcher)  # the scalar kernel keeps numba's tuning


@pytest.mark.parametrize("env", [{simd.ENV_VAR: "0"}, {"NUMBA_CPU_FEATURES": ""}])
def test_opt_out(env):
    code = ("from swarm_rl.envs import simd, lockstep; "
            "print(simd.ACTIVE, type(lockstep.simulate_groups).__name__)")
    out = subprocess.run([sys.executable, "-c", code], env={**os.environ, **env},
                         capture_output=True, text=True, check=True).stdout.split()
    assert out == ["False", "CPUDispatcher"]


def test_numba_default_build_keeps_its_features_when_simd_is_imported_first():
    code = ("from swarm_rl.envs import simd; from numba.core import registry; "
            "print(registry.cpu_target.target_context.codegen()._tm_features.split(',')[-1])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out != "-prefer-256-bit"


def test_falls_back_to_the_default_build_when_numba_refuses_the_wide_target():
    code = ("import numba.core.dispatcher as d\n"
            "init = d.Dispatcher.__init__\n"
            "def refuse(self, *a, **k):\n"
            "    if type(self).__name__ == 'WideDispatcher':\n"
            "        raise RuntimeError('no second target in this numba')\n"
            "    init(self, *a, **k)\n"
            "d.Dispatcher.__init__ = refuse\n"
            "from swarm_rl.envs import simd, lockstep\n"
            "print(simd.ACTIVE, type(lockstep.simulate_groups).__name__, len(simd._COPIES))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split()
    assert out == ["False", "CPUDispatcher", "0"]
