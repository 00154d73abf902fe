"""Does silhouette refinement help on held-out bodies? Vertex error and IoU before/after, and its time.

Run by hand (not collected by pytest)::

    .venv/bin/python tests/benchmarks/bench_refine.py [--bodies 100] [--weights resources/weights]

Uses the real-world test subset (exact anny meshes never seen in training):
from ``data/dataset`` and ``data/space/population.npz`` when the training
data is on this machine, else the 10 bodies of ``resources/samples``. Each
body is predicted from its clean masks (JointMaskNet with both masks, and
FrontalNet with the frontal one alone), then refined with the defaults.
Requirement (issue 5): refinement must not raise the mean vertex error.
``--hand-drawn`` first perturbs every mask as the evaluation's hand-drawn route
does (``training.perturb.HAND_DRAWN``: wobble, gaps, specks, holes, another
resolution; needs the ``train`` extra). Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from shapemask_studio.core.body_space import vertex_error_mm  # noqa: E402
from shapemask_studio.core.inference import Predictor  # noqa: E402
from shapemask_studio.core.refine import REFINE_KEY, refine  # noqa: E402


def _bodies(n: int):
    """(front masks, lateral masks, true vertices, source) of up to n real-world bodies."""
    data, pop = ROOT / "data" / "dataset", ROOT / "data" / "space" / "population.npz"
    if (data / "meta.npz").exists() and pop.exists():
        from training.dataset import MaskDataset

        ds = MaskDataset(data, 2)
        idx = np.linspace(0, len(ds) - 1, min(n, len(ds))).astype(int)
        verts = np.load(pop)["realworld_vertices"]
        return ([ds.mask(i, "front") for i in idx], [ds.mask(i, "lateral") for i in idx],
                [verts[i].astype(np.float32) for i in idx], "data/dataset real-world split")
    s = np.load(ROOT / "resources" / "samples" / "realworld_samples.npz")
    shape = tuple(s["shape"])

    def unpack(bits):
        return np.unpackbits(bits, axis=-1)[:, :shape[1]].astype(bool)  # packed along rows

    k = min(n, len(s["vertices"]))
    return ([unpack(b) for b in s["front"][:k]], [unpack(b) for b in s["lateral"][:k]],
            [v.astype(np.float32) for v in s["vertices"][:k]], "resources/samples")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bodies", type=int, default=100)
    ap.add_argument("--weights", default=None)
    ap.add_argument("--hand-drawn", action="store_true", help="perturb the masks as hand-drawn ones first")
    ap.add_argument("--nets", nargs="+", default=["joint", "frontal_only"], choices=["joint", "frontal_only"],
                    help="which predictions to refine (one process each runs them side by side)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    predictor = Predictor.load(args.weights)
    fronts, laterals, truths, source = _bodies(args.bodies)
    if args.hand_drawn:
        from training.perturb import hand_drawn_masks

        fronts, laterals = hand_drawn_masks(fronts, "front"), hand_drawn_masks(laterals, "lateral")
        source += ", hand-drawn-like masks"
    refine(predictor, predictor.predict(front=fronts[0], lateral=laterals[0]))  # warm-up
    report = {"bodies": len(truths), "source": source, "weights": predictor.info}
    for label in args.nets:
        use_lateral = label == "joint"
        before, after, iou0, iou1, secs, kept = [], [], [], [], [], 0
        for f, lat, true in zip(fronts, laterals, truths):
            pred = predictor.predict(front=f, lateral=lat if use_lateral else None)
            t0 = time.perf_counter()
            out = refine(predictor, pred)
            secs.append(time.perf_counter() - t0)
            rec = out.repairs[REFINE_KEY][0]
            kept += rec["kept"] == "refined"
            before.append(float(vertex_error_mm(pred.vertices, true).mean()))
            after.append(float(vertex_error_mm(out.vertices, true).mean()))
            iou0.append(float(np.mean(list(rec["iou_before"].values()))))
            iou1.append(float(np.mean([out.iou[v] for v in rec["iou_before"]])))  # the body returned
        report[label] = {
            "mean_vertex_error_mm_before": round(float(np.mean(before)), 3),
            "mean_vertex_error_mm_after": round(float(np.mean(after)), 3),
            "bodies_worse_by_over_0.5mm": int(np.sum(np.array(after) > np.array(before) + 0.5)),
            "mean_iou_before": round(float(np.mean(iou0)), 4),
            "mean_iou_after": round(float(np.mean(iou1)), 4),
            "refined_kept": kept,
            "seconds_p50": round(float(np.percentile(secs, 50)), 3),
            "seconds_p95": round(float(np.percentile(secs, 95)), 3),
            "seconds_max": round(float(np.max(secs)), 3),
        }
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
