"""Drawn German information plates pasted into real photos: the verifier's only examples of them.

Why: GTSDB labels prohibitory, danger, mandatory and priority/yield/stop signs, never the rectangular
information plates (direction signs, street names, blue and yellow signposts), so a verifier trained on
its photos calls them background. Pasting drawn plates into those photos teaches the shape in a real
street's light and clutter: white direction plates with a blue border and blue text rows, blue plates
with white text, yellow direction plates and white or grey street-name plates with black text (some with
an arrow end), of aspect 0.3-6, 12-80 px, brightness and colour cast taken from the photo around
them, slightly tilted in perspective, blurred and noisy as a real camera sees them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

STYLES = ("direction", "blue", "yellow", "street", "grey_street")
_BLUE, _WHITE, _BLACK, _YELLOW, _GREY = (160, 80, 20), (240, 240, 240), (30, 30, 30), (30, 200, 240), (190, 190, 185)


@dataclass(frozen=True)
class PlateParams:
    """How information plates are drawn and pasted (their ranges: a KITTI or GTSDB camera at 5-60 m)."""

    long_side_px: tuple[float, float] = (16.0, 80.0)  # the plate's longer side, log-uniform
    aspect: tuple[float, float] = (0.3, 6.0)  # width over height, log-uniform
    min_side_px: float = 12.0  # the shorter side at least this: smaller plates are blobs, as windows and lamps are
    tilt: float = 0.12  # perspective: each corner moved up to this fraction of the plate's sides
    blur_sigma: tuple[float, float] = (0.0, 1.1)
    noise: float = 6.0  # pixel noise std (0..255)
    gain: tuple[float, float] = (0.35, 1.15)  # face brightness over the photo around it (scaled by its mean)
    pole_p: float = 0.5  # a grey pole below the plate this often


def plate_size(rng: np.random.Generator, p: PlateParams) -> tuple[int, int]:
    """(width, height) px of one plate: aspect and longer side log-uniform, the shorter side >= min_side_px."""
    aspect = math.exp(rng.uniform(*np.log(p.aspect)))
    long = math.exp(rng.uniform(*np.log(p.long_side_px)))
    w, h = (long, long / aspect) if aspect >= 1 else (long * aspect, long)
    k = max(1.0, p.min_side_px / min(w, h))
    return max(int(round(w * k)), 1), max(int(round(h * k)), 1)


def _text_rows(img: np.ndarray, box: tuple[int, int, int, int], colour: tuple, rng: np.random.Generator,
               rows: int) -> None:
    """Word-like bars in rows (letters too small to read at sign distance are blobs of ink)."""
    x1, y1, x2, y2 = box
    pitch = (y2 - y1) / rows
    for r in range(rows):
        top = y1 + r * pitch + 0.2 * pitch
        hgt = max(2.0, 0.55 * pitch)
        x = x1 + rng.uniform(0, 0.15) * (x2 - x1)
        end = x1 + rng.uniform(0.55, 1.0) * (x2 - x1)
        while x < end:
            word = rng.uniform(0.15, 0.45) * (x2 - x1)
            cv2.rectangle(img, (int(x), int(top)), (int(min(x + word, end)), int(top + hgt)), colour, -1)
            x += word + rng.uniform(0.04, 0.1) * (x2 - x1)


def render(style: str, w: int, h: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """One plate's face (BGR float, 4x the size) and its alpha mask (float 0..1, same size)."""
    s = 4
    W, H = w * s, h * s
    jit = lambda c: tuple(float(np.clip(v + rng.normal(0, 15), 0, 255)) for v in c)  # noqa: E731
    face = np.zeros((H, W, 3), np.float32)
    alpha = np.ones((H, W), np.float32)
    t = max(2, int(0.07 * min(W, H)))
    face_c, edge_c, ink = {"direction": (_WHITE, _BLUE, _BLUE), "blue": (_BLUE, _WHITE, _WHITE),
                           "yellow": (_YELLOW, _BLACK, _BLACK), "street": (_WHITE, _BLACK, _BLACK),
                           "grey_street": (_GREY, _GREY, _BLACK)}[style]
    face[:] = jit(edge_c)
    cv2.rectangle(face, (t, t), (W - 1 - t, H - 1 - t), jit(face_c), -1)
    inner = (2 * t, 2 * t, W - 2 * t, H - 2 * t)
    if style == "direction" and rng.random() < 0.5 and H > 3 * W // 4:  # a blue band at the foot (a route's name)
        band = int(0.15 * H)
        cv2.rectangle(face, (t, H - t - band), (W - 1 - t, H - 1 - t), jit(_BLUE), -1)
        inner = (2 * t, 2 * t, W - 2 * t, H - t - band - t)
    rows = max(1, min(int(rng.integers(1, 7)), int((inner[3] - inner[1]) / (2.5 * s))))
    if inner[2] - inner[0] > 2 and inner[3] - inner[1] > 2:
        _text_rows(face, inner, jit(ink), rng, rows)
    if style in ("street", "grey_street", "yellow") and W > 2.5 * H and rng.random() < 0.5:  # an arrow end
        tip = int(0.5 * H)
        left = rng.random() < 0.5
        x_tip = np.arange(W) if left else W - 1 - np.arange(W)
        y = np.abs(np.arange(H) - (H - 1) / 2)[:, None]
        alpha = np.where(x_tip[None, :] < tip, (y <= x_tip[None, :] * (H / 2) / tip), 1.0).astype(np.float32)
    return face, alpha


