"""init_from: a run's networks start from another run's trained ones (weights only)."""
from __future__ import annotations

import dataclasses

import pytest
import torch

from coteach.runtime.checkpoint import CheckpointError
from coteach.runtime.local import LocalRuntime
from tests.runtime.toy_helpers import toy_run, toy_task


def _train(run, folder):
    rt = LocalRuntime(toy_task(run), run, folder, run_id="r", config_hash="h")
    rt.train()
    return rt


def test_peers_start_from_the_source_networks_with_a_fresh_optimiser(tmp_path):
    source = _train(toy_run(peers=2), tmp_path / "a")
    run = dataclasses.replace(toy_run(peers=3, topology="ring"), init_from=str(tmp_path / "a"))
    rt = LocalRuntime(toy_task(run), run, tmp_path / "b", run_id="r2", config_hash="h2")
    for rank, peer in enumerate(rt.peers):  # network rank mod 2 of the source
        assert torch.equal(peer.weight, source.peers[rank % 2].weight)
        assert not peer.optimizer.state  # nothing carried over from the source's Adam
    fresh = LocalRuntime(toy_task(toy_run(peers=3, topology="ring")), toy_run(peers=3, topology="ring"),
                         tmp_path / "c", run_id="r3", config_hash="h3")
    assert not torch.equal(fresh.peers[0].weight, rt.peers[0].weight)


def test_missing_source_is_one_clear_error(tmp_path):
    run = dataclasses.replace(toy_run(), init_from=str(tmp_path / "missing"))
    with pytest.raises(CheckpointError, match="init_from: .*missing is not a run folder"):
        LocalRuntime(toy_task(run), run, tmp_path / "b", run_id="r", config_hash="h")


def test_a_source_with_other_shapes_is_refused(tmp_path):
    from coteach.tasks.toy.task import ToyConfig, ToyData, ToyTask

    _train(toy_run(), tmp_path / "a")
    run = dataclasses.replace(toy_run(), init_from=str(tmp_path / "a"))
    other = ToyTask(ToyConfig(ToyData(dim=6, samples=64)), run)
    with pytest.raises(CheckpointError, match="do not fit"):
        LocalRuntime(other, run, tmp_path / "b", run_id="r", config_hash="h")
