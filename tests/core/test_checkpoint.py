"""Checkpoints: atomic writes, weights_only reads, clear errors for bad or foreign files."""

import os
import random

import numpy as np
import pytest
import torch

from swarm_rl import checkpoint as ckpt
from swarm_rl.checkpoint import CheckpointError, load_checkpoint, save_checkpoint


def _state(**meta):
    net = torch.nn.Linear(3, 2)
    opt = torch.optim.Adam(net.parameters())
    net(torch.ones(1, 3)).sum().backward()
    opt.step()
    return {"policy": net.state_dict(), "critic": net.state_dict(), "optim_actor": opt.state_dict(),
            "optim_critic": opt.state_dict(), "counters": {"frames": 120, "updates": 2},
            "rng": ckpt.rng_state(), "config": {"train": {"hidden": [32, 16]}, "seed": None},
            "meta": {"task": "rotation", "obs_dim": 10, **meta}}


def test_round_trip_of_a_run_directory(tmp_path):
    state = _state()
    path = save_checkpoint(tmp_path, state)
    assert path == tmp_path / ckpt.FILENAME
    loaded = load_checkpoint(tmp_path, expect={"task": "rotation", "obs_dim": 10})
    assert loaded["counters"] == state["counters"]
    torch.testing.assert_close(loaded["policy"]["weight"], state["policy"]["weight"])
    opt = torch.optim.Adam(torch.nn.Linear(3, 2).parameters())
    opt.load_state_dict(loaded["optim_actor"])  # optimiser state survives weights_only loading
    assert [p.name for p in tmp_path.iterdir()] == [ckpt.FILENAME]  # no temp file left over


def test_a_failed_write_keeps_the_previous_checkpoint(tmp_path, monkeypatch):
    save_checkpoint(tmp_path, _state())
    before = (tmp_path / ckpt.FILENAME).read_bytes()

    def dies_mid_write(obj, f):
        f.write(b"PK\x03\x04 half a checkpoint")
        raise KeyboardInterrupt  # a kill arriving while the file is being written

    monkeypatch.setattr(torch, "save", dies_mid_write)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(tmp_path, _state())
    assert (tmp_path / ckpt.FILENAME).read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == [ckpt.FILENAME]


def test_truncated_and_garbage_files_fail_cleanly(tmp_path):
    path = save_checkpoint(tmp_path / "a", _state())
    data = path.read_bytes()
    for name, content in (("truncated.pt", data[: len(data) // 2]), ("garbage.pt", b"\x00" * 64),
                          ("empty.pt", b"")):
        (tmp_path / name).write_bytes(content)
        with pytest.raises(CheckpointError, match="truncated or corrupt"):
            load_checkpoint(tmp_path / name)
    with pytest.raises(CheckpointError, match="no checkpoint"):
        load_checkpoint(tmp_path / "missing")


class _Payload:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):  # unpickling this would run code: create the marker file
        return (open, (self.marker, "w"))


def test_loading_never_runs_code_from_the_file(tmp_path):
    marker = tmp_path / "pwned"
    torch.save({"format": ckpt.FORMAT, "version": ckpt.VERSION, "x": _Payload(str(marker))},
               tmp_path / "evil.pt")
    with pytest.raises(CheckpointError, match="weights_only"):
        load_checkpoint(tmp_path / "evil.pt")
    assert not marker.exists()


def test_foreign_incomplete_and_newer_files_are_rejected(tmp_path):
    torch.save({"weights": torch.zeros(2)}, tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match="not a swarm_rl checkpoint"):
        load_checkpoint(tmp_path / "foreign.pt")
    torch.save({"format": ckpt.FORMAT, "version": ckpt.VERSION, "policy": {}}, tmp_path / "part.pt")
    with pytest.raises(CheckpointError, match="incomplete"):
        load_checkpoint(tmp_path / "part.pt")
    torch.save({"format": ckpt.FORMAT, "version": 99}, tmp_path / "new.pt")
    with pytest.raises(CheckpointError, match="version 99"):
        load_checkpoint(tmp_path / "new.pt")


def test_mismatched_task_or_observation_size_is_named(tmp_path):
    save_checkpoint(tmp_path, _state())
    with pytest.raises(CheckpointError, match="task='rotation'.*task='transport'"):
        load_checkpoint(tmp_path, expect={"task": "transport"})
    with pytest.raises(CheckpointError, match="obs_dim=10.*obs_dim=30"):
        load_checkpoint(tmp_path, expect={"obs_dim": 30})


def test_save_refuses_an_incomplete_state(tmp_path):
    state = _state()
    del state["rng"]
    with pytest.raises(ValueError, match="rng"):
        save_checkpoint(tmp_path, state)


def test_rng_states_round_trip(tmp_path):
    save_checkpoint(tmp_path, _state())
    expected = (torch.rand(3), np.random.rand(3), random.random())
    ckpt.set_rng_state(load_checkpoint(tmp_path)["rng"])
    got = (torch.rand(3), np.random.rand(3), random.random())
    torch.testing.assert_close(got[0], expected[0])
    np.testing.assert_array_equal(got[1], expected[1])
    assert got[2] == expected[2]


def test_checkpoint_is_world_readable(tmp_path):
    path = save_checkpoint(tmp_path, _state())
    assert os.stat(path).st_mode & 0o044 == 0o044
