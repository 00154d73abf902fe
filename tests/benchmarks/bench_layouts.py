"""Lateral masks of both layouts on the real-world bodies: how the shipped weights read each, with the
layout read from the mask (as the app and the CLI do) and with one layout's weights for all.

    .venv/bin/python tests/benchmarks/bench_layouts.py [--bodies 1000] [--hand-drawn] [--out runs/bench/layouts.json]

Needs ``data/space/population.npz`` (``python -m training space``): the real-world bodies' exact meshes.
Each body's frontal mask and its lateral mask in each layout are rendered by ``core.masks`` and given to
``Predictor.predict`` as a user's masks are (unframed bool images); ``--hand-drawn`` sends them through
the evaluation's hand-drawn-like route first. Mean vertex error, mm at 1.70 m (JointMaskNet, two masks;
LateralNet, the lateral mask alone), and the share of lateral masks read in their own layout.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from shapemask_studio.core.body_space import MM_PER_UNIT, normalize_vertices
from shapemask_studio.core.inference import Predictor
from shapemask_studio.core.masks import MaskRenderer

from _realworld import realworld_parser  # (beside this script)


def main() -> None:
    args = realworld_parser(__doc__).parse_args()
    verts = np.load(args.population)["realworld_vertices"][: args.bodies].astype(np.float64)
    p = Predictor.load()
    space = p.space
    renderers = {lay: MaskRenderer(space.faces, space.parts, lateral_layout=lay) for lay in ("whole", "paper")}
    route = None
    if args.hand_drawn:
        from training.perturb import hand_drawn_masks
        route = hand_drawn_masks
    t0 = time.time()
    errs: dict[str, list] = {}
    read_right = {lay: [] for lay in renderers}
    for i, v in enumerate(verts):
        truth = normalize_vertices(v)[0]
        front = renderers["whole"].view(v, "front")
        if route:
            front = route([front], "front", seed=i)[0]
        for drawn, renderer in renderers.items():
            lateral = renderer.view(v, "lateral")
            if route:
                lateral = route([lateral], "lateral", seed=10_000 + i)[0]
            for read in ("auto", "whole", "paper"):
                for net, kw in (("joint", {"front": front, "lateral": lateral}), ("lateral", {"lateral": lateral})):
                    r = p.predict(**kw, render=False, lateral_layout=read)
                    if read == "auto" and net == "joint":
                        read_right[drawn].append(r.lateral_layout == drawn)
                    err = float(np.linalg.norm(r.vertices - truth, axis=1).mean() * MM_PER_UNIT)
                    errs.setdefault(f"{net} | drawn {drawn} | read {read}", []).append(err)
    report = {"bodies": len(verts), "route": "hand_drawn" if route else "clean",
              "mean_mm": {k: round(float(np.mean(e)), 3) for k, e in errs.items()},
              "read_in_own_layout": {k: round(float(np.mean(x)), 4) for k, x in read_right.items()},
              "minutes": round((time.time() - t0) / 60, 1), "weights": p.info}
    print(json.dumps(report, indent=1))
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
