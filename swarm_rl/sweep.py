"""Sweeps: the tens of independent runs of a study, in parallel worker processes or on Ray.

A study recipe lists :class:`RunSpec` s (a picklable function and its arguments, one run directory
each) and calls :func:`run_study`: runs whose directory already holds a complete ``result.json``
are skipped (resume), the others run in ``spawn`` worker processes (``concurrent.futures``) or,
with ``ray_address``, as Ray tasks; a failed or killed run is retried up to ``max_attempts`` times,
and every finished run is recorded at once, so no finished run is lost. Rows go to the study CSV.
"""

from __future__ import annotations

import csv
import json
import math
import os
import tempfile
import time
import traceback
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["RunSpec", "SweepConfig", "run_study", "load_result", "write_rows", "RESULT_FILE"]

RESULT_FILE = "result.json"
"""Written into a run directory when, and only when, its run finished."""


@dataclass(frozen=True)
class RunSpec:
    """One run of a study: ``fn(run_dir=<study dir>/<name>, **kwargs)`` returns a flat mapping
    of results (numbers or strings). ``fn`` must be picklable (a module-level function or a
    ``functools.partial`` of one) and importable by the workers."""

    name: str
    """Unique within the study; also the run directory's name (letters, digits, ``-_.=``)."""
    fn: Callable[..., Mapping[str, Any]]
    """The run; it writes what it likes into ``run_dir`` and returns its results."""
    kwargs: Mapping[str, Any] = field(default_factory=dict)
    """Arguments of ``fn``; the scalar ones are also written as columns of the study CSV."""

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name or not all(
                c.isalnum() or c in "-_.=" for c in self.name) or self.name.startswith("."):
            raise ValueError(f"RunSpec.name must be a non-empty name of letters, digits and -_.= "
                             f"(a directory name), got {self.name!r}")
        if not callable(self.fn):
            raise TypeError(f"RunSpec.fn must be callable, got {self.fn!r}")
        if "run_dir" in self.kwargs:
            raise ValueError(f"RunSpec {self.name}: kwargs must not hold run_dir (it is the "
                             "study's <study dir>/<name>)")


@dataclass(frozen=True)
class SweepConfig:
    """How a study's runs are executed."""

    workers: int = 2
    """Parallel worker processes (local); 0 = run one after the other in this process."""
    ray_address: str | None = None
    """Run each training as a Ray task on this cluster ("auto", "ray://host:10001", or "local"
    for a new local instance) instead of local processes; needs the ``ray`` extra."""
    max_attempts: int = 2
    """Attempts per run before it is reported as failed (a killed local worker costs each run
    then in flight one attempt)."""
    ray_num_cpus: float = 1.0
    """CPUs Ray reserves per task."""

    def __post_init__(self) -> None:
        if not isinstance(self.workers, int) or self.workers < 0:
            raise ValueError(f"workers must be an int >= 0, got {self.workers!r}")
        if not isinstance(self.max_attempts, int) or self.max_attempts < 1:
            raise ValueError(f"max_attempts must be an int >= 1, got {self.max_attempts!r}")
        if not self.ray_num_cpus > 0:
            raise ValueError(f"ray_num_cpus must be > 0, got {self.ray_num_cpus!r}")


def load_result(run_dir: str | os.PathLike) -> dict | None:
    """The record of a finished run (``result.json``), or None if the run is not complete."""
    path = Path(run_dir) / RESULT_FILE
    try:
        record = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(record, dict) or record.get("status") != "ok" or "result" not in record:
        return None
    return record


