"""Latency of prediction (two 128x128 masks), refinement and measurements, with the shipped weights.

Run by hand (not collected by pytest)::

    nice -n 15 .venv/bin/python tests/benchmarks/bench_predict.py [--calls 200] [--refines 10] [--threads 1] [--serial]

Targets on the 2-core development machine: predict p95 <= 15 ms, refine <= 1 s,
measure < 50 ms. Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

# One BLAS thread, set before numpy loads: with other work on the cores, BLAS threads
# stall each other and the small products here take several times longer.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from shapemask_studio.core.inference import Predictor, ViewCache  # noqa: E402
from shapemask_studio.core.measure import measure  # noqa: E402
from shapemask_studio.core.refine import refine  # noqa: E402


def _stats(times_s: list[float]) -> dict:
    ms = np.asarray(times_s) * 1e3
    return {"n": len(ms), "p50_ms": round(float(np.percentile(ms, 50)), 2),
            "p95_ms": round(float(np.percentile(ms, 95)), 2), "max_ms": round(float(ms.max()), 2)}


def _time(fn, n: int, warmup: int = 5) -> dict:
    """Wall-clock stats, plus the process's CPU time per call: on a shared machine the wall
    clock also counts the time other processes held the cores."""
    for _ in range(warmup):
        fn()
    times = []
    c0 = time.process_time()
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    out = _stats(times)
    out["cpu_mean_ms"] = round((time.process_time() - c0) / n * 1e3, 2)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=200, help="predict and measure calls")
    parser.add_argument("--refines", type=int, default=10, help="refine calls (up to 60 iterations each, at most ~1 s)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (0: leave torch's default)")
    parser.add_argument("--serial", action="store_true",
                        help="both views on the calling thread (Predictor.parallel_views off)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    predictor = Predictor.load(freeze=True, parallel_views=False if args.serial else None)  # as the app's worker
    space = predictor.space
    coeffs = space.sample(8, np.random.default_rng(0))
    bodies = space.to_vertices(coeffs)
    masks = [tuple(m > 0.5 for m in predictor.renderer.masks(v)) for v in bodies]  # bool, 128x128
    counter = iter(range(10 ** 9))
    cache = ViewCache()

    def predict(render=True):
        front, lateral = masks[next(counter) % len(masks)]
        return predictor.predict(front=front, lateral=lateral, render=render)

    report = {
        "machine": {"cpus": os.cpu_count(), "load_avg_1m": round(os.getloadavg()[0], 2),
                    "python": platform.python_version(), "torch": torch.__version__,
                    "torch_threads": torch.get_num_threads(), "two_threads": predictor.uses_two_threads()},
        "weights": predictor.info,
        "predict_two_masks": _time(predict, args.calls),
        "predict_two_masks_no_render": _time(lambda: predict(render=False), args.calls),
        "network_only": _time(lambda: predictor.predict_inputs(*[m.astype(np.float32) for m in masks[0]]), args.calls),
        # FrontalNet: the frontal mask and its mirror image (Predictor.reads_mirror), no re-rendering
        "predict_front_only_no_render": _time(lambda: predictor.predict(front=masks[next(counter) % len(masks)][0],
                                                                        render=False), args.calls),
        # a frontal stroke in the app: the lateral view's descriptor comes from the cache (ViewCache)
        "predict_front_stroke_cached_lateral_no_render": _time(
            lambda: predictor.predict(front=masks[next(counter) % len(masks)][0], lateral=masks[0][1],
                                      cache=cache, render=False), args.calls),
        "measure": _time(lambda: measure(bodies[next(counter) % len(bodies)], space), args.calls),
    }
    preds = [predict() for _ in range(args.refines)]
    if preds:
        refine(predictor, preds[0])  # warm-up: the first call builds caches (basis rows, torch's kernels)
    refine_ms, gains = [], []
    c0 = time.process_time()
    for p in preds:
        t0 = time.perf_counter()
        r = refine(predictor, p)
        refine_ms.append(time.perf_counter() - t0)  # the whole call, as a user waits for it
        rec = r.repairs["refine"][0]
        gains.append(np.mean(list(rec["iou_after"].values())) - np.mean(list(rec["iou_before"].values())))
    if preds:
        report["refine"] = _stats(refine_ms)
        report["refine"]["cpu_mean_ms"] = round((time.process_time() - c0) / len(preds) * 1e3, 2)
        report["refine"]["mean_iou_gain"] = round(float(np.mean(gains)), 4)
    report["machine"]["load_avg_1m_after"] = round(os.getloadavg()[0], 2)
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
