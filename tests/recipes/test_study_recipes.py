"""Each study recipe's quick preset end to end with a tiny budget: CSV always, PNG with matplotlib."""

import csv
import importlib.util

import pytest

HAS_PLOTS = importlib.util.find_spec("matplotlib") is not None

# Even smaller than the quick presets: 2 updates of 2 envs x 5 actions per training.
TINY = ["--num-envs", "2", "--steps-per-batch", "5", "--total-steps", "20", "--workers", "0",
        "--no-progress"]


def _rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def _png(path):
    if HAS_PLOTS:
        assert path.is_file() and path.read_bytes()[:4] == b"\x89PNG"
    else:
        assert not path.exists()


def test_reward_comparison_quick(recipe, tmp_path):
    summary = recipe("reward_comparison").main([
        "quick", *TINY, "--n-agents", "5", "--episode-length", "5", "--final-eval-episodes", "1",
        "--final-eval-steps", "5", "--final-eval-envs", "1", "--profile-steps", "3",
        "--study-dir", str(tmp_path)])
    assert [r["reward"] for r in summary] == ["counterfactual", "team", "torque"]
    runs = _rows(tmp_path / "runs.csv")
    assert [(r["name"], r["status"]) for r in runs] == [
        ("counterfactual-seed0", "ok"), ("team-seed0", "ok"), ("torque-seed0", "ok")]
    assert all(float(r["frames"]) == 20 for r in runs)  # the same budget for every reward
    curves = _rows(tmp_path / "curves.csv")
    assert {r["reward"] for r in curves} == {"counterfactual", "team", "torque"}
    # 2 envs x 10 actions each = 2 episodes of 5 actions per env
    assert [r["episode"] for r in curves if r["reward"] == "team"] == ["0", "1"]
    pos = [float(runs[0][f"pos_bin{i}"]) for i in range(10)]
    assert sum(pos) == pytest.approx(1.0) or all(p != p for p in pos)  # fractions, or none touched
    assert list((tmp_path / "tb").glob("events.out.tfevents.*"))
    _png(tmp_path / "learning_curves.png")


def test_robustness_quick_on_a_trained_run(recipe, tiny_rotation_run, tmp_path):
    rows = recipe("robustness").main(["quick", "--run", str(tiny_rotation_run), "--max-steps", "6",
                                      "--study-dir", str(tmp_path)])
    assert [r["fraction"] for r in rows] == [0.0, 0.5, 1.0]
    assert rows[0]["normalised"] == pytest.approx(1.0) and rows[0]["action_changed"] == 0.0
    table = _rows(tmp_path / "robustness.csv")
    assert len(table) == 3 and {"normalised", "normalised_std", "net_normalised"} <= set(table[0])
    _png(tmp_path / "robustness.png")
    again = recipe("robustness").main(["quick", "--run", str(tiny_rotation_run), "--max-steps", "6",
                                       "--study-dir", str(tmp_path / "again")])
    assert [r["abs_omega_mean"] for r in again] == [r["abs_omega_mean"] for r in rows]  # seeded


def test_scalability_quick_with_retraining(recipe, tiny_rotation_run, tmp_path):
    rows = recipe("scalability").main(["quick", *TINY, "--run", str(tiny_rotation_run), "--max-steps",
                                       "5", "--sizes", "3", "6", "--train-n-agents", "6",
                                       "--train-episode-length", "5", "--retrain",
                                       "--study-dir", str(tmp_path)])
    plain = [r for r in rows if not r["retrained"]]
    assert [r["n_agents"] for r in plain] == [3, 6] and [r["robots"] for r in plain] == [3.0, 6.0]
    assert plain[1]["normalised"] == pytest.approx(1.0)  # trained at 6
    retrained = [r for r in rows if r["retrained"]]
    assert [(r["n_agents"], r["trained_at"]) for r in retrained] == [(3, 3), (6, 6)]
    assert len(_rows(tmp_path / "scalability.csv")) == 4
    _png(tmp_path / "scalability.png")


def test_transport_study_quick(recipe, tiny_transport_run, tmp_path):
    out = recipe("transport_study").main(["quick", "--run", str(tiny_transport_run), "--max-steps",
                                          "10", "--budgets", "5", "10", "--density-max-steps", "4",
                                          "--study-dir", str(tmp_path)])
    assert [r["n_agents"] for r in out["size"]] == [4, 8]
    assert [(r["n_agents"], r["budget"]) for r in out["budget"]] == [(4, 5), (4, 10), (8, 5), (8, 10)]
    starts = {r["start"]: r for r in out["strategy"]}
    assert starts["collinear start"]["start_angle_deg"] == pytest.approx(0.0, abs=1e-6)
    assert starts["collinear start"]["start_distance_um"] == pytest.approx(50.0)
    for name in ("success_vs_size", "success_vs_budget", "density", "strategy"):
        assert _rows(tmp_path / f"{name}.csv"), name
    _png(tmp_path / "density.png")


def test_obstacles_quick(recipe, tmp_path):
    from swarm_rl.video import read_video_info

    summary = recipe("obstacles").main(["quick", *TINY, "--n-agents", "5", "--rotation-episode-length",
                                        "5", "--transport-episode-length", "5",
                                        "--final-eval-episodes", "1", "--final-eval-steps", "5",
                                        "--final-eval-envs", "1", "--video-steps", "4",
                                        "--study-dir", str(tmp_path)])
    assert {r["task"] for r in summary} == {"rotation", "transport"}
    transport = next(r for r in summary if r["task"] == "transport")
    assert transport["eval_success_n"] == 1 and transport["layout"] == "random"
    info = read_video_info(tmp_path / "transport-random-seed0" / "video.mp4")
    assert info["frames"] == 4  # the start + actions 1-3 (the 4th-action bound ends the episode)
    import json

    config = json.loads((tmp_path / "rotation-wall_close-seed0" / "config.json").read_text())
    assert config["env_options"]["obstacles"] == "wall_close"
    assert config["env_options"]["obstacle_vision"] is True
    transport_config = json.loads((tmp_path / "transport-random-seed0" / "config.json").read_text())
    assert transport_config["env_options"]["success"] == "every"  # the transport preset's rule
    assert len(_rows(tmp_path / "obstacles.csv")) == 2
    _png(tmp_path / "learning_curves.png")
