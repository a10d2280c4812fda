"""recipes/over_seeds.py: a study's outputs combined over policies (mean and std per point)."""

import csv
import math

import pytest


def _write(path, rows):
    path.mkdir(parents=True, exist_ok=True)
    with open(path / _name(rows), "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def _name(rows):
    return "robustness.csv" if "fraction" in rows[0] else "scalability.csv"


def test_robustness_over_policies_mean_and_std(recipe, tmp_path, capsys):
    over = recipe("over_seeds")
    a, b = tmp_path / "rob-seed0", tmp_path / "rob-seed1"
    _write(a, [{"fraction": 0.0, "normalised": 1.0, "abs_omega_mean": 0.08, "policy": "runs/x"},
               {"fraction": 0.5, "normalised": 0.6, "abs_omega_mean": 0.05, "policy": "runs/x"}])
    _write(b, [{"fraction": 0.0, "normalised": 1.0, "abs_omega_mean": 0.06, "policy": "runs/y"},
               {"fraction": 0.5, "normalised": 0.4, "abs_omega_mean": 0.02, "policy": "runs/y"}])
    rows = over.main([str(a), str(b), "--out", str(tmp_path / "out")])
    half = next(r for r in rows if r["fraction"] == 0.5)
    assert half["normalised_mean"] == pytest.approx(0.5)
    assert half["normalised_std"] == pytest.approx(math.sqrt(0.02))  # sample std of 0.6, 0.4
    assert half["normalised_n"] == 2 and half["abs_omega_mean_mean"] == pytest.approx(0.035)
    assert (tmp_path / "out" / "robustness.csv").is_file()
    assert "fraction=0.5: normalised 0.500" in capsys.readouterr().out


def test_scalability_keeps_retrained_points_apart(recipe, tmp_path):
    over = recipe("over_seeds")
    dirs = []
    for s, v in enumerate((0.5, 0.7)):
        d = tmp_path / f"sc{s}"
        _write(d, [{"n_agents": 9, "retrained": "False", "normalised": v, "abs_omega_mean": 0.04},
                   {"n_agents": 9, "retrained": "True", "normalised": 2 * v, "abs_omega_mean": 0.08}])
        dirs.append(str(d))
    rows = over.main([*dirs, "--out", str(tmp_path / "out")])
    by = {r["series"]: r for r in rows}
    assert by["not retrained"]["normalised_mean"] == pytest.approx(0.6)
    assert by["retrained"]["normalised_mean"] == pytest.approx(1.2)


def test_bad_inputs_name_what_is_wrong(recipe, tmp_path, capsys):
    over = recipe("over_seeds")
    a, b = tmp_path / "a", tmp_path / "b"
    _write(a, [{"fraction": 0.0, "normalised": 1.0}])
    _write(b, [{"n_agents": 9, "normalised": 1.0}])
    with pytest.raises(ValueError, match="different studies"):
        over.main([str(a), str(b)])
    with pytest.raises(SystemExit):  # the command line refuses it, naming the problem
        over.main([str(a)])
    assert "at least 2 study directories" in capsys.readouterr().err
    with pytest.raises(FileNotFoundError, match="robustness.csv"):
        over.main([str(a), str(tmp_path / "empty")])
