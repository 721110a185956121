"""The generator's traps of real footage, one rendered frame each: water mirroring the sky, worn low-contrast
asphalt, camera-shake blur (the bonnet is masked in test_ingest, the letterbox and skyline in test_sfm_dense)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from stages.synth.render import Renderer, RenderParams, camera_poses
from stages.synth.road import RoadParams, make_road

W, H = 192, 108


@pytest.fixture(scope="module")
def scene():
    return make_road(RoadParams(seed=0, n_water=4))  # a wet 57 mm pothole 5 m ahead of s = 42.5


def _frames(scene, n: int = 1, **kw) -> list[np.ndarray]:
    p = RenderParams(width=W, height=H, start_s=42.5, duration_s=0.5, noise_sigma=0.0, **kw)
    r = Renderer(scene, p)
    return [r.render(pose).astype(np.float32) for pose in camera_poses(scene, p)[:n]]


def _frame(scene, **kw) -> np.ndarray:
    return _frames(scene, **kw)[0]


def test_water_mirrors_the_sky(scene):
    plain, mirror = _frame(scene), _frame(scene, water_mirror=True)
    water = np.abs(mirror - plain).max(2) > 20
    assert 20 < water.sum() < 0.05 * W * H  # the pothole's water only
    near = cv2.dilate(water.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0  # the shoreline's mixed pixels
    assert np.array_equal(mirror[~near], plain[~near])
    sky = mirror[water]
    assert sky[:, 2].mean() > plain[water][:, 2].mean() + 60 and (sky[:, 2] > sky[:, 0] + 20).mean() > 0.9
    assert sky.std(0).max() < 15  # the sky's smooth gradient: nothing for a matcher to hold on to


def test_under_an_overcast_sky_water_mirrors_grey(scene):
    """The real walk clip's pools: the mirrored sky is bright but not blue, so no colour tells it from the road."""
    plain, grey = _frame(scene, overcast=True), _frame(scene, water_mirror=True, overcast=True)
    water = np.abs(grey - plain).max(2) > 20
    assert 20 < water.sum() < 0.05 * W * H
    mirror, road = grey[water], plain[water]
    assert mirror.mean() > road.mean() + 40  # brighter than the asphalt under it
    assert np.abs(mirror[:, 2] - mirror[:, 0]).mean() < 12  # but grey: blue minus red as little as on the road
    sky = plain[: H // 6].reshape(-1, 3)
    assert np.abs(sky[:, 2] - sky[:, 0]).mean() < 12 and sky.mean() > 150


def test_low_contrast_asphalt_keeps_its_mean_and_loses_its_grain(scene):
    full, worn = _frame(scene), _frame(scene, asphalt_contrast=0.3)
    road = (slice(H - 30, H), slice(W // 2 + 5, W // 2 + 55))  # the lane ahead of the camera, right of the centre line
    grain = [cv2.Laplacian(cv2.cvtColor(f, cv2.COLOR_RGB2GRAY), cv2.CV_32F)[road].std() for f in (full, worn)]
    assert grain[1] < 0.45 * grain[0]
    assert abs(worn[road].mean() - full[road].mean()) < 12


def test_camera_shake_blurs_one_frame_in_four(scene):
    sharp = [cv2.Laplacian(cv2.cvtColor(f, cv2.COLOR_RGB2GRAY), cv2.CV_32F).var()
             for f in _frames(scene, 8, shake_blur_px=9.0)]
    drawn = [np.random.default_rng([0, k, 31]).uniform() < 0.25 for k in range(8)]
    assert any(drawn) and not all(drawn)
    assert max(s for s, d in zip(sharp, drawn) if d) < 0.5 * min(s for s, d in zip(sharp, drawn) if not d)


def test_a_drive_that_would_see_the_end_of_the_road_is_refused_or_given_a_longer_road(scene):
    """The world's edge (road and texture stop) densifies as a row of holes across the road: the water trap's
    drive from s = 18 m saw it and reported three 22-29 mm 'potholes' at s = 69.9 m, the scene's end."""
    from stages.synth.drive import road_for

    late = RenderParams(width=W, height=H, start_s=18.0, duration_s=10.0)
    with pytest.raises(ValueError, match="road's end"):
        camera_poses(scene, late)
    road = road_for(late, seed=0, n_water=4)
    assert road.length_m == 66.0 and road.n_water == 4
    assert camera_poses(make_road(road), late)[-1]["s_m"] == pytest.approx(67.83, abs=0.01)
    assert road_for(RenderParams(), seed=0) == RoadParams(seed=0)  # a drive that fits keeps its road
