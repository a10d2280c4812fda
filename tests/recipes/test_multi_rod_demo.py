"""recipes/multi_rod_demo.py end to end on the simulator and on the rig emulator: outputs
(rods.csv, demo.mp4, TensorBoard), commanded senses obeyed with a policy trained for the test."""

import csv
import json

import numpy as np
import pytest

def _train(recipe, run_dir, n_agents, total_steps, steps_per_batch):
    recipe("rotation").main(["quick", "--n-agents", str(n_agents), "--reward", "team", "--num-envs", "2",
                             "--steps-per-batch", str(steps_per_batch), "--total-steps", str(total_steps),
                             "--episode-length", "60", "--final-eval-episodes", "1",
                             "--final-eval-steps", "2", "--final-eval-envs", "1", "--checkpoint-every", "0",
                             "--render-every", "0", "--histogram-every", "0", "--no-progress",
                             "--run-dir", str(run_dir)])
    return run_dir


@pytest.fixture(scope="module")
def tiny_run(recipe, tmp_path_factory):
    """A rotation run of 40 actions (6 robots): a real checkpoint, a policy that barely learned."""
    return _train(recipe, tmp_path_factory.mktemp("multi_rod") / "tiny", 6, 40, 5)


@pytest.fixture(scope="module")
def trained_run(recipe, tmp_path_factory):
    """A rotation policy trained for the sense test: 20 robots, team reward, 1200 actions in all
    (~35 s of CPU). By then it turns a rod of 25 robots by ~0.4 rad in 40 actions, always in
    the same sense, and its mirror image the other way."""
    return _train(recipe, tmp_path_factory.mktemp("multi_rod") / "trained", 20, 1200, 15)


def test_demo_runs_end_to_end_and_writes_its_outputs(recipe, tiny_run, tmp_path, capsys):
    import cv2
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out = tmp_path / "demo"
    result = recipe("multi_rod_demo").main([str(tiny_run), "--backend", "sim", "--directions", "+1",
                                            "-1", "+1", "--actions", "4", "--robots-per-rod", "5",
                                            "--video-size-px", "160", "--out", str(out)])
    assert result.actions == 4 and len(result.rods) == 3
    rows = list(csv.DictReader(open(out / "rods.csv")))
    assert list(rows[0]) == ["action", "time_s", "rod", "angle_rad", "commanded"]
    assert len(rows) == 5 * 3  # the start and 4 actions, 3 rods each
    assert [int(r["commanded"]) for r in rows[:3]] == [1, -1, 1]
    assert [float(r["time_s"]) for r in rows[::3]] == [0.0, 10.0, 20.0, 30.0, 40.0]  # 10 s lab actions
    last = {int(r["rod"]): float(r["angle_rad"]) for r in rows[-3:]}
    assert [last[r] for r in range(3)] == pytest.approx([rod.turned_rad for rod in result.rods])
    video = cv2.VideoCapture(str(out / "demo.mp4"))
    assert video.isOpened() and int(video.get(cv2.CAP_PROP_FRAME_COUNT)) == 5
    ok, frame = video.read()
    assert ok and frame.shape == (160, 160, 3)
    events = EventAccumulator(str(out / "tb"))
    events.Reload()
    angles = events.Scalars("demo/rod1/angle_rad")
    assert [e.step for e in angles] == [0, 1, 2, 3, 4]
    assert angles[-1].value == pytest.approx(result.rods[1].turned_rad, abs=1e-6)  # float32 events
    summary = json.loads((out / "summary.json").read_text())
    assert [r["commanded"] for r in summary["rods"]] == [1, -1, 1]
    text = capsys.readouterr().out
    assert text.count("rod ") >= 3 and "commanded -1" in text and "mean |omega|" in text
    with pytest.raises(FileExistsError, match="--overwrite"):
        recipe("multi_rod_demo").main([str(tiny_run), "--backend", "sim", "--actions", "1",
                                       "--out", str(out)])


