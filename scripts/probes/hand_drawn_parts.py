"""Probe: which part of the evaluation's hand-drawn-like route costs what (not a stage).

``evaluate``'s ``hand_drawn`` route (``training.perturb.HAND_DRAWN``) re-makes each mask at another
resolution and threshold, wobbles its outline, erodes or dilates it, and adds holes, specks and thin
cuts. This probe scores the same nets on the first ``--bodies`` real-world bodies with each of those
perturbations alone, at the route's own strength and probability, and with the route minus each one,
so that the cost of each is seen apart. Mean vertex error in mm at 1.70 m against the exact vertices,
as ``evaluate`` scores it.

    .venv/bin/python scripts/probes/hand_drawn_parts.py --weights resources/weights --data data/v14/dataset \\
        --population data/v7/space/population.npz --bodies 500 > runs/v15/hand_drawn_parts.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from shapemask_studio.core.body_space import vertex_error_mm  # noqa: E402
from shapemask_studio.core.inference import Predictor  # noqa: E402
from training.dataset import MaskDataset  # noqa: E402
from training.evaluate import _predict_all  # noqa: E402
from training.perturb import HAND_DRAWN, make_input, network_input  # noqa: E402

#: each part of the route: the PerturbConfig probabilities that switch it on
PARTS = {"resample": ("p_resample",), "wobble": ("p_wobble",), "erode_dilate": ("p_morph",),
         "holes_specks_cuts": ("p_holes", "p_specks", "p_gaps")}
ALL_P = tuple(k for ks in PARTS.values() for k in ks)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--weights", default="resources/weights")
    ap.add_argument("--data", default="data/dataset")
    ap.add_argument("--population", default="data/space/population.npz")
    ap.add_argument("--bodies", type=int, default=500)
    ap.add_argument("--seed", type=int, default=123)
    args = ap.parse_args()
    torch.set_num_threads(2)
    t0 = time.time()
    p = Predictor.load(REPO / args.weights)
    ds = MaskDataset(REPO / args.data, 2, sigma=p.space.sigma, limit=args.bodies)
    true_v = np.load(REPO / args.population)["realworld_vertices"][: len(ds)]
    masks = [(ds.mask(i, "front"), ds.mask(i, "lateral")) for i in range(len(ds))]

    routes = {"clean": None, "hand_drawn (as evaluate)": HAND_DRAWN}
    for name, keys in PARTS.items():
        routes[f"only {name}"] = dataclasses.replace(HAND_DRAWN, **{k: 0.0 for k in ALL_P if k not in keys})
        routes[f"all but {name}"] = dataclasses.replace(HAND_DRAWN, **{k: 0.0 for k in keys})
    report = {"weights": str(args.weights), "bodies": len(ds), "mm": {}}
    for name, cfg in routes.items():
        rng = np.random.default_rng(args.seed)
        if cfg is None:
            fr = np.stack([network_input(f, "front") for f, _ in masks])
            la = np.stack([network_input(lat, "lateral") for _, lat in masks])
        else:
            fr = np.stack([make_input(f, "front", rng, cfg) for f, _ in masks])
            la = np.stack([make_input(lat, "lateral", rng, cfg) for _, lat in masks])
        preds = _predict_all(p, fr, la)
        report["mm"][name] = {net: round(float(vertex_error_mm(p.space.to_vertices(c), true_v).mean()), 3)
                              for net, c in preds.items()}
        print(name, report["mm"][name], file=sys.stderr)
    report["seconds"] = round(time.time() - t0, 1)
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
