"""GrabCut masks are one function of their crop: the same sign gives the same mask on every call."""

from __future__ import annotations

import numpy as np

from stages.sign_mask import SignMaskParams, grabcut_mask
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