def _write_json_atomic(path: Path, payload: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(payload, f, indent=2, default=float)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _execute(fn, kwargs: Mapping[str, Any], run_dir: str) -> dict:
    """Worker side: run one spec, return its results and wall time."""
    Path(run_dir).mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    result = fn(run_dir=Path(run_dir), **dict(kwargs))
    if not isinstance(result, Mapping):
        raise TypeError(f"a run must return a mapping of results, got {type(result).__name__}")
    return {"result": dict(result), "seconds": time.perf_counter() - t0}


def _scalar_columns(mapping: Mapping[str, Any]) -> dict:
    return {k: v for k, v in mapping.items()
            if isinstance(v, (int, float, str, bool)) or v is None}


def run_study(specs: Sequence[RunSpec], study_dir: str | os.PathLike,
              config: SweepConfig = SweepConfig(), *, csv_name: str = "runs.csv",
              log: Callable[[str], None] | None = print) -> list[dict]:
    """Run every spec not yet complete in ``study_dir``; returns one row per spec (in the specs'
    order) and writes them to ``study_dir/csv_name``, rewritten after each finished run.

    Row: ``name``, ``status`` ("ok", "failed"), ``attempts``, ``seconds``, ``resumed`` (finished
    in an earlier call), ``error`` (last error of a failed run), the spec's scalar kwargs and the
    run's results.
    """
    names = [s.name for s in specs]
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise ValueError(f"run names must be unique within a study, repeated: {dupes}")
    study_dir = Path(study_dir)
    study_dir.mkdir(parents=True, exist_ok=True)
    rows: dict[str, dict] = {}
    todo = []
    for spec in specs:
        record = load_result(study_dir / spec.name)
        if record is not None:
            rows[spec.name] = _row(spec, record, resumed=True)
        else:
            todo.append(spec)
    say = log or (lambda _msg: None)
    if rows:
        say(f"{study_dir}: {len(rows)} of {len(specs)} runs already finished, skipped")

    def finished(spec: RunSpec, outcome: dict | None, attempts: int, error: str = "") -> None:
        if outcome is not None:
            record = {"status": "ok", "name": spec.name, "attempts": attempts, **outcome}
            _write_json_atomic(study_dir / spec.name / RESULT_FILE, record)
            rows[spec.name] = _row(spec, record)
            say(f"{spec.name}: done in {outcome['seconds']:.1f} s (attempt {attempts})")
        else:
            rows[spec.name] = _row(spec, {"status": "failed", "attempts": attempts,
                                          "error": error, "result": {}})
            say(f"{spec.name}: FAILED after {attempts} attempt(s): {error.splitlines()[-1] if error else ''}")
        write_rows([rows[n] for n in names if n in rows], study_dir / csv_name)

    if todo:
        if config.ray_address is not None:
            _run_ray(todo, study_dir, config, finished)
        elif config.workers == 0:
            _run_inline(todo, study_dir, config, finished)
        else:
            _run_processes(todo, study_dir, config, finished)
    out = [rows[n] for n in names]
    write_rows(out, study_dir / csv_name)
    return out


def _row(spec: RunSpec, record: dict, resumed: bool = False) -> dict:
    error = (record.get("error") or "").strip()
    return {"name": spec.name, "status": record["status"], "attempts": record.get("attempts", 1),
            "seconds": record.get("seconds", math.nan), "resumed": resumed,
            "error": error.splitlines()[-1] if error else "",
            **_scalar_columns(spec.kwargs), **_scalar_columns(record["result"])}


def _error_text(e: BaseException) -> str:
    return "".join(traceback.format_exception_only(type(e), e)).strip()


def _run_inline(todo, study_dir, config, finished) -> None:
    for spec in todo:
        error = ""
        for attempt in range(1, config.max_attempts + 1):
            try:
                outcome = _execute(spec.fn, spec.kwargs, str(study_dir / spec.name))
            except Exception as e:  # a run's failure is recorded, the study goes on
                error = _error_text(e)
                continue
            finished(spec, outcome, attempt)
            break
        else:
            finished(spec, None, config.max_attempts, error)


def _run_processes(todo, study_dir, config, finished) -> None:
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    attempts = {s.name: 0 for s in todo}
    errors = {s.name: "" for s in todo}
    pending = list(todo)
    while pending:
        ctx = multiprocessing.get_context("spawn")  # no forked torch/numba/OpenMP state
        with ProcessPoolExecutor(max_workers=min(config.workers, len(pending)),
                                 mp_context=ctx) as pool:
            futures = {}
            for spec in pending:
                attempts[spec.name] += 1
                futures[pool.submit(_execute, spec.fn, spec.kwargs,
                                    str(study_dir / spec.name))] = spec
            pending = []
            broken = False
            while futures:
                done, _ = wait(futures, return_when=FIRST_COMPLETED)
                for fut in done:
                    spec = futures.pop(fut)
                    try:
                        outcome = fut.result()
                    except BrokenProcessPool:  # a worker was killed: every run in flight lost
                        broken = True
                        errors[spec.name] = "worker process died (killed?) during the run"
                        outcome = None
                    except Exception as e:
                        errors[spec.name] = _error_text(e)
                        outcome = None
                    if outcome is not None:
                        finished(spec, outcome, attempts[spec.name])
                    elif attempts[spec.name] < config.max_attempts:
                        if broken:
                            pending.append(spec)  # resubmitted to a fresh pool
                        else:
                            attempts[spec.name] += 1
                            futures[pool.submit(_execute, spec.fn, spec.kwargs,
                                                str(study_dir / spec.name))] = spec
                    else:
                        finished(spec, None, attempts[spec.name], errors[spec.name])


def _run_ray(todo, study_dir, config, finished) -> None:
    try:
        import ray
    except ImportError as e:
        raise ImportError("ray_address is set but Ray is not installed: pip install "
                          "'swarm-rl[ray]' (or drop --ray-address to use local processes)") from e
    if not ray.is_initialized():
        ray.init(address=None if config.ray_address == "local" else config.ray_address,
                 include_dashboard=False, log_to_driver=False)
    # Ray retries a task whose worker died (max_retries) and one that raised (retry_exceptions).
    remote = ray.remote(num_cpus=config.ray_num_cpus, max_retries=config.max_attempts - 1,
                        retry_exceptions=True)(_execute_counted)
    for s in todo:  # attempts are counted afresh in each call of run_study
        (study_dir / s.name / ".attempts").unlink(missing_ok=True)
    refs = {remote.remote(s.fn, s.kwargs, str(study_dir / s.name)): s for s in todo}
    while refs:
        done, _ = ray.wait(list(refs), num_returns=1)
        for ref in done:
            spec = refs.pop(ref)
            try:
                outcome = ray.get(ref)
            except Exception as e:  # RayTaskError (after the retries), WorkerCrashedError, ...
                finished(spec, None, config.max_attempts, _error_text(e))
                continue
            finished(spec, outcome, outcome.pop("attempt"))


def _execute_counted(fn, kwargs, run_dir: str) -> dict:
    """:func:`_execute` that counts its attempts in the run directory (a Ray retry is a new call
    of the task; the count survives a killed worker)."""
    path = Path(run_dir) / ".attempts"
    Path(run_dir).mkdir(parents=True, exist_ok=True)
    try:
        attempt = int(path.read_text()) + 1
    except (OSError, ValueError):
        attempt = 1
    path.write_text(str(attempt))
    out = _execute(fn, kwargs, run_dir)
    out["attempt"] = attempt
    return out


def write_rows(rows: Sequence[Mapping[str, Any]], path: str | os.PathLike) -> Path:
    """Write dict rows as CSV with the union of their keys as columns (first-seen order)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    columns: list[str] = []
    for row in rows:
        columns += [k for k in row if k not in columns]
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=columns)
        writer.writeheader()
        for row in rows:
            writer.writerow(dict(row))
    os.replace(tmp, path)
    return path
