"""Drawn information plates (the copy-paste augmentation of the sign verifier's training): the box a
paste returns is where the plate was drawn, the same seed draws the same plates, and the sizes and
aspects span the ranges asked for; pasted plates become rectangle signs of the verifier's crops."""

from __future__ import annotations

import numpy as np

from stages.signs import sign_plates, sign_verifier
from stages.signs.sign_detect import CLASSES


def _flat(h: int = 240, w: int = 320, value: int = 90) -> np.ndarray:
    return np.full((h, w, 3), value, np.uint8)


def test_a_pasted_plates_box_is_where_it_was_drawn():
    rng = np.random.default_rng(3)
    for _ in range(30):
        img = _flat(value=0)  # every face colour, even black ink, is brighter than this
        p = sign_plates.PlateParams(pole_p=0.0, noise=0.0, blur_sigma=(0.0, 0.0), gain=(1.0, 1.0))
        b = sign_plates.paste_plate(img, rng, p)
        if b is None:
            continue
        changed = img.max(2) > 0
        rows, cols = np.flatnonzero(changed.any(1)), np.flatnonzero(changed.any(0))
        drawn = (cols[0] - 0.5, rows[0] - 0.5, cols[-1] + 0.5, rows[-1] + 0.5)
        assert np.abs(np.subtract(b, drawn)).max() <= 1.0, (b, drawn)


def test_plates_are_seeded_and_span_their_sizes_and_aspects():
    def draw(seed: int) -> tuple[np.ndarray, list]:
        rng, img = np.random.default_rng(seed), _flat(400, 600)
        return img, [sign_plates.paste_plate(img, rng) for _ in range(5)]

    a, boxes_a = draw(5)
    b, boxes_b = draw(5)
    assert np.array_equal(a, b) and boxes_a == boxes_b
    assert not np.array_equal(a, draw(6)[0])
    p, rng = sign_plates.PlateParams(), np.random.default_rng(0)
    sizes = np.array([sign_plates.plate_size(rng, p) for _ in range(2000)], float)
    aspect = sizes[:, 0] / sizes[:, 1]
    assert sizes.min() >= p.min_side_px - 0.5 and sizes.max() <= p.long_side_px[1] + 0.5
    assert aspect.min() < 0.4 and aspect.max() > 4.5  # tall direction signs and wide street-name plates


def test_pasted_information_plates_are_rectangle_signs_of_unknown_class():
    p = sign_verifier.VerifierParams()
    s = sign_verifier.pasted_samples(_flat(400, 600), np.random.default_rng(1), p, n_plates=0, info_plates=4)
    rect = s.shape == CLASSES.index("rectangle")
    assert rect.sum() >= 6 and (s.cls[rect] == -1).all() and set(s.shape) <= {0, CLASSES.index("rectangle")}
    none = sign_verifier.pasted_samples(_flat(400, 600), np.random.default_rng(1), p, n_plates=0, info_plates=0)
    assert (none.shape == 0).all()  # without plates a flat photo has no sign
