"""Probe (not a pipeline stage): which masks should silhouette refinement leave alone?

Refinement fits the body's outline to the input's. On clean masks that helps; on a
rough, hand-made outline it fits the roughness. ``core.refine`` therefore skips masks
that the network's body matches badly (``RefineConfig.min_start_iou``, "noisy masks").
This probe tunes that gate on bodies that the model card's figures never use: the
base bodies of the *synthetic* test split (real bodies held out of training, their
masks rendered from their exact meshes, as the real-world ones are).

``collect`` predicts each body from its clean masks and from hand-drawn-like ones
(``training.perturb.hand_drawn_masks``; ``--draws`` of them per body, with seeds
``seed, seed + 1, ...``), with both masks (JointMaskNet) and with the frontal one alone
(FrontalNet), refines every prediction with every gate off (``min_start_iou``, the
repairs rule and ``min_iou_gain``; ``--config key=value`` changes any other setting of
``RefineConfig``), and writes one record per prediction: error before and after (mm at
1.70 m), the mean IoU before and after, the repairs that ``clean_mask`` made and how far
the whitened coefficients moved. ``--screen 0.92`` skips the refinement (and records the
body as predicted) where the IoU is under 0.92, which makes many hand-drawn draws cheap;
gates under the screen then mean nothing. ``analyze`` prints, for each gate, the mean change
of the error per route and net, and how many predictions it would refine.

    .venv/bin/python scripts/probes/refine_gate.py collect [--bodies 200] [--weights DIR] [--routes clean hand_drawn]
        [--nets joint frontal_only] [--draws 1] [--screen 0] [--config key=value ...] [--data data/dataset --augment data/augment]
        [--out runs/refine_gate.json]
    .venv/bin/python scripts/probes/refine_gate.py analyze [--out runs/refine_gate.json[,more.json]]

Needs the render stage's dataset (``--data``), the augment stage's bodies (``--augment``: which
base body each row is) and ``data/space`` (the space stage).
"""

from __future__ import annotations

import argparse
import dataclasses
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

from shapemask_studio.core.body_space import BodySpace, vertex_error_mm  # noqa: E402
from shapemask_studio.core.inference import Predictor  # noqa: E402
from shapemask_studio.core.refine import REFINE_KEY, RefineConfig, refine  # noqa: E402
from training.dataset import MaskDataset  # noqa: E402
from training.perturb import hand_drawn_masks  # noqa: E402

ROUTES = ("clean", "hand_drawn")
NETS = ("joint", "frontal_only")


def _base_test_bodies(n: int, seed: int, data: str = "data/dataset", augment: str = "data/augment"):
    """(front masks, lateral masks, exact vertices) of n base bodies of the synthetic test split."""
    data, space_dir = ROOT / data, ROOT / "data" / "space"
    ds = MaskDataset(data, 1)
    base = np.flatnonzero(ds.is_base)
    pick = np.sort(np.random.default_rng(seed).choice(base, min(n, len(base)), replace=False))
    ds.take(pick)
    bodies = np.load(ROOT / augment / "bodies.npz")
    detail = np.load(space_dir / "detail.npz")
    bank_row = {int(r): i for i, r in enumerate(detail["index"])}
    space = BodySpace.load()
    fronts, laterals, truths = [], [], []
    for i in range(len(ds)):
        row = int(ds.index[i])
        exact = space.to_vertices(ds.coeffs[row]) + detail["residual"][bank_row[int(bodies["base_index"][row])]]
        fronts.append(ds.mask(i, "front"))
        laterals.append(ds.mask(i, "lateral"))
        truths.append(exact.astype(np.float32))
    return fronts, laterals, truths


def _config(overrides: list[str]) -> RefineConfig:
    """RefineConfig with every gate off and ``key=value`` overrides (numbers, or 0/1 for flags)."""
    kw = {}
    for item in overrides:
        key, value = item.split("=", 1)
        default = getattr(RefineConfig(), key)
        kw[key] = value not in ("0", "false", "False") if isinstance(default, bool) else type(default)(value)
    return dataclasses.replace(RefineConfig(), min_start_iou=0.0, single_view_min_start_iou=0.0,
                               hand_made_repairs=(), min_iou_gain=0.0, **kw)


