"""FlowPeer's optimiser: the FMM/CMM parameters train at optim.modulation_lr_scale x the schedule's rate."""
from __future__ import annotations

import pytest

from coteach.runtime.sampler import StepSource
from coteach.runtime.schedule import plan_step
from tests.flow.flow_helpers import tiny_flow_config


@pytest.mark.parametrize("scale", [0.1, 1.0])
def test_modulation_parameters_get_their_own_learning_rate(scale):
    cfg = tiny_flow_config(optim__modulation_lr_scale=scale)
    task = cfg.entry.build(cfg.task_config, cfg.run)
    peer = task.make_peer(0, 5)
    groups = peer.optimizer.param_groups
    modulation = {id(p) for name, p in peer.model.named_parameters() if name.startswith(("fmm.", "cmm."))}
    assert modulation and {id(p) for p in groups[1]["params"]} == modulation
    assert len(groups[0]["params"]) + len(groups[1]["params"]) == len(list(peer.model.parameters()))
    src = StepSource(task, cfg.run.seed, cfg.run.batch_size, cfg.run.schedule.epoch_size)
    inputs = src.inputs(0)
    plan = plan_step(cfg.run.schedule, 0)
    maps = peer.teach(inputs.batch, inputs.theta, plan)
    peer.learn(maps, plan)
    assert groups[0]["lr"] == pytest.approx(plan.lr)
    assert groups[1]["lr"] == pytest.approx(plan.lr * scale)


def test_without_fmm_and_cmm_there_is_one_group():
    cfg = tiny_flow_config(model__fmm=False, model__cmm=False)
    peer = cfg.entry.build(cfg.task_config, cfg.run).make_peer(0, 5)
    assert len(peer.optimizer.param_groups) == 1


def test_an_optimiser_state_with_other_groups_is_a_clear_error():
    import torch

    from coteach.runtime.checkpoint import CheckpointError

    cfg = tiny_flow_config()
    peer = cfg.entry.build(cfg.task_config, cfg.run).make_peer(0, 5)
    old = torch.optim.Adam(peer.model.parameters())          # one group, as before modulation_lr_scale
    with pytest.raises(CheckpointError, match="init_from"):
        peer.load_state_dict({"model": peer.model.state_dict(), "optimizer": old.state_dict()})


def test_teach_sends_own_occlusion_with_values_above_R_set_to_one(monkeypatch):
    """Algorithm 1's filter O(O > R) = 1, applied inside the peer to both maps it sends."""
    import dataclasses

    import numpy as np
    import torch

    cfg = tiny_flow_config()
    task = cfg.entry.build(cfg.task_config, cfg.run)
    peer = task.make_peer(0, 5)
    src = StepSource(task, cfg.run.seed, cfg.run.batch_size, cfg.run.schedule.epoch_size)
    inputs = src.inputs(0)
    plan = dataclasses.replace(plan_step(cfg.run.schedule, 0), R=0.3)
    size = peer.objective.loss_size(*inputs.batch["img1"].shape[1:3])
    ramp = torch.linspace(0.0, 1.0, size[0] * size[1]).view(1, 1, *size).repeat(cfg.run.batch_size, 1, 1, 1)
    monkeypatch.setattr(peer.objective, "occlusion", lambda f12, f21: (ramp, ramp.flip(-1)))

    maps = peer.teach(inputs.batch, inputs.theta, plan)
    for name, raw in (("occ_fw", ramp), ("occ_bw", ramp.flip(-1))):
        sent = maps[name].astype(np.float32)
        raw = raw.numpy()
        above = raw > 0.3
        assert above.any() and (~above).any()
        assert np.all(sent[above] == 1.0), name
        np.testing.assert_allclose(sent[~above], raw[~above], atol=1e-3, err_msg=name)
    # the statistics report the share of the peer's own pixels the filter removed
    stats = peer.learn(maps, plan)
    assert stats["filtered"] == pytest.approx(float((ramp > 0.3).float().mean()), abs=1e-6)
