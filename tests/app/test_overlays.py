"""The canvases' and the 3D view's overlays from a prediction: the silhouette error map and the outlines."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from shapemask_studio.app import overlays
from shapemask_studio.core.masks import Framing


@pytest.fixture(scope="module")
def own(predictor):
    """A sampled body's prediction with its own framed masks rendered, and its lateral vertices."""
    space = predictor.space
    coeffs = space.sample(1, np.random.default_rng(4), 1.0)[0]
    pred = predictor.from_coeffs(coeffs, render=True)
    return pred, predictor.renderer_for(None).used_lateral


def test_a_body_against_its_own_masks_has_no_silhouette_error(own):
    """Drawn masks that are the body's own silhouettes give 0 everywhere (the unsigned distance to the drawn
    outline gave 6-20 mm on every outline vertex, the distance of a pixel centre from the edge)."""
    pred, lateral_vertices = own
    err = overlays.silhouette_error_mm(pred.vertices, pred.masks, dict(pred.masks), lateral_vertices)
    assert err.shape == (len(pred.vertices),)
    assert float(err.max()) == 0.0


def test_a_drawn_mask_a_pixel_wider_reads_as_a_pixel_of_error(own):
    """Drawn masks dilated by one framed pixel all round: the outline vertices are about a framed pixel (14 mm
    at 1.70 m) off, and the vertices inside the silhouettes not at all."""
    pred, lateral_vertices = own
    kernel = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
    wider = {v: cv2.dilate(np.asarray(m, np.float32), kernel) for v, m in pred.masks.items()}  # (grey: the 0.5
    # crossing moves out by a pixel, as the coverage's half-covered edge pixels stay half covered)
    err = overlays.silhouette_error_mm(pred.vertices, pred.masks, {"front": wider["front"]}, lateral_vertices)
    on = err > 0
    assert 0.05 < on.mean() < 0.7, on.mean()
    assert abs(float(np.median(err[on])) - overlays.MM_PER_FRAMED_PX) < 0.35 * overlays.MM_PER_FRAMED_PX, \
        float(np.median(err[on]))


def test_the_outline_runs_along_the_masks_edges_and_leaves_out_holes():
    """A rectangle covering columns 100-149 and rows 20-219 has its outline on x = 100 and 150, y = 20 and 220
    (through the edge pixels' centres it was half a pixel inside); a hole in it has no outline of its own."""
    m = np.zeros((256, 256), np.float32)
    m[20:220, 100:150] = 1
    m[100:120, 115:130] = 0
    identity = Framing(row0=0, col0=0, scale=1.0, top=0, left=0)
    paths = overlays.outline_paths(m, identity)
    assert len(paths) == 1
    xy = paths[0]
    assert np.allclose([xy[:, 0].min(), xy[:, 0].max(), xy[:, 1].min(), xy[:, 1].max()], [100, 150, 20, 220],
                       atol=0.01), (xy.min(axis=0), xy.max(axis=0))
    m[:, :] = 0
    m[0:30, 0:30] = 1  # (a body at the image's corner is closed round too)
    (xy,) = overlays.outline_paths(m, identity)
    assert np.allclose([xy[:, 0].min(), xy[:, 0].max(), xy[:, 1].min(), xy[:, 1].max()], [0, 30, 0, 30],
                       atol=0.01)