def collect(args) -> None:
    torch.set_num_threads(1)
    predictor = Predictor.load(args.weights)
    fronts, laterals, truths = _base_test_bodies(args.bodies, args.seed, args.data, args.augment)
    ungated = _config(args.config)
    sigma = predictor.space.sigma
    records, t0 = [], time.perf_counter()
    for route in args.routes:
        draws = range(args.draws) if route == "hand_drawn" else range(1)
        for draw in draws:
            if route == "hand_drawn":
                seed = args.seed + draw
                f_all, l_all = hand_drawn_masks(fronts, "front", seed), hand_drawn_masks(laterals, "lateral", seed)
            else:
                f_all, l_all = fronts, laterals
            for k, true in enumerate(truths):
                for net in args.nets:
                    pred = predictor.predict(front=f_all[k], lateral=l_all[k] if net == "joint" else None)
                    before = float(vertex_error_mm(pred.vertices, true).mean())
                    rec = {"route": route, "net": net, "body": k, "draw": draw, "error_before": before,
                           "iou_before": float(np.mean(list(pred.iou.values()))),
                           "repairs": sorted({s["step"] for steps in pred.repairs.values() for s in steps})}
                    if rec["iou_before"] < args.screen:  # left as predicted: no gate under the screen is analysed
                        rec.update(error_after=before, iou_after=rec["iou_before"], kept="screened", shift=0.0)
                    else:
                        out = refine(predictor, pred, config=ungated)
                        r = out.repairs[REFINE_KEY][0]
                        rec.update(error_after=float(vertex_error_mm(out.vertices, true).mean()),
                                   iou_after=float(np.mean(list(r["iou_after"].values()))), kept=r["kept"],
                                   shift=float(np.sqrt(np.mean(((out.coeffs - pred.coeffs) / sigma) ** 2))))
                    records.append(rec)
            print(f"{route} draw {draw}: {len(truths)} bodies, {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"weights": predictor.info, "bodies": len(truths), "seed": args.seed,
                               "draws": args.draws, "screen": args.screen, "config": args.config,
                               "source": f"{args.data} synthetic test split, base bodies", "records": records}))
    print(f"wrote {out}", file=sys.stderr)


def _gate_table(records: list[dict], gates: dict) -> dict:
    table = {}
    for name, keep in gates.items():
        row = {}
        for route in ROUTES:
            for net in NETS:
                rs = [r for r in records if r["route"] == route and r["net"] == net]
                if not rs:
                    continue
                change = [(r["error_after"] - r["error_before"]) if keep(r) else 0.0 for r in rs]
                row[f"{route}/{net}"] = {"mean_change_mm": round(float(np.mean(change)), 4),
                                         "refined": int(sum(keep(r) for r in rs))}
        table[name] = row
    return table


def analyze(args) -> None:
    parts = [json.loads(Path(p).read_text()) for p in args.out.split(",")]
    data, records = parts[0], [r for part in parts for r in part["records"]]
    cfg = RefineConfig()

    def gain(r):  # records refined with the gain rule off (the probe's config): kept == "refined" iff gain >= 0
        return r.get("iou_after", r["iou_before"]) - r["iou_before"]

    def shipped(r):  # the gates of RefineConfig's defaults
        gate = cfg.min_start_iou if r["net"] == "joint" else cfg.single_view_min_start_iou
        return (r["iou_before"] >= gate and not set(r["repairs"]) & set(cfg.hand_made_repairs)
                and gain(r) >= cfg.min_iou_gain)

    gates = {"none": lambda r: True, "RefineConfig() defaults": shipped}
    for g in (0.85, 0.875, 0.90, 0.91, 0.92, 0.93, 0.935, 0.94, 0.95):
        gates[f"iou>={g}"] = lambda r, g=g: r["iou_before"] >= g
        gates[f"iou>={g}, no hand-made repairs"] = (
            lambda r, g=g: r["iou_before"] >= g and not set(r["repairs"]) & set(cfg.hand_made_repairs))
        for m in (0.005, 0.01, 0.015):
            gates[f"iou>={g}, no hand-made repairs, gain>={m}"] = (
                lambda r, g=g, m=m: r["iou_before"] >= g and not set(r["repairs"]) & set(cfg.hand_made_repairs)
                and gain(r) >= m)
    print(json.dumps({"weights": data["weights"], "bodies": data["bodies"], "source": data["source"],
                      "gates": _gate_table(records, gates)}, indent=1))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("what", choices=("collect", "analyze"))
    ap.add_argument("--bodies", type=int, default=200)
    ap.add_argument("--weights", default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--routes", nargs="+", default=list(ROUTES), choices=ROUTES,
                    help="collect: which masks (one process each runs them side by side)")
    ap.add_argument("--out", default="runs/refine_gate.json", help="collect: the records; analyze: files, comma-separated")
    ap.add_argument("--draws", type=int, default=1, help="collect: hand-drawn-like masks drawn per body (seeds seed, seed+1, ...)")
    ap.add_argument("--screen", type=float, default=0.0,
                    help="collect: refine only predictions whose mean IoU is at least this (the others are recorded unrefined)")
    ap.add_argument("--data", default="data/dataset", help="collect: the render stage's dataset")
    ap.add_argument("--augment", default="data/augment", help="collect: the augment stage's output that made it")
    ap.add_argument("--config", nargs="*", default=[], help="collect: RefineConfig overrides, key=value")
    ap.add_argument("--nets", nargs="+", default=list(NETS), choices=NETS,
                    help="collect: joint (both masks) and/or frontal_only (the frontal mask alone)")
    args = ap.parse_args()
    (collect if args.what == "collect" else analyze)(args)


if __name__ == "__main__":
    main()
