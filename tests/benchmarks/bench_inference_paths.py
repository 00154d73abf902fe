"""The Predictor's fast path against fp32: accuracy on the real-world test masks, and speed at batch 1.

Where the CPU has bf16 units the Predictor runs the convolutions in bf16 and the
fully connected layers with int8 weights (``core.nets.Int8Linear``);
``SHAPEMASK_BF16=0`` keeps everything fp32. This script loads the shipped
weights both ways and reports, for each net, the mean vertex error (mm at
1.70 m) on the real-world test subset's clean masks (``data/dataset``, made by
``python -m training render``; truth from ``data/space/population.npz``) and the mean distance between the two paths'
bodies; then the network's time per two-mask call at batch 1, the two paths
interleaved so that both see the same machine. Run by hand::

    .venv/bin/python tests/benchmarks/bench_inference_paths.py [--bodies 1000] [--calls 300]

Prints one JSON object.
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

from shapemask_studio.core.body_space import MM_PER_UNIT  # noqa: E402
from shapemask_studio.core.inference import Predictor  # noqa: E402


def _load(fast: bool) -> Predictor:
    before = os.environ.get("SHAPEMASK_BF16")
    os.environ["SHAPEMASK_BF16"] = "1" if fast else "0"
    try:
        return Predictor.load(freeze=True)  # as the app's worker loads it
    finally:
        if before is None:
            os.environ.pop("SHAPEMASK_BF16")
        else:
            os.environ["SHAPEMASK_BF16"] = before


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(ROOT / "data" / "dataset"))
    ap.add_argument("--population", default=str(ROOT / "data" / "space" / "population.npz"))
    ap.add_argument("--bodies", type=int, default=1000)
    ap.add_argument("--calls", type=int, default=300)
    args = ap.parse_args()
    torch.set_num_threads(1)
    from training.dataset import MaskDataset
    from training.perturb import network_input

    exact, fast = _load(False), _load(True)
    space = exact.space
    ds = MaskDataset(Path(args.data), 2, sigma=space.sigma, limit=args.bodies)
    if len(ds) == 0:
        print(json.dumps({"error": f"no real-world test masks under {args.data}; run python -m training render"}))
        return 1
    fronts = np.stack([network_input(ds.mask(i, "front"), "front") for i in range(len(ds))])
    lats = np.stack([network_input(ds.mask(i, "lateral"), "lateral") for i in range(len(ds))])
    truth = np.load(args.population)["realworld_vertices"][: len(ds)]  # in population order, as evaluate reads them
    report = {"fast_path": fast.info, "bodies": len(ds), "mean_vertex_mm": {}, "paths_apart_mm": {}}
    for net in ("frontal", "lateral", "joint"):
        bodies = {}
        for name, p in (("fp32", exact), ("fast", fast)):
            cs = [p.predict_inputs(fronts[s:s + 1] if net != "lateral" else None,
                                   lats[s:s + 1] if net != "frontal" else None, net)[0] for s in range(len(ds))]
            bodies[name] = space.to_vertices(np.concatenate(cs))
        report["mean_vertex_mm"][net] = {k: round(float(np.linalg.norm(v - truth, axis=-1).mean() * MM_PER_UNIT), 3)
                                         for k, v in bodies.items()}
        report["paths_apart_mm"][net] = round(float(np.linalg.norm(bodies["fp32"] - bodies["fast"], axis=-1).mean()
                                                    * MM_PER_UNIT), 3)
    times = {"fp32": [], "fast": []}
    for i in range(args.calls + 10):
        for name, p in (("fp32", exact), ("fast", fast)):
            j = i % len(ds)
            t0 = time.perf_counter()
            p.predict_inputs(fronts[j], lats[j], "joint")
            if i >= 10:
                times[name].append((time.perf_counter() - t0) * 1e3)
    report["network_ms_batch1"] = {k: {"p50": round(float(np.percentile(v, 50)), 2),
                                       "p95": round(float(np.percentile(v, 95)), 2)} for k, v in times.items()}
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
