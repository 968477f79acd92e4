"""coteach average: a run's networks averaged over a stretch of its checkpoints, as a run folder."""
from __future__ import annotations

import dataclasses

import pytest
import torch

from coteach.runtime.averaging import AVERAGED_FILE, average_run, committed_steps
from coteach.runtime.checkpoint import CheckpointError, read_latest, step_dir
from coteach.runtime.local import LocalRuntime
from coteach.runtime.run_dir import create_run_dir
from tests.runtime.toy_helpers import toy_run, toy_task


def _trained(folder, **runtime):
    run = toy_run(peers=2, checkpoint_every=5, **runtime)
    create_run_dir(folder, "task: toy\n", "toy", "h")
    LocalRuntime(toy_task(run), run, folder, run_id="r", config_hash="h").train()
    return run


def test_each_peer_is_the_mean_of_its_checkpoints_in_the_range(tmp_path):
    _trained(tmp_path / "a")
    steps = committed_steps(tmp_path / "a")
    assert steps == [5, 10, 15, 20, 25, 30]
    record = average_run(tmp_path / "a", tmp_path / "avg", from_step=15, to_step=25)
    assert record["steps"] == [15, 20, 25] and record["peers"] == [0, 1]
    manifest = read_latest(tmp_path / "avg")
    assert manifest.step == 25 and (tmp_path / "avg" / AVERAGED_FILE).is_file()
    for rank in (0, 1):
        states = [torch.load(step_dir(tmp_path / "a", s) / f"peer{rank}.pt") for s in (15, 20, 25)]
        averaged = manifest.load_peer(tmp_path / "avg", rank)
        assert set(averaged) == {"weight"}  # the weights; the optimiser's state is left out
        expected = sum(s["weight"].double() for s in states) / 3
        assert torch.equal(averaged["weight"], expected.to(averaged["weight"].dtype))
        assert not torch.equal(states[0]["weight"], states[2]["weight"])  # so the mean is none of them


def test_an_averaged_run_is_a_start_for_init_from(tmp_path):
    _trained(tmp_path / "a")
    average_run(tmp_path / "a", tmp_path / "avg", from_step=20)
    run = dataclasses.replace(toy_run(peers=2), init_from=str(tmp_path / "avg"))
    rt = LocalRuntime(toy_task(run), run, tmp_path / "b", run_id="r2", config_hash="h2")
    averaged = read_latest(tmp_path / "avg")
    for rank, peer in enumerate(rt.peers):
        assert torch.equal(peer.weight, averaged.load_peer(tmp_path / "avg", rank)["weight"])


def test_an_empty_range_or_a_used_folder_is_one_clear_error(tmp_path):
    _trained(tmp_path / "a")
    with pytest.raises(CheckpointError, match="no checkpoint from step 40 to 30"):
        average_run(tmp_path / "a", tmp_path / "avg", from_step=40)
    (tmp_path / "used").mkdir()
    (tmp_path / "used" / "x").write_text("keep")
    with pytest.raises(CheckpointError, match="not empty"):
        average_run(tmp_path / "a", tmp_path / "used")
    assert (tmp_path / "used" / "x").read_text() == "keep"


def test_a_state_dict_is_averaged_key_by_key_and_the_optimiser_left_out():
    from coteach.runtime.averaging import average_states

    a = {"model": {"w": torch.tensor([1.0, 2.0]), "n": torch.tensor(3)}, "optimizer": {"state": {}}}
    b = {"model": {"w": torch.tensor([3.0, 6.0]), "n": torch.tensor(4)}, "optimizer": {"state": {}}}
    mean = average_states([a, b])
    assert set(mean) == {"model"}
    assert torch.equal(mean["model"]["w"], torch.tensor([2.0, 4.0])) and int(mean["model"]["n"]) == 4
    with pytest.raises(CheckpointError, match="model.w differs"):
        average_states([a, {"model": {"w": torch.zeros(3), "n": torch.tensor(1)}}])