@pytest.mark.slow
@pytest.mark.parametrize("directions", [("+1", "-1"), ("-1", "+1")])
def test_two_rods_commanded_opposite_senses_turn_in_opposite_senses(recipe, trained_run, tmp_path, directions):
    # window and dead band scaled to this slow policy (~0.01 rad per action)
    result = recipe("multi_rod_demo").main(
        [str(trained_run), "--backend", "sim", "--directions", *directions, "--actions", "40", "--robots-per-rod", "25",
         "--sense.window", "4", "--sense.threshold-rad", "0.03", "--seed", "2", "--no-video",
         "--out", str(tmp_path / "demo")])
    turned = np.array([rod.turned_rad for rod in result.rods])
    commanded = np.array([int(d) for d in directions])
    assert (np.sign(turned) == commanded).all(), f"turned {turned} for commanded {commanded}"
    # the policy prefers one sense, so exactly one of the two teams had to switch to its mirror
    assert sorted(rod.switches > 0 for rod in result.rods) == [False, True]


def test_demo_runs_end_to_end_on_the_emulator(recipe, tiny_run, tmp_path):
    # 2 rods of 3 robots, 640 px frames (384 um: both teams in view), 2 actions of 33 frames
    out = tmp_path / "emulator"
    result = recipe("multi_rod_demo").main([str(tiny_run), "--backend", "emulator", "--directions", "+1",
                                            "-1", "--actions", "2", "--robots-per-rod", "3",
                                            "--emulator-frame-px", "640", "--video-size-px", "160",
                                            "--out", str(out)])
    assert result.actions == 2 and [r.commanded for r in result.rods] == [1, -1]
    assert sum(r.team_size for r in result.rods) == 6  # every robot tracked and in a team
    rows = list(csv.DictReader(open(out / "rods.csv")))
    assert len(rows) == 3 * 2 and [float(r["time_s"]) for r in rows[::2]] == [0.0, 10.0, 20.0]
    assert json.loads((out / "summary.json").read_text())["physics"] == "experiment"
    import cv2

    assert int(cv2.VideoCapture(str(out / "demo.mp4")).get(cv2.CAP_PROP_FRAME_COUNT)) == 3


def test_rig_backend_needs_a_readable_rig_config(recipe, tiny_run, tmp_path):
    demo = recipe("multi_rod_demo")
    with pytest.raises(ValueError, match="--rig-config"):
        demo.main([str(tiny_run), "--backend", "rig", "--out", str(tmp_path / "a")])
    bad = tmp_path / "rig.toml"
    bad.write_text("source = [unclosed")
    with pytest.raises(ValueError, match="not a valid TOML file"):
        demo.main([str(tiny_run), "--backend", "rig", "--rig-config", str(bad), "--out", str(tmp_path / "b")])
    with pytest.raises(ValueError, match="--physics reference is for --backend sim"):
        demo.main([str(tiny_run), "--backend", "emulator", "--physics", "reference", "--out", str(tmp_path / "c")])
    assert not (tmp_path / "b" / "rods.csv").exists()  # nothing recorded before the backend exists


@pytest.mark.parametrize("args, message", [(["--directions", "+1", "2"], "directions must be +1 or -1"),
                                           (["--directions", "+1", "-1", "--team-sizes", "5"], "team_sizes must be 2"),
                                           (["--teams.assign", "explicit"], "needs explicit")])
def test_bad_settings_are_refused(recipe, tiny_run, args, message, capsys):
    with pytest.raises(SystemExit):  # tyro reports the config's ValueError and exits
        recipe("multi_rod_demo").main([str(tiny_run), *args])
    assert message in " ".join(capsys.readouterr().err.split())


def test_help_lists_every_setting(recipe, capsys):
    import dataclasses

    module = recipe("multi_rod_demo")
    with pytest.raises(SystemExit):
        module.main(["--help"])
    text = capsys.readouterr().out.replace("\n", " ").lower()
    for cls, prefix in ((module.MultiRodDemoConfig, ""), (module.TeamConfig, "teams."),
                        (module.SenseConfig, "sense.")):
        for f in dataclasses.fields(cls):
            if f.name not in ("run", "teams", "sense"):
                assert f"--{prefix}{f.name.replace('_', '-')}" in text, f.name
