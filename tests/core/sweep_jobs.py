"""Run functions for the sweep tests (module-level, so spawn workers and Ray can import them)."""

import os
from pathlib import Path


def square(run_dir: Path, x: int, log: str) -> dict:
    with open(log, "a") as f:
        f.write(f"{x}\n")
    (run_dir / "artifact.txt").write_text(str(x))
    return {"y": x * x}


def flaky(run_dir: Path, fail_times: int) -> dict:
    """Fails its first ``fail_times`` attempts (counted in its run directory), then succeeds."""
    counter = run_dir / "calls"
    calls = int(counter.read_text()) + 1 if counter.exists() else 1
    counter.write_text(str(calls))
    if calls <= fail_times:
        raise RuntimeError(f"deliberate failure on call {calls}")
    return {"calls": calls}


def dies_once(run_dir: Path) -> dict:
    """Kills its own worker process on the first call, succeeds on the second."""
    counter = run_dir / "calls"
    calls = int(counter.read_text()) + 1 if counter.exists() else 1
    counter.write_text(str(calls))
    if calls == 1:
        os._exit(3)
    return {"calls": calls}
