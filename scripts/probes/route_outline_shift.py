"""Probe (not a pipeline stage): how far each mask route moves a body's outline, in mm at 1.70 m.

For the first ``--bodies`` real-world bodies of a rendered dataset, each view's stored clean mask and the
same mask made through a route (``training.perturb``: the evaluation's hand-drawn-like route, it without
the wobble, the wobble alone, the training perturbations) are framed as the network's input is framed
(each by its own bounding box and height), at ``--px`` pixels instead of 128 for a sub-pixel outline. The
shift is the symmetric mean distance between the two outlines (each outline pixel's distance to the other
outline, averaged both ways).

For scale, the same is measured between the true body's clean masks and the masks of the body the weights
predict from them (``--weights``, JointMaskNet): an outline shift that comes with a known mean vertex
error. A route that moves the outline as far as a body some millimetres off does gives a mask that is,
as far as the outline says, that body's.

    .venv/bin/python scripts/probes/route_outline_shift.py [--data data/dataset] [--bodies 300] [--px 512]
        [--weights resources/weights]

Prints one JSON object (resources/MODEL_CARD.md).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from scipy import ndimage

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from shapemask_studio.core.masks import BODY_ROWS_FRACTION  # noqa: E402
from training.perturb import HAND_DRAWN_PARTS, PerturbConfig, hand_drawn_masks, network_input  # noqa: E402

ROUTES = {**HAND_DRAWN_PARTS, "training": PerturbConfig()}
STATURE_MM = 1700.0


def framed(mask: np.ndarray, view: str, px: int) -> np.ndarray:
    """A bool mask -> the app's clean, framed mask at ``px`` pixels, bool."""
    return network_input(mask, view, out_px=px) > 0.5


def outline_shift_px(a: np.ndarray, b: np.ndarray) -> float:
    """Symmetric mean distance (pixels) between two bool masks' outlines."""
    ea = a & ~ndimage.binary_erosion(a)
    eb = b & ~ndimage.binary_erosion(b)
    da = ndimage.distance_transform_edt(~eb)[ea].mean()
    db = ndimage.distance_transform_edt(~ea)[eb].mean()
    return float((da + db) / 2)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="data/dataset")
    ap.add_argument("--bodies", type=int, default=300)
    ap.add_argument("--px", type=int, default=512)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--weights", default="resources/weights")
    args = ap.parse_args()
    import torch

    from shapemask_studio.core.body_space import vertex_error_mm
    from shapemask_studio.core.inference import Predictor
    from shapemask_studio.core.masks import MaskRenderer
    from training.dataset import STORE_PX, MaskDataset, _render_one, unpack
    from training.evaluate import _predict_all

    t0 = time.time()
    torch.set_num_threads(2)
    mm_per_px = STATURE_MM / (BODY_ROWS_FRACTION * args.px)
    ds = MaskDataset(ROOT / args.data, 2, limit=args.bodies)
    views = ("front", "lateral")
    masks = {v: [ds.mask(i, v) for i in range(len(ds))] for v in views}
    clean = {v: [framed(m, v, args.px) for m in masks[v]] for v in views}
    report = {"bodies": len(ds), "px": args.px, "mm_per_px": round(mm_per_px, 3), "routes": {}}
    for k, (r, cfg) in enumerate(ROUTES.items()):
        # (as the evaluation's route: a draw that breaks the body is drawn again, then the clean mask kept)
        report["routes"][r] = {
            v: round(float(np.mean([outline_shift_px(c, framed(m, v, args.px)) for c, m in
                                    zip(clean[v], hand_drawn_masks(masks[v], v, args.seed + 10 * k + j, cfg))]))
                     * mm_per_px, 2)
            for j, v in enumerate(views)}
    # for scale: the body the weights predict from the clean masks, its outline against the true one's
    p = Predictor.load(ROOT / args.weights)
    space = p.space
    fr = np.stack([network_input(m, "front") for m in masks["front"]])
    la = np.stack([network_input(m, "lateral") for m in masks["lateral"]])
    coeffs = _predict_all(p, fr, la)["joint"]
    pred_v = space.to_vertices(coeffs)
    pop = np.load(ROOT / "data/space/population.npz")
    err = vertex_error_mm(pred_v, pop["realworld_vertices"][: len(ds)]).mean(axis=1)
    renderer = MaskRenderer(space.faces, space.parts, lateral_layout=ds.lateral_layout)
    pred_shift = {v: [] for v in views}
    for i, vtx in enumerate(pred_v):
        for v, bits in zip(views, _render_one(renderer, vtx, 480)):
            pred_shift[v].append(outline_shift_px(clean[v][i], framed(unpack(bits, STORE_PX), v, args.px)))
    report["joint_prediction"] = {"mean_vertex_error_mm": round(float(err.mean()), 2),
                                  **{v: round(float(np.mean(pred_shift[v])) * mm_per_px, 2) for v in views}}
    report["seconds"] = round(time.time() - t0, 1)
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
