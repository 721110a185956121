"""What a clip shows that is not the road: black bars around the picture and static overlays.

Footage that nobody here rendered comes letterboxed or pillarboxed (a 16:9 picture inside a 4:3
frame), with a watermark or timestamp burnt in, or with the car's bonnet or dashboard in view.
None of it moves with the scene, and all of it breaks the geometry that follows: corners on a
watermark pull the keyframe motion to zero, SIFT matches on it are static outliers, and the dense
sweep finds a 'surface' at the image plane. One pass over the clip finds both:

- bars: border rows (columns) that stay dark in every frame, for at least `bar_dark` of their
  pixels (a watermark in the bar is allowed); the picture is the rectangle inside them;
- static overlays: where the grey level hardly changes between frames spread over the clip, the
  frames' mean image has texture (a textureless static area, such as a sky, holds no features to
  exclude) and the scene all around moves (the far end of the road is static as well, but so is the
  sky beside it). Dilated a little, they are the mask (0 = not the scene) that ingest writes beside
  the keyframes.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import cv2
import numpy as np

DARK_LEVEL = 24  # grey level at or below which a bar pixel counts as black
ANALYSIS_WIDTH = 320
MAX_SAMPLES = 48


@dataclass
class Footage:
    """What the first pass found: the picture's box in the frame and the static-overlay mask in it."""

    frame_shape: tuple[int, int]  # (height, width) of the decoded (rotated) frames
    crop: tuple[int, int, int, int]  # x0, y0, width, height of the picture inside the bars
    mask: np.ndarray | None  # uint8 (crop height, crop width): 255 scene, 0 static overlay; None = nothing static
    n_frames: int

    def apply(self, rgb: np.ndarray) -> np.ndarray:
        x0, y0, w, h = self.crop
        return rgb[y0:y0 + h, x0:x0 + w]

    @property
    def masked_fraction(self) -> float:
        return 0.0 if self.mask is None else float((self.mask == 0).mean())


def _bar_extent(dark_fraction: np.ndarray, need: float, limit: int) -> int:
    """How many leading entries of `dark_fraction` (rows or columns from one edge) are bar."""
    n = 0
    while n < min(limit, len(dark_fraction)) and dark_fraction[n] >= need:
        n += 1
    return n


def find_bars(max_grey: np.ndarray, bar_dark: float = 0.7, max_bar: float = 0.3) -> tuple[int, int, int, int]:
    """Box (x0, y0, w, h) inside the black bars of a clip, from the per-pixel maximum grey level over it.

    A bar row is dark (<= DARK_LEVEL) in every frame over at least `bar_dark` of its width; bars
    are taken from each edge inwards, at most `max_bar` of the frame on each side, and a bar of a
    row or two (encoder padding) is ignored. Bars are cut back by one more row where the picture's
    first row is a blend of bar and picture (chroma subsampling, scaling).
    """
    h, w = max_grey.shape
    dark = max_grey <= DARK_LEVEL
    rows, cols = dark.mean(1), dark.mean(0)
    top = _bar_extent(rows, bar_dark, int(max_bar * h))
    bottom = _bar_extent(rows[::-1], bar_dark, int(max_bar * h))
    left = _bar_extent(cols, bar_dark, int(max_bar * w))
    right = _bar_extent(cols[::-1], bar_dark, int(max_bar * w))
    top, bottom, left, right = (b + 2 if b > 2 else 0 for b in (top, bottom, left, right))
    return left, top, w - left - right, h - top - bottom


