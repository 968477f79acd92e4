"""Left-right occlusion against the generator's GT occlusion, and the stereo loss terms."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from coteach.tasks.flow.objective import LossConfig, Objective
from coteach.tasks.stereo.losses import StereoLossConfig, StereoObjective, resize_disparity
from coteach.tasks.stereo.occlusion import disparity_to_flow, lr_occlusion, range_occlusion
from coteach.tasks.stereo.synthetic import StereoSyntheticConfig, make_stereo_sample

CFG = StereoSyntheticConfig(height=64, width=128)


def _tensors(s):
    img = lambda a: torch.from_numpy(np.ascontiguousarray(a)).permute(2, 0, 1)[None].float() / 255  # noqa: E731
    disp = lambda a: torch.from_numpy(a)[None, None]  # noqa: E731
    return img(s.left), img(s.right), disp(s.disparity), disp(s.disparity_right)


def test_lr_occlusion_from_gt_disparities_finds_gt_occlusion():
    """>= 90 % recall and <= 5 % false positives, both views, over a few pairs (threshold 0.5)."""
    hits = occluded = false = visible = 0
    for index in range(4):
        s = make_stereo_sample(CFG, index)
        _, _, dl, dr = _tensors(s)
        occ_l, occ_r = lr_occlusion(dl, dr)
        assert occ_l.shape == dl.shape and 0 <= occ_l.min() and occ_l.max() <= 1 and not occ_l.requires_grad
        for est, gt in ((occ_l, s.occlusion), (occ_r, s.occlusion_right)):
            o = est[0, 0].numpy() > 0.5
            hits += (o & gt).sum()
            occluded += gt.sum()
            false += (o & ~gt).sum()
            visible += (~gt).sum()
    recall, fp = hits / occluded, false / visible
    print(f"left-right occlusion from GT disparities: recall {recall:.3f}, false positives {fp:.4f}")
    assert recall >= 0.90 and fp <= 0.05


def test_lr_occlusion_is_soft_and_marks_out_of_view():
    d = torch.full((1, 1, 4, 16), 3.0)
    occ_l, occ_r = lr_occlusion(d, d)
    assert (occ_l[..., :3] == 1).all() and (occ_l[..., 4:] == 0).all() and occ_l[0, 0, 0, 3] == 0.5
    assert (occ_r[..., -3:] == 1).all() and (occ_r[..., :-4] == 0).all()
    # inside the view: clip(m / tau - 0.5, 0, 1), tau = alpha2 + alpha1 (d_L + d_R(x - d_L)); 0.5 at m = tau
    for m, expect in ((4 / 3, 0.5), (0.2, 0.0), (3.0, 1.0), (1.0, 1.0 / (1 + 0.05 * 7) - 0.5)):
        occ, _ = lr_occlusion(torch.full((1, 1, 2, 32), 4.0), torch.full((1, 1, 2, 32), 4.0 - m))
        assert occ[0, 0, 0, 20].item() == pytest.approx(expect, abs=1e-5), m


def test_range_occlusion_is_the_flow_tasks_on_the_flow_view():
    s = make_stereo_sample(CFG, 0)
    _, _, dl, dr = _tensors(s)
    occ_l, _ = range_occlusion(dl, dr)
    o = occ_l[0, 0].numpy() > 0.5
    assert (o & s.occlusion).sum() / s.occlusion.sum() > 0.8 and (o & ~s.occlusion).mean() < 0.02
    assert torch.equal(disparity_to_flow(dl, "left")[:, 0], -dl[:, 0]) and (disparity_to_flow(dl)[:, 1] == 0).all()


def test_photometric_loss_is_lowest_at_the_gt_and_masks_occlusion():
    s = make_stereo_sample(CFG, 1)
    left, right, dl, dr = _tensors(s)
    obj = StereoObjective()
    occ_l, occ_r = obj.occlusion(dl, dr)
    assert occ_l.shape == (1, 1, 32, 64)
    gt = obj.loss(left, right, [dl], [dr], occ_l, occ_r)
    for wrong_l, wrong_r in ((dl * 0, dr * 0), (dl + 1, dr + 1), (dl * 0.8, dr * 0.8)):
        assert obj.loss(left, right, [wrong_l], [wrong_r], occ_l, occ_r)["loss_ph"] > 1.5 * gt["loss_ph"]
    unmasked = obj.loss(left, right, [dl], [dr], occ_l * 0, occ_r * 0)
    assert unmasked["loss_ph"] > gt["loss_ph"]
    assert gt["loss"] == pytest.approx((gt["loss_ph"] + 2.0 * gt["loss_sm"]).item())


def test_smoothness_is_twice_the_flow_objectives_on_the_flow_view_and_zero_on_planes():
    rng = torch.Generator().manual_seed(0)
    left, right = torch.rand(1, 3, 32, 48, generator=rng), torch.rand(1, 3, 32, 48, generator=rng)
    dl, dr = torch.rand(1, 1, 32, 48, generator=rng) * 5, torch.rand(1, 1, 32, 48, generator=rng) * 5
    cfg = StereoLossConfig(scale=1.0, level_weights=(1.0,))
    visible = torch.ones(1, 1, 32, 48)
    ph, sm = StereoObjective(cfg).photometric_and_smoothness(left, right, [dl], [dr], visible, visible)
    flow = Objective(LossConfig(scale=1.0, level_weights=(1.0,)))
    fph, fsm = flow.photometric_and_smoothness(left, right, [disparity_to_flow(dl, "left")],
                                               [disparity_to_flow(dr, "right")], visible, visible)
    assert ph.item() == pytest.approx(fph.item(), rel=1e-6) and sm.item() == pytest.approx(2 * fsm.item(), rel=1e-5)
    ys, xs = torch.meshgrid(torch.arange(32.0), torch.arange(48.0), indexing="ij")
    plane = (2 + 0.1 * xs + 0.05 * ys)[None, None]
    _, sm_plane = StereoObjective(cfg).photometric_and_smoothness(left, right, [plane], [plane], visible, visible)
    assert sm_plane.item() == pytest.approx(0.0, abs=1e-6)


def test_resize_disparity_scales_values_by_width():
    d = torch.full((1, 1, 8, 16), 6.0)
    assert torch.allclose(resize_disparity(d, (4, 8)), torch.full((1, 1, 4, 8), 3.0))
