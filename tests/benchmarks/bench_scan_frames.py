"""Scans turned, leaning or cut off: how well does a body fit them? IoU and distance to the scan.

Run by hand (not collected by pytest)::

    .venv/bin/python tests/benchmarks/bench_scan_frames.py [--bodies 10] [--weights resources/weights]

The ten real-world sample bodies of ``resources/samples`` (exact anny meshes, never seen in training) are
written as scans in mm, Z up, with the person turned about the vertical, leaning forward or back, or with the
feet cut off, and imported as ``shapemask reconstruct --scan`` does (``load_scan``, ``scan_masks``, the
JointMaskNet body placed on the scan). For each case: the body's mean IoU with the scan's two masks, and the
95th percentile of its vertices' distances to the scan (mm), each averaged over the bodies; and the same with
the scan read along the file's axes only (``STRAIGHTEN_MIN_DEG`` and ``LEAN_MIN_DEG`` past every turn and lean:
the import before the twenty-fifth session). Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402
import trimesh  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from shapemask_studio.core import scan_import  # noqa: E402
from shapemask_studio.core.export import to_canonical  # noqa: E402
from shapemask_studio.core.inference import Predictor  # noqa: E402
from shapemask_studio.core.resources import resource_path  # noqa: E402

#: (name, turn about the vertical, lean about the left-right axis, degrees; feet cut off below this height, m)
CASES = (("along the axes", 0.0, 0.0, None), ("turned 20 deg", 20.0, 0.0, None), ("turned 45 deg", 45.0, 0.0, None),
         ("leaning 10 deg", 0.0, 10.0, None), ("turned 30, leaning 8 deg", 30.0, -8.0, None),
         ("feet cut off (0.15 m)", 0.0, 0.0, 0.15))


def _turned(deg: float, axis: int) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    i, j = [k for k in range(3) if k != axis]
    r = np.eye(3)
    r[i, i] = r[j, j] = c
    r[i, j], r[j, i] = s, -s
    return r


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bodies", type=int, default=10)
    ap.add_argument("--weights", default=None, help="a weights folder (default: the shipped ones)")
    args = ap.parse_args()
    predictor = Predictor.load(args.weights)
    faces = predictor.space.faces.astype(np.int64)
    bodies = np.load(resource_path("samples", "realworld_samples.npz"))["vertices"][: args.bodies]
    out: dict = {"bodies": len(bodies), "cases": {}}
    threshold_now = scan_import.STRAIGHTEN_MIN_DEG, scan_import.LEAN_MIN_DEG
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        for name, turn, lean, cut in CASES:
            row = {}
            for label, threshold in (("now", threshold_now), ("along the file's axes", (1e9, 1e9))):
                scan_import.STRAIGHTEN_MIN_DEG, scan_import.LEAN_MIN_DEG = threshold
                ious, p95s = [], []
                for i, v in enumerate(bodies):
                    canonical = to_canonical(v, 175.0)
                    f = faces if cut is None else faces[(canonical[faces][:, :, 2] > cut).all(axis=1)]
                    file_v = canonical @ _turned(turn, 2) @ _turned(lean, 0) * 1000.0  # mm
                    path = Path(tmp) / f"scan_{i}.ply"
                    trimesh.Trimesh(file_v, f, process=False).export(str(path))
                    try:
                        scan = scan_import.load_scan(path, predictor=predictor)
                        masks = scan_import.scan_masks(scan, predictor)
                        pred = scan_import.predict_from_masks(predictor, masks)
                        body, _ = scan_import.place_on_scan(pred, scan)
                        d = scan_import.distance_to_scan(body, scan)
                        ious.append(float(np.mean(list(pred.iou.values()))))
                        p95s.append(float(np.percentile(d, 95)))
                    except Exception as exc:  # (a scan refused counts as a failure)
                        ious.append(0.0)
                        p95s.append(float("nan"))
                        row.setdefault("refused", []).append(str(exc)[:120])
                row[label] = {"iou": round(float(np.mean(ious)), 4), "p95_mm": round(float(np.nanmean(p95s)), 1)}
            scan_import.STRAIGHTEN_MIN_DEG, scan_import.LEAN_MIN_DEG = threshold_now
            out["cases"][name] = row
            print(name, row, file=sys.stderr)
    out["seconds"] = round(time.perf_counter() - t0, 1)
    out["load"] = os.getloadavg()[0]
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