def static_mask(samples: list[np.ndarray], full_shape: tuple[int, int], still_std: float = 2.5,
                min_texture: float = 4.0, moving_std: float = 6.0, ring_px: int = 4, grow_px: int = 4,
                min_share: float = 0.002) -> np.ndarray | None:
    """Mask (255 scene, 0 static) at `full_shape` from grey samples spread over the clip, or None.

    Static: temporal std below `still_std` grey levels while the mean image's local std is at least
    `min_texture` (an overlay with edges, not a flat sky), or anything still that reaches up from the
    bottom edge (a bonnet's smooth body with its edge). A static patch is an overlay only where the
    scene moves all around it (temporal std of at least `moving_std` over 80% of a `ring_px` ring): the far
    end of a straight road and the skyline above it are static too, but so is what surrounds them,
    and masking them cost SfM its rotation cues (a real 15-frame sequence registered 2 keyframes
    instead of 15). Specks of a few pixels are dropped; what stays is dilated by `grow_px`
    full-resolution pixels (block edges of the compression). Under `min_share` of the picture in
    all, there is no mask (a rendered drive's specks of static sky moved its SfM poses by centimetres).
    """
    if len(samples) < 8:
        return None
    stack = np.stack(samples).astype(np.float32)
    std = stack.std(0)
    mean = stack.mean(0)
    mu = cv2.blur(mean, (5, 5))
    local_sd = np.sqrt(np.maximum(cv2.blur(mean * mean, (5, 5)) - mu * mu, 0))
    still = (std < still_std).astype(np.uint8)
    static = still & (cv2.dilate(local_sd, np.ones((5, 5), np.uint8)) >= min_texture)
    # a bonnet or dashboard: still from the bottom edge up, textured or not (its body is smooth, its edge
    # and highlights are not); where a forward camera sees the nearest road, nothing else stands still
    _, still_labels = cv2.connectedComponents(still, connectivity=8)
    bottom = np.unique(still_labels[-1][still[-1] > 0])
    static = (static | np.isin(still_labels, bottom[bottom > 0])).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(static, connectivity=8)
    keep = np.zeros(n, bool)
    for c in range(1, n):
        if stats[c, cv2.CC_STAT_AREA] < 6:
            continue
        x, y, w, h = stats[c, :4]
        x0, y0 = max(x - ring_px, 0), max(y - ring_px, 0)
        part = labels[y0:y + h + ring_px, x0:x + w + ring_px] == c
        ring = cv2.dilate(part.astype(np.uint8), np.ones((2 * ring_px + 1,) * 2, np.uint8)).astype(bool) & ~part
        around = std[y0:y + h + ring_px, x0:x + w + ring_px][ring]
        keep[c] = len(around) > 0 and float(np.percentile(around, 20)) >= moving_std
    static = keep[labels].astype(np.uint8)
    if static.mean() < min_share:  # specks, not an overlay: a mask would only perturb SfM
        return None
    static = cv2.resize(static, (full_shape[1], full_shape[0]), interpolation=cv2.INTER_NEAREST)
    k = 2 * grow_px + 1
    static = cv2.dilate(static, np.ones((k, k), np.uint8))
    return np.where(static > 0, 0, 255).astype(np.uint8)


def survey_footage(frames: Iterable[np.ndarray | None], bars: bool = True, overlays: bool = True) -> Footage | None:
    """One pass over the decoded frames (RGB, None for a failed one): the bars and the static-overlay mask.

    The mask needs frames that differ (a moving camera): samples are spread over the whole clip, at
    most MAX_SAMPLES of them, kept by halving the stride when the buffer fills.
    """
    max_grey = None
    samples: list[np.ndarray] = []
    stride, n = 1, 0
    for rgb in frames:
        if rgb is None:
            continue
        grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        if max_grey is None:
            max_grey = grey.copy()
        elif grey.shape == max_grey.shape:
            np.maximum(max_grey, grey, out=max_grey)
        if n % stride == 0:
            samples.append(grey)
            if len(samples) >= 2 * MAX_SAMPLES:
                samples, stride = samples[::2], 2 * stride
        n += 1
    if max_grey is None:
        return None
    fh, fw = max_grey.shape
    crop = find_bars(max_grey) if bars else (0, 0, fw, fh)
    x0, y0, w, h = crop
    mask = None
    if overlays:
        scale = min(1.0, ANALYSIS_WIDTH / w)
        size = (max(8, round(w * scale)), max(8, round(h * scale)))
        small = [cv2.resize(s[y0:y0 + h, x0:x0 + w], size, interpolation=cv2.INTER_AREA)
                 for s in samples[::max(1, len(samples) // MAX_SAMPLES)] if s.shape == max_grey.shape]
        mask = static_mask(small, (h, w))
    return Footage((fh, fw), crop, mask, n)
