"""Masks and the depth read inside them: GrabCut is one function of its crop; the interquartile depth."""

from __future__ import annotations

import numpy as np

from stages.signs.sign_mask import SignMaskParams, grabcut_mask
from stages.synth.signs import SignSceneParams, make_sign_scenes
from storage.kitti import KittiStereo
from storage.tables import read_rows


def test_grabcut_mask_is_the_same_on_every_call(tmp_path):
    make_sign_scenes(SignSceneParams(n_frames=1, seed=5), tmp_path)
    ds = KittiStereo.open(tmp_path)
    truth = read_rows(tmp_path / "signs_truth.parquet")
    img = ds.image(truth[0]["frame"], 2)
    boxes = [[r["u1"], r["v1"], r["u2"], r["v2"]] for r in truth if r["frame"] == truth[0]["frame"]]
    first = [grabcut_mask(img, b, SignMaskParams())[0] for b in boxes]
    assert any(m.sum() < m.size for m in first)  # real segmentations, not whole-crop boxes
    for _ in range(3):  # unseeded, OpenCV's generator moved on and the masks changed by up to 400 pixels
        assert all(np.array_equal(a, grabcut_mask(img, b, SignMaskParams())[0]) for a, b in zip(first, boxes))


def test_interquartile_depth_drops_the_outer_quartiles_and_survives_two_pixels():
    from stages.signs.sign_project import interquartile_mean

    z, spread = interquartile_mean([10.0, 10.2, 9.8, 10.1, 9.9, 50.0, 0.5, 10.0])  # pole and background pixels
    assert abs(z - 10.0) < 0.1 and spread < 0.5
    assert interquartile_mean([12.0, 13.0])[0] == 12.5  # both outside the quartiles: not NaN
