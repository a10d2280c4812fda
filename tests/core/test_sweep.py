"""The sweep runner: resume, retries, failures reported, local processes, killed workers, Ray."""

import csv
import functools
import json

import pytest

import sweep_jobs
from swarm_rl.sweep import RESULT_FILE, RunSpec, SweepConfig, load_result, run_study


def _csv(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def _specs(log, xs=(1, 2, 3)):
    return [RunSpec(f"x={x}", sweep_jobs.square, {"x": x, "log": str(log)}) for x in xs]


def test_resume_skips_finished_runs_and_keeps_their_rows(tmp_path):
    log = tmp_path / "calls.log"
    study = tmp_path / "study"
    run_study(_specs(log, (1, 2)), study, SweepConfig(workers=0), log=None)
    assert log.read_text().split() == ["1", "2"]
    (study / "x=3").mkdir()
    (study / "x=3" / RESULT_FILE).write_text("{truncated")  # an interrupted write: not complete
    rows = run_study(_specs(log, (1, 2, 3)), study, SweepConfig(workers=0), log=None)
    assert log.read_text().split() == ["1", "2", "3"]  # only the unfinished run ran again
    assert [(r["name"], r["y"], r["resumed"]) for r in rows] == [
        ("x=1", 1, True), ("x=2", 4, True), ("x=3", 9, False)]
    table = _csv(study / "runs.csv")
    assert [(r["name"], r["status"], r["x"], r["y"]) for r in table] == [
        ("x=1", "ok", "1", "1"), ("x=2", "ok", "2", "4"), ("x=3", "ok", "3", "9")]
    assert load_result(study / "x=3")["result"] == {"y": 9}


def test_failing_run_is_retried_then_reported_without_losing_the_others(tmp_path):
    specs = [RunSpec("flaky", sweep_jobs.flaky, {"fail_times": 1}),
             RunSpec("broken", sweep_jobs.flaky, {"fail_times": 99}),
             *_specs(tmp_path / "log", (4,))]
    rows = {r["name"]: r for r in run_study(specs, tmp_path / "s", SweepConfig(workers=0,
                                                                                max_attempts=3), log=None)}
    assert (rows["flaky"]["status"], rows["flaky"]["attempts"], rows["flaky"]["calls"]) == ("ok", 2, 2)
    assert (rows["broken"]["status"], rows["broken"]["attempts"]) == ("failed", 3)
    assert "deliberate failure on call 3" in rows["broken"]["error"]
    assert rows["x=4"]["y"] == 16
    assert load_result(tmp_path / "s" / "broken") is None  # so a resumed study runs it again
    assert {r["name"]: r["status"] for r in _csv(tmp_path / "s" / "runs.csv")} == {
        "flaky": "ok", "broken": "failed", "x=4": "ok"}


def test_spawned_worker_processes_with_retries_and_a_killed_worker(tmp_path):
    # A worker that dies breaks the pool: every run in flight at that moment loses one attempt,
    # so runs that count their calls are kept out of the study with the dying worker.
    specs = [*_specs(tmp_path / "log", (1, 2)), RunSpec("dies", sweep_jobs.dies_once, {})]
    rows = {r["name"]: r for r in run_study(specs, tmp_path / "s", SweepConfig(workers=2,
                                                                                max_attempts=3), log=None)}
    assert all(r["status"] == "ok" for r in rows.values()), rows
    assert rows["dies"]["calls"] == 2
    assert (rows["x=1"]["y"], rows["x=2"]["y"]) == (1, 4)
    assert (tmp_path / "s" / "x=2" / "artifact.txt").read_text() == "2"  # own run directory
    flaky = run_study([RunSpec("flaky", sweep_jobs.flaky, {"fail_times": 1}),
                       *_specs(tmp_path / "log2", (3,))],
                      tmp_path / "f", SweepConfig(workers=2, max_attempts=3), log=None)
    assert {r["name"]: (r["status"], r.get("calls")) for r in flaky}["flaky"] == ("ok", 2)


def test_bad_specs_are_refused(tmp_path):
    with pytest.raises(ValueError, match="unique"):
        run_study(_specs(tmp_path / "l", (1, 1)), tmp_path, SweepConfig(workers=0))
    with pytest.raises(ValueError, match="directory name"):
        RunSpec("a/b", sweep_jobs.square)
    with pytest.raises(ValueError, match="run_dir"):
        RunSpec("a", sweep_jobs.square, {"run_dir": "x"})
    with pytest.raises(ValueError, match="max_attempts"):
        SweepConfig(max_attempts=0)


@pytest.mark.slow
def test_on_a_real_local_ray_instance(tmp_path):
    ray = pytest.importorskip("ray", reason="Ray is not installed (pip install 'swarm-rl[ray]')")
    import os
    from pathlib import Path

    here = str(Path(__file__).parent)  # Ray workers import sweep_jobs from here
    path = os.pathsep.join([here, *filter(None, [os.environ.get("PYTHONPATH")])])
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"PYTHONPATH": path}})
    try:
        specs = [*_specs(tmp_path / "log", (1, 2)), RunSpec("flaky", sweep_jobs.flaky, {"fail_times": 1}),
                 RunSpec("broken", sweep_jobs.flaky, {"fail_times": 99}),
                 RunSpec("dies", sweep_jobs.dies_once, {})]
        study = tmp_path / "s"
        rows = {r["name"]: r for r in run_study(specs, study, SweepConfig(ray_address="auto",
                                                                          max_attempts=2), log=None)}
    finally:
        ray.shutdown()
    assert (rows["x=1"]["y"], rows["x=2"]["y"]) == (1, 4)
    assert (rows["flaky"]["status"], rows["flaky"]["attempts"]) == ("ok", 2)
    assert (rows["dies"]["status"], rows["dies"]["calls"]) == ("ok", 2)  # the killed worker: retried
    assert rows["broken"]["status"] == "failed" and "deliberate failure" in rows["broken"]["error"]
    assert json.loads((study / "x=2" / RESULT_FILE).read_text())["result"] == {"y": 4}
    # a second call resumes: nothing finished runs again
    log_before = (tmp_path / "log").read_text()
    rows2 = run_study(specs[:2], study, SweepConfig(workers=0), log=None)
    assert all(r["resumed"] for r in rows2) and (tmp_path / "log").read_text() == log_before


def test_ray_address_without_ray_is_a_clear_error(tmp_path, monkeypatch):
    import builtins

    real_import = builtins.__import__

    def no_ray(name, *args, **kwargs):
        if name == "ray":
            raise ImportError("No module named 'ray'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_ray)
    with pytest.raises(ImportError, match="swarm-rl\\[ray\\]"):
        run_study(_specs(tmp_path / "l", (1,)), tmp_path, SweepConfig(ray_address="auto"), log=None)
