"""The default stereo weights shipped in the package (coteach/tasks/stereo/default_weights): small, with
their recipe, the full AMStereo, and a disparity on a real pair (an altered file: tests/tasks/test_default_weights.py)."""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from coteach.tasks.stereo.peer import predict_disparity
from coteach.tasks.stereo.synthetic import StereoSyntheticConfig, make_stereo_sample
from coteach.tasks.stereo.trained import DEFAULT_DIR, load_trained_stereo

ROOT = Path(__file__).resolve().parents[2]
DATA = Path(os.environ.get("COTEACH_DATA", ROOT.parent / "shared" / "data"))


def test_the_package_ships_small_default_stereo_weights_with_their_recipe():
    files = {p.name: p.stat().st_size for p in DEFAULT_DIR.iterdir()}
    assert {"weights.pt", "config.yaml", "recipe.json"} <= set(files)
    assert sum(files.values()) < 15 * 2**20
    recipe = json.loads((DEFAULT_DIR / "recipe.json").read_text())
    assert "stereo_kitti.yaml" in recipe["command"] and "synthetic validation" in recipe["selected_by"]


def test_the_default_stereo_weights_are_the_full_amstereo():
    trained = load_trained_stereo(None)               # no --checkpoint: the default weights
    cfg = trained.model_cfg
    assert cfg.channels == (16, 32, 64, 96, 128, 192) and cfg.context and cfg.fmm and cfg.cmm
    assert cfg.center_channels and 2.0e6 < trained.model.num_parameters() < 2.6e6
    assert "default stereo weights" in trained.describe()


def test_the_default_stereo_weights_give_a_disparity_on_a_real_pair():
    """KITTI 2012's first sample (GT known): finite disparity of the input's shape, well below zero
    disparity's error (measured: docs/stereo.md); without the data, a synthetic pair."""
    trained = load_trained_stereo(None)
    root = DATA / "kitti2012"
    if (root / "training" / "image_1").is_dir():
        from coteach.tasks.stereo.readers import KITTI2012Stereo

        s = KITTI2012Stereo(root)[0]
        left, right, gt, valid = s.left, s.right, s.disparity, s.valid
    else:
        s = make_stereo_sample(StereoSyntheticConfig(height=100, width=150, max_disparity=12.0), 0)
        left, right, gt, valid = s.left, s.right, s.disparity, np.ones(s.disparity.shape, bool)
    d = predict_disparity(trained.model, left, right)
    assert d.shape == left.shape[:2] and np.isfinite(d).all()
    assert np.abs(d - gt)[valid].mean() < 0.5 * np.abs(gt)[valid].mean()
