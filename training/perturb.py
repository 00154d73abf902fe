"""Mask perturbations that make the networks robust to how a mask was made.

A mask drawn by hand, cut from a scan, or rendered at another resolution,
framing or rasterizer must give nearly the same body. Training masks are
therefore re-made at a random resolution and threshold, shifted by a
sub-pixel amount, eroded or dilated by a pixel or two, given a wobbly outline,
small holes and specks, and then go through the app's own path:
``clean_mask -> frame_mask``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import cv2
import numpy as np

from shapemask_studio.core.errors import ShapeMaskError
from shapemask_studio.core.masks import MASK_PX, clean_mask, frame_mask


@dataclass(frozen=True)
class PerturbConfig:
    p_clean: float = 0.25  # probability of no perturbation at all (still cleaned and framed)
    p_resample: float = 0.7  # re-make the mask at another resolution and threshold
    min_body_rows: int = 90  # ... with the body spanning this many rows at least
    max_body_rows: int = 240  # ... and at most
    p_morph: float = 0.4  # erode or dilate
    max_morph_px: float = 1.5  # radius at the network's 128 px scale
    p_wobble: float = 0.4  # low-frequency boundary wobble
    wobble_px: float = 1.0  # its amplitude at the 128 px scale
    p_holes: float = 0.2  # a few small holes inside the body
    p_specks: float = 0.2  # a few specks outside it
    p_gaps: float = 0.15  # thin cuts across a limb (a missing scan strip)


def _smooth_noise(shape, cells: int, rng: np.random.Generator) -> np.ndarray:
    coarse = rng.standard_normal((cells, cells)).astype(np.float32)
    return cv2.resize(coarse, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)


def perturb_mask(mask: np.ndarray, rng: np.random.Generator, cfg: PerturbConfig = PerturbConfig()) -> np.ndarray:
    """A rendered bool mask (any size, body spanning most rows) -> a plausibly hand-made bool mask.

    Parameters
    ----------
    mask : (H, W) bool
    rng : the random generator (per worker)

    Returns
    -------
    (H', W') bool, possibly at another resolution; not framed, not cleaned.
    """
    m = mask
    if rng.random() < cfg.p_clean:
        return m
    rows = np.flatnonzero(m.any(axis=1))
    body_rows = rows[-1] - rows[0] + 1
    if rng.random() < cfg.p_resample:
        target = rng.uniform(cfg.min_body_rows, min(cfg.max_body_rows, body_rows * 1.2))
        s = target / body_rows
        # A sub-pixel shift, then area resampling and a random threshold: another rasterizer.
        dx, dy = rng.uniform(-0.5, 0.5, size=2)
        mat = np.float32([[1, 0, dx], [0, 1, dy]])
        f = cv2.warpAffine(m.astype(np.float32), mat, (m.shape[1], m.shape[0]), flags=cv2.INTER_LINEAR)
        size = (max(8, int(round(m.shape[1] * s))), max(8, int(round(m.shape[0] * s))))
        f = cv2.resize(f, size, interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
        m = f > rng.uniform(0.3, 0.7)
        body_rows = max(1, int(round(body_rows * s)))
    px = body_rows / (MASK_PX * 120 / 128)  # source pixels per network pixel
    if rng.random() < cfg.p_wobble:
        amp = cfg.wobble_px * px * rng.uniform(0.3, 1.0)
        cells = int(rng.integers(4, 10))
        gx = _smooth_noise(m.shape, cells, rng) * np.float32(amp)
        gy = _smooth_noise(m.shape, cells, rng) * np.float32(amp)
        yy, xx = np.mgrid[0:m.shape[0], 0:m.shape[1]].astype(np.float32)
        m = cv2.remap(m.astype(np.uint8), (xx + gx).astype(np.float32), (yy + gy).astype(np.float32),
                      cv2.INTER_NEAREST).astype(bool)
    if rng.random() < cfg.p_morph:
        r = rng.uniform(0.5, cfg.max_morph_px) * px
        k = max(1, int(round(r)))
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * k + 1, 2 * k + 1))
        op = cv2.erode if rng.random() < 0.5 else cv2.dilate
        m = op(m.astype(np.uint8), kernel).astype(bool)
        if not m.any():
            m = mask
    m = m.copy()
    ys, xs = np.nonzero(m)
    if ys.size and rng.random() < cfg.p_holes:
        for _ in range(int(rng.integers(1, 4))):
            i = rng.integers(ys.size)
            cv2.circle(m.view(np.uint8), (int(xs[i]), int(ys[i])), max(1, int(px * rng.uniform(0.5, 2))), 0, -1)
    if rng.random() < cfg.p_specks:
        for _ in range(int(rng.integers(1, 5))):
            c = (int(rng.integers(m.shape[1])), int(rng.integers(m.shape[0])))
            cv2.circle(m.view(np.uint8), c, max(1, int(px * rng.uniform(0.3, 1.5))), 1, -1)
    if ys.size and rng.random() < cfg.p_gaps:
        i = rng.integers(ys.size)
        ang = rng.uniform(0, np.pi)
        half = px * 6
        p0 = (int(xs[i] - half * np.cos(ang)), int(ys[i] - half * np.sin(ang)))
        p1 = (int(xs[i] + half * np.cos(ang)), int(ys[i] + half * np.sin(ang)))
        cv2.line(m.view(np.uint8), p0, p1, 0, max(1, int(round(px * 0.6))))
    return m


#: The evaluation's hand-drawn-like route: strong perturbations, never a clean mask.
HAND_DRAWN = PerturbConfig(p_clean=0.0, p_resample=0.8, min_body_rows=80, p_morph=0.5, max_morph_px=1.5,
                           p_wobble=0.8, wobble_px=1.0, p_holes=0.5, p_specks=0.5, p_gaps=0.4)


#: The hand-drawn-like route and two parts of it (for probes that ask which part costs what): it without
#: the boundary wobble, and the wobble alone.
HAND_DRAWN_PARTS = {
    "hand_drawn": HAND_DRAWN,
    "no_wobble": dataclasses.replace(HAND_DRAWN, p_wobble=0.0),
    "wobble_only": dataclasses.replace(HAND_DRAWN, p_resample=0.0, p_morph=0.0, p_holes=0.0, p_specks=0.0,
                                       p_gaps=0.0),
}


def hand_drawn_masks(masks, view: str, seed: int = 0, cfg: PerturbConfig = HAND_DRAWN) -> list[np.ndarray]:
    """Bool masks perturbed as the evaluation's hand-drawn route does (:data:`HAND_DRAWN`, or ``cfg``), still
    masks (``make_input`` gives framed inputs). A perturbation that breaks the body (``clean_mask`` refuses
    it) is drawn again, up to 5 times, then the clean mask is kept."""
    rng, out = np.random.default_rng(seed), []
    for m in masks:
        for _ in range(5):
            hand = perturb_mask(m, rng, cfg)
            try:
                clean_mask(hand, view=view)
                break
            except ShapeMaskError:
                hand = m
        out.append(hand)
    return out


def network_input(mask: np.ndarray, view: str, out_px: int = MASK_PX) -> np.ndarray:
    """The app's path for a bool mask of a view ("front", "lateral"): clean, frame -> (128, 128) float32
    (``out_px``: framed at another size, e.g. for a sub-pixel outline)."""
    cleaned, _ = clean_mask(mask, view=view)
    return frame_mask(cleaned, out_px=out_px)


def rendered_inputs(renderer, bodies: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bodies (B, N, 3), rendered with a ``core.masks.MaskRenderer`` -> their clean network inputs
    ``(fronts, laterals)``, each (B, 128, 128), through the app's path."""
    fronts, laterals = [], []
    for v in bodies:
        f, lat = renderer.render(v)
        fronts.append(network_input(f, "front"))
        laterals.append(network_input(lat, "lateral"))
    return np.stack(fronts), np.stack(laterals)


def make_input(mask: np.ndarray, view: str, rng: np.random.Generator | None,
               cfg: PerturbConfig = PerturbConfig()) -> np.ndarray:
    """Stored bool mask -> network input, perturbed when ``rng`` is given (falls back to clean)."""
    if rng is None:
        return network_input(mask, view)
    try:
        return network_input(perturb_mask(mask, rng, cfg), view)
    except ShapeMaskError:  # a perturbation that broke the body (rare): use the clean mask
        return network_input(mask, view)
