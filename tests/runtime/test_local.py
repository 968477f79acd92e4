import json

import numpy as np
import pytest
import torch

from coteach.runtime.checkpoint import CheckpointError, read_latest
from coteach.runtime.local import LocalRuntime
from coteach.runtime.metrics import read_metrics
from tests.runtime.toy_helpers import toy_run, toy_task


def _runtime(tmp_path, run, name="run"):
    return LocalRuntime(toy_task(run), run, tmp_path / name, run_id="r1", config_hash="h")


def test_metrics_have_one_record_per_peer_per_step(tmp_path):
    run = toy_run(peers=3, topology="ring")
    rt = _runtime(tmp_path, run)
    result = rt.train(steps=7)
    recs = read_metrics(tmp_path / "run" / "metrics.jsonl")
    assert len(recs) == 21 and result.steps_done == 7
    assert {r["peer"] for r in recs} == {0, 1, 2}
    for key in ("step", "epoch", "peer", "loss", "R", "lambda2", "lr", "step_time_s"):
        assert key in recs[0]
    assert read_latest(tmp_path / "run").step == 7


def test_peers_start_from_different_weights(tmp_path):
    rt = _runtime(tmp_path, toy_run())
    w0, w1 = (p.state_dict()["weight"] for p in rt.peers)
    assert not torch.equal(w0, w1)


def test_resume_continues_exactly(tmp_path):
    run = toy_run()
    straight = _runtime(tmp_path, run, "straight")
    straight.train(steps=30)
    split = _runtime(tmp_path, run, "split")
    split.train(steps=15)
    resumed = _runtime(tmp_path, run, "split")
    resumed.train(steps=15, resume=True)
    a = read_metrics(tmp_path / "straight" / "metrics.jsonl")
    b = read_metrics(tmp_path / "split" / "metrics.jsonl")
    assert [r["loss"] for r in a] == [r["loss"] for r in b]
    for pa, pb in zip(straight.peers, resumed.peers):
        assert torch.equal(pa.state_dict()["weight"], pb.state_dict()["weight"])


def test_corrupt_checkpoint_is_refused(tmp_path):
    rt = _runtime(tmp_path, toy_run())
    rt.train(steps=2)
    manifest = read_latest(tmp_path / "run")
    path = manifest.peer_path(tmp_path / "run", 0)
    path.write_bytes(path.read_bytes()[:-10] + b"0123456789")
    with pytest.raises(CheckpointError, match="sha256 does not match"):
        _runtime(tmp_path, toy_run()).restore()


def test_self_topology_each_peer_learns_from_itself(tmp_path):
    rt = _runtime(tmp_path, toy_run(topology="self"))
    offered, received = {}, {}
    for rank, peer in enumerate(rt.peers):
        def spy_teach(*a, _r=rank, _t=peer.teach):
            offered[_r] = _t(*a)
            return offered[_r]

        def spy_learn(maps, plan, _r=rank, _l=peer.learn):
            received[_r] = maps
            return _l(maps, plan)

        peer.teach, peer.learn = spy_teach, spy_learn
    rt.train(steps=3)
    assert received[0] is offered[0] and received[1] is offered[1]
    recs = read_metrics(tmp_path / "run" / "metrics.jsonl")
    assert all(np.isfinite(r["loss"]) for r in recs)
