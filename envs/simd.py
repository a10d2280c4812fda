"""512-bit vectors for the lane-parallel kernels, without changing how the rest of numba compiles.

LLVM tunes for 256-bit vectors on AVX-512 CPUs (the ``prefer-256-bit`` tuning of Intel cores),
and numba fixes its code generator's CPU features once per process (``NUMBA_CPU_FEATURES``).
The lock-step kernel and the perception kernel run their inner loops over 32 lanes or objects;
with 512-bit vectors they run faster, while the scalar physics kernel gets slower (figures in
``docs/engine.md``), so a process-wide switch is the wrong tool. :func:`wide` compiles one entry point, and every numba function it calls, with
a second code generator that has ``prefer-256-bit`` turned off; everything else in the process
keeps numba's defaults. The floating-point operations are the same (no fast-math), so results
are bit-for-bit those of the default build (``tests/envs/test_simd.py``).

Active only when the CPU has AVX-512F, ``NUMBA_CPU_FEATURES`` is not set (a user's explicit
choice wins) and ``SWARM_RL_WIDE_VECTORS`` is not ``0``; otherwise, or should numba's internals
not accept the second target (a small probe is compiled through it at import, cached after the
first run), :func:`wide` returns the function as it was (``ACTIVE`` says which). The copies are
cached on disk like the originals (their entries are keyed by CPU features).
"""

from __future__ import annotations

import os
import types as _pytypes

import numpy as np
from numba import njit
from numba.core import config, dispatcher
from numba.core.caching import NullCache

ENV_VAR = "SWARM_RL_WIDE_VECTORS"


def _host_features() -> str:
    from numba.core import codegen

    return codegen.get_host_cpu_features()


def _wanted() -> bool:
    if os.environ.get(ENV_VAR, "1").strip() == "0" or config.DISABLE_JIT:
        return False
    if config.CPU_FEATURES is not None:  # NUMBA_CPU_FEATURES set: the user chose
        return False
    return "+avx512f" in _host_features().split(",")


def _build_target():
    """A CPU target whose code generator prefers 512-bit vectors, sharing numba's typing."""
    from numba.core import cpu, registry, types
    from numba.core.base import _wrap_impl
    from numba.core.utils import threadsafe_cached_property

    class WideContext(cpu.CPUContext):
        def init(self):
            super().init()
            self.refresh()

        def get_function(self, fn, sig, _firstcall=True):
            # Implementations that numba compiles on demand for the default target (@overload
            # bodies, e.g. np.empty) are registered there only; lower them here from its table.
            try:
                return super().get_function(fn, sig, _firstcall)
            except NotImplementedError as exc:
                if not _firstcall:
                    raise
                fsig = sig.as_function()
                key = fn.get_impl_key(fsig) if isinstance(fn, types.Callable) else fn
                try:
                    impl = registry.cpu_target.target_context._defns[key].find(fsig.args)
                except Exception:
                    raise exc from None
                return _wrap_impl(impl, self, fsig)

    class WideTarget(registry.CPUTarget):
        @threadsafe_cached_property
        def _toplevel_target_context(self):
            registry.cpu_target.target_context  # numba's own first: it must not see the override
            saved = config.CPU_FEATURES
            config.CPU_FEATURES = _host_features() + ",-prefer-256-bit"
            try:
                return WideContext(self.typing_context, self._target_name)
            finally:
                config.CPU_FEATURES = saved

        @threadsafe_cached_property
        def _toplevel_typing_context(self):
            return registry.cpu_target.typing_context

    target = WideTarget("cpu")

    class WideDispatcher(dispatcher.Dispatcher):
        targetdescr = target

    target.target_context  # build it now: a failure falls back at import, not at first call
    return WideDispatcher


_DISPATCHER = None
ACTIVE = False
"""Whether :func:`wide` compiles with 512-bit vectors in this process."""
_COPIES: dict = {}


def _global_names(code) -> set:
    names = set(code.co_names)
    for const in code.co_consts:
        if isinstance(const, _pytypes.CodeType):
            names |= _global_names(const)
    return names


def wide(func):
    """The numba dispatcher ``func`` compiled for 512-bit vectors, with every numba function it
    calls (copies with the same code and options; globals rebound to the copies), or ``func``
    itself where that is not active."""
    if not ACTIVE or not isinstance(func, dispatcher.Dispatcher):
        return func
    if func in _COPIES:
        return _COPIES[func]
    py = func.py_func
    namespace = dict(py.__globals__)
    for name in _global_names(py.__code__):
        value = namespace.get(name)
        if isinstance(value, dispatcher.Dispatcher):
            namespace[name] = wide(value)
    copy = _pytypes.FunctionType(py.__code__, namespace, py.__name__, py.__defaults__,
                                 py.__closure__)
    copy.__qualname__, copy.__module__, copy.__doc__ = py.__qualname__, py.__module__, py.__doc__
    out = _DISPATCHER(py_func=copy, locals=dict(func.locals), targetoptions=dict(func.targetoptions))
    if not isinstance(func._cache, NullCache):  # cache=True: cache the copy too
        out.enable_caching()
    _COPIES[func] = out
    return out


@njit(cache=True, error_model="numpy")
def _probe_scale(a, c):
    for k in range(a.shape[0]):
        a[k] *= c


@njit(cache=True, error_model="numpy")
def _probe(n):
    a = np.arange(n) * 0.5  # an @overload compiled for the default target
    _probe_scale(a, 2.0)  # a numba function: its copy is compiled here too
    return a


def _activate() -> None:
    """Build the wide target and compile a probe through it (cached after the first run); on
    any failure (numba internals changed) stay with the default build."""
    global _DISPATCHER, ACTIVE
    if not _wanted():
        return
    try:
        _DISPATCHER = _build_target()
        ACTIVE = True
        if not np.array_equal(wide(_probe)(8), np.arange(8.0)):
            raise RuntimeError("wide build of the probe computed something else")
    except Exception:
        _DISPATCHER, ACTIVE = None, False
        _COPIES.clear()


_activate()
