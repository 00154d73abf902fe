"""Probe (not a pipeline stage): do the nets see real bodies' masks as they see their training masks?

Every training body is a body-space body (a real body's PCA projection, or a synthetic
body made in the 50-component space), while the real-world test bodies' masks come
from their exact meshes. This renders the 1000 real-world bodies both ways, exact and
projected onto the body space, runs the three nets on the clean masks, and prints each
net's mean vertex error (mm at 1.70 m) against the exact and the projected bodies.

    .venv/bin/python scripts/probes/projection_gap.py [--bodies 1000] [--weights DIR]

Needs ``data/space/population.npz`` (the ``space`` stage). See resources/MODEL_CARD.md.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from shapemask_studio.core.body_space import vertex_error_mm  # noqa: E402
from shapemask_studio.core.inference import Predictor  # noqa: E402
from training.perturb import rendered_inputs  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bodies", type=int, default=1000)
    ap.add_argument("--weights", default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    p = Predictor.load(args.weights)
    exact = np.load(ROOT / "data" / "space" / "population.npz")["realworld_vertices"][: args.bodies]
    projected = p.space.to_vertices(p.space.project(exact))
    for name, bodies in (("exact", exact), ("projected", projected)):
        fronts, laterals = rendered_inputs(p.renderer, bodies)
        for net in ("frontal", "lateral", "joint"):
            c, _ = p.predict_inputs(fronts if net != "lateral" else None, laterals if net != "frontal" else None, net)
            pv = p.space.to_vertices(c)
            print(f"masks of the {name} bodies, {net}: {vertex_error_mm(pv, exact).mean():.3f} mm against the exact "
                  f"bodies, {vertex_error_mm(pv, projected).mean():.3f} against the projected", flush=True)


if __name__ == "__main__":
    main()
