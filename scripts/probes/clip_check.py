"""Probe: what clipping the joint head's standardized inputs (``core.nets.STANDARDIZED_CLIP``) does to its bodies.

Reads the standardized inputs that ``hand_drawn_floor.py --weights resources/weights --features F`` stored (fresh
bodies' clean and hand-drawn-like masks, as the weights' joint head reads them) and applies the weights' joint
head to them clipped at each ``--clips`` value, or not at all ("none"), straight through its layers (``fc``, and
``res`` where it has one). Prints, per clip, the mean and worst vertex error in mm at 1.70 m of the test bodies'
clean and hand-drawn-like masks and of the fitting bodies' (the first ``--bodies``), and how many are off by
more than 60 mm.

    .venv/bin/python scripts/probes/clip_check.py --features runs/hdf/nets.npz [--clips none,50] [--bodies 12000]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from shapemask_studio.core.body_space import vertex_error_mm  # noqa: E402
from shapemask_studio.core.inference import Predictor  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--features", default="runs/hdf/nets.npz")
    ap.add_argument("--weights", default=None, help="default: the shipped weights (those the features were read by)")
    ap.add_argument("--clips", default="none,50")
    ap.add_argument("--bodies", type=int, default=12000, help="fitting bodies scored too")
    args = ap.parse_args()
    p = Predictor.load(args.weights) if args.weights else Predictor.load()
    j, space = p.joint, p.space
    sigma = torch.as_tensor(space.sigma)
    z = np.load(args.features)
    xt, y, xs, test = z["x_train"][:args.bodies], z["y_train"][:args.bodies], z["x_test"], z["test"]
    tv = space.to_vertices(y)

    def err(x: np.ndarray, truth: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            x = torch.as_tensor(x)
            w = j.fc(x) + (j.res(x) if j.args.residual else 0)
        return vertex_error_mm(space.to_vertices((w * sigma).numpy()), truth).mean(1)

    for c in args.clips.split(","):
        clip = (lambda a: a) if c == "none" else (lambda a, c=float(c): np.clip(a, -c, c))
        clean = err(clip(xs[:, 0]), test)
        hand = np.concatenate([err(clip(xs[:, k]), test) for k in range(1, xs.shape[1])])
        fit_hand = np.concatenate([err(clip(xt[s:s + 2000, k]), tv[s:s + 2000])
                                   for k in range(1, xt.shape[1]) for s in range(0, len(xt), 2000)])
        fit_clean = np.concatenate([err(clip(xt[s:s + 2000, 0]), tv[s:s + 2000]) for s in range(0, len(xt), 2000)])
        print(f"clip {c}: test clean {clean.mean():.3f} (max {clean.max():.1f}) | test hand-drawn {hand.mean():.3f} "
              f"(p99 {np.percentile(hand, 99):.1f}, max {hand.max():.1f}) | fitting bodies' hand-drawn "
              f"{fit_hand.mean():.3f} (max {fit_hand.max():.1f}, over 60 mm: {(fit_hand > 60).sum()} of "
              f"{len(fit_hand)}) | their clean {fit_clean.mean():.3f} (max {fit_clean.max():.1f})", flush=True)


if __name__ == "__main__":
    main()
