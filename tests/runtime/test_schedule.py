import math

import pytest

from coteach.runtime.schedule import ScheduleConfig, filter_threshold, learning_rate, plan_step, self_supervision_weight


CFG = ScheduleConfig(epochs=100, epoch_size=10, tau=0.8, tk_fraction=0.1, lr=1e-4, lr_decay=0.95)


def test_filter_threshold_is_one_in_first_epoch_then_falls_to_one_minus_tau():
    assert filter_threshold(CFG, 0) == 1.0
    assert all(plan_step(CFG, s).R == 1.0 for s in range(CFG.epoch_size))
    assert filter_threshold(CFG, 5) == pytest.approx(1 - 0.8 * 0.5)
    assert filter_threshold(CFG, 10) == pytest.approx(0.2)  # T_k = 0.1 * 100 epochs
    assert filter_threshold(CFG, 99) == pytest.approx(0.2)
    values = [filter_threshold(CFG, e) for e in range(100)]
    assert all(a >= b for a, b in zip(values, values[1:]))


def test_lambda2_zero_until_40_percent_then_ramps_to_max_at_60():
    assert self_supervision_weight(CFG, 0) == 0.0
    assert self_supervision_weight(CFG, 40) == 0.0
    assert self_supervision_weight(CFG, 50) == pytest.approx(0.075)
    assert self_supervision_weight(CFG, 60) == pytest.approx(0.15)
    assert self_supervision_weight(CFG, 99) == pytest.approx(0.15)


def test_learning_rate_decays_exponentially_per_epoch():
    assert learning_rate(CFG, 0) == pytest.approx(1e-4)
    assert learning_rate(CFG, 3) == pytest.approx(1e-4 * 0.95**3)
    assert plan_step(CFG, 35).lr == pytest.approx(1e-4 * 0.95**3)
    assert plan_step(CFG, 35).epoch == 3


def test_total_steps():
    assert CFG.total_steps == 1000
    assert math.isclose(plan_step(CFG, 999).R, 0.2)


def test_default_learning_rate_decays_exponentially():
    """The paper decays the rate exponentially; a default of 1.0 would silently train at a constant rate."""
    cfg = ScheduleConfig()
    assert cfg.lr_decay < 1.0
    assert learning_rate(cfg, cfg.epochs - 1) < 0.2 * learning_rate(cfg, 0)
    assert learning_rate(cfg, 10) == pytest.approx(cfg.lr * cfg.lr_decay ** 10)