def warp(face: np.ndarray, alpha: np.ndarray, rng: np.random.Generator, tilt: float
         ) -> tuple[np.ndarray, np.ndarray]:
    """The face seen slightly obliquely: its corners moved by up to `tilt` of its sides, into their bounds."""
    H, W = alpha.shape
    src = np.float32([[0, 0], [W, 0], [W, H], [0, H]])
    dst = src + rng.uniform(-tilt, tilt, (4, 2)).astype(np.float32) * np.float32([W, H])
    dst -= dst.min(0)
    size = (int(math.ceil(dst[:, 0].max())), int(math.ceil(dst[:, 1].max())))
    M = cv2.getPerspectiveTransform(src, dst)
    return (cv2.warpPerspective(face, M, size, flags=cv2.INTER_LINEAR),
            cv2.warpPerspective(alpha, M, size, flags=cv2.INTER_LINEAR))


def paste_plate(img: np.ndarray, rng: np.random.Generator, p: PlateParams = PlateParams()) -> tuple | None:
    """Paste one drawn information plate into `img` (in place); its tight box (u1 v1 u2 v2, pixel centres at
    integers) or None when it does not fit."""
    style = STYLES[int(rng.integers(len(STYLES)))]
    w, h = plate_size(rng, p)
    face, alpha = warp(*render(style, w, h, rng), rng, p.tilt)
    fh, fw = max(1, round(alpha.shape[0] / 4)), max(1, round(alpha.shape[1] / 4))
    face = cv2.resize(face, (fw, fh), interpolation=cv2.INTER_AREA)
    alpha = cv2.resize(alpha, (fw, fh), interpolation=cv2.INTER_AREA)
    H, W = img.shape[:2]
    if fh >= H - 2 or fw >= W - 2:
        return None
    x, y = int(rng.integers(0, W - fw)), int(rng.integers(0, H - fh))
    ring = img[max(0, y - fh):y + 2 * fh, max(0, x - fw):x + 2 * fw].reshape(-1, 3).astype(np.float32)
    mean = ring.mean(0)
    cast = np.sqrt((mean + 10) / (float(mean.mean()) + 10))  # the photo's colour cast, half of it
    gain = rng.uniform(*p.gain) * np.clip(mean.mean() / 110.0, 0.5, 1.4)
    face = face * gain * cast
    sigma = rng.uniform(*p.blur_sigma)
    if sigma > 0.3:
        face, alpha = cv2.GaussianBlur(face, (0, 0), sigma), cv2.GaussianBlur(alpha, (0, 0), sigma)
    face = face + rng.normal(0, p.noise, face.shape)
    rows, cols = np.flatnonzero((alpha >= 0.5).any(1)), np.flatnonzero((alpha >= 0.5).any(0))
    if not len(rows):
        return None
    if rng.random() < p.pole_p and y + fh < H - 1:
        pw = max(1, fw // 14)
        cv2.rectangle(img, (x + fw // 2 - pw // 2, y + fh), (x + fw // 2 + pw // 2, H - 1),
                      tuple(float(v) for v in rng.uniform(60, 160, 3)), -1)
    a = alpha[..., None]
    region = img[y:y + fh, x:x + fw].astype(np.float32)
    img[y:y + fh, x:x + fw] = np.clip(region * (1 - a) + face * a, 0, 255).astype(np.uint8)
    return (x + cols[0] - 0.5, y + rows[0] - 0.5, x + cols[-1] + 0.5, y + rows[-1] + 0.5)
