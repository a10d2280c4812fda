"""Checkpoints: everything needed to resume a run, written atomically, read without pickle code.

The training loop saves one after every ``checkpoint_every`` updates and at the end; ``--resume``
and ``swarm_rl.load_run`` read it. A checkpoint is a plain nested dict of tensors, numbers,
strings, lists and dicts, so ``torch.load(weights_only=True)`` can read it and loading never
executes code from the file.
"""

from __future__ import annotations

import os
import pickle
import random
import tempfile
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

FORMAT = "swarm_rl.checkpoint"
VERSION = 1
FILENAME = "checkpoint.pt"
REQUIRED = ("policy", "critic", "optim_actor", "optim_critic", "counters", "rng", "config", "meta")
"""Top-level entries of a checkpoint (besides ``format`` and ``version``)."""


class CheckpointError(ValueError):
    """A checkpoint that cannot be used: unreadable, truncated, foreign, or for another setup."""


def resolve_path(path: str | os.PathLike) -> Path:
    """A checkpoint file, or a run directory holding ``checkpoint.pt``."""
    path = Path(path)
    return path / FILENAME if path.is_dir() else path


def save_checkpoint(path: str | os.PathLike, state: Mapping[str, Any]) -> Path:
    """Write ``state`` to ``path`` atomically: a temp file in the same directory, fsync, then
    ``os.replace``, so a kill mid-write leaves the previous checkpoint intact."""
    path = resolve_path(path)
    missing = [k for k in REQUIRED if k not in state]
    if missing:
        raise ValueError(f"checkpoint state lacks {missing}; expected entries {list(REQUIRED)}")
    payload = {"format": FORMAT, "version": VERSION, **state}
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.chmod(tmp, 0o644)  # mkstemp makes it private; a checkpoint is an ordinary file
        with os.fdopen(fd, "wb") as f:
            torch.save(payload, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def load_checkpoint(path: str | os.PathLike, *, expect: Mapping[str, Any] | None = None) -> dict:
    """Read and validate a checkpoint (file or run directory).

    ``expect`` maps entries of the checkpoint's ``meta`` (e.g. ``task``, ``obs_dim``) to the
    values this run needs; any difference is a :class:`CheckpointError` naming both.
    """
    path = resolve_path(path)
    if not path.is_file():
        raise CheckpointError(f"no checkpoint at {path}")
    if not zipfile.is_zipfile(path):  # torch.save writes a zip archive; a cut one loses its index
        raise CheckpointError(f"{path} is not a readable checkpoint: not a complete torch zip "
                              "archive (truncated or corrupt?)")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        raise CheckpointError(
            f"{path}: refused to load: it holds objects other than tensors and plain containers, "
            "and only weights_only loading is allowed, so that no code from the file runs "
            f"({_unpickler_reason(e)})") from e
    except (RuntimeError, EOFError, OSError, zipfile.BadZipFile, ValueError, KeyError) as e:
        raise CheckpointError(f"{path} is not a readable checkpoint (truncated or corrupt?): "
                              f"{type(e).__name__}: {e}") from e
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a swarm_rl checkpoint (no '{FORMAT}' marker)")
    if state.get("version") != VERSION:
        raise CheckpointError(f"{path} has checkpoint version {state.get('version')!r}; "
                              f"this swarm_rl reads version {VERSION}")
    missing = [k for k in REQUIRED if k not in state]
    if missing:
        raise CheckpointError(f"{path} is incomplete: it lacks {missing}")
    for name, want in (expect or {}).items():
        have = state["meta"].get(name)
        if have != want:
            raise CheckpointError(f"{path} was trained with {name}={have!r}, but this run has "
                                  f"{name}={want!r}")
    return state


def rng_state() -> dict:
    """Global RNG states (torch, numpy, random) as weights_only-loadable values."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "numpy": {"kind": kind, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                  "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
        "random": _to_lists(random.getstate()),
    }


def set_rng_state(state: Mapping) -> None:
    """Restore what :func:`rng_state` captured."""
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state((n["kind"], n["keys"].numpy().astype(np.uint32), n["pos"],
                         n["has_gauss"], n["cached_gaussian"]))
    version, internal, gauss = state["random"]
    random.setstate((version, tuple(internal), gauss))


def _unpickler_reason(e: Exception) -> str:
    lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
    reason = [ln for ln in lines if "unsupported" in ln.lower() and "weights_only" not in ln]
    return (reason or lines or [type(e).__name__])[0][:300]


def _to_lists(x):
    return [_to_lists(v) for v in x] if isinstance(x, tuple) else x
