"""Probe (not a pipeline stage): what a head that reads the masks' outlines can do on hand-drawn-like masks,
and what training it on such masks buys.

The joint head reads, beside the branches' descriptors, each view's coverage profiles and outline
readings (:func:`shapemask_studio.core.nets.view_profiles`, 1408 numbers a view). This probe reads only
those, with no network: fresh bodies drawn as the real-world ones are (``PopulationSampler``, seed 11, as
``view_floor.py``), their masks rendered and stored as the dataset stores them (the whole side
silhouette, 256 px), then made network inputs by the app's path, clean or through the evaluation's
hand-drawn-like route (``training.perturb.HAND_DRAWN``: re-made at another resolution and threshold,
wobbled, eroded or dilated, holes, specks and cuts). A standardized ridge (the penalty chosen on
validation bodies of the route it is fitted on) is fitted on clean inputs, on hand-drawn-like ones
(``--copies`` draws of each body) or on both, and each is scored on the test bodies' clean and
hand-drawn-like inputs: mean vertex error in mm at 1.70 m, PCA floor included.

So it says how far a head of the shipped kind falls on hand-drawn masks when fitted on clean ones, and
how much of that fitting it on hand-drawn ones wins back, and at what cost on clean masks. A linear
reading of the outline is not the networks: the figures bound nothing, they say which way to go.
With ``--weights`` the features are instead what those weights' joint head reads (the branches'
descriptors with the profiles and outline readings, standardized), and the head itself is scored too: what
refitting it on hand-drawn-like masks would buy. ``--route`` takes a part of the route instead of all of it.

    .venv/bin/python scripts/probes/hand_drawn_floor.py [--train 12000] [--val 1500] [--test 1000] [--copies 2]
        [--route hand_drawn|no_wobble|wobble_only] [--weights resources/weights] [--mlp_epochs 30] [--features F]

Needs the ``train`` extra (anny). Prints one JSON object (see resources/MODEL_CARD.md).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time
from multiprocessing import get_context
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from shapemask_studio.core.body_space import BodySpace, vertex_error_mm  # noqa: E402
from shapemask_studio.core.nets import view_profiles  # noqa: E402
from training.perturb import HAND_DRAWN_PARTS, make_input, network_input  # noqa: E402
from training.space import PopulationSampler, SpaceConfig  # noqa: E402
from view_floor import Ridge, draw, mlp_fit  # noqa: E402

#: the hand-drawn-like route, or a part of it (``--route``): which perturbations of HAND_DRAWN are on
ROUTES = HAND_DRAWN_PARTS

_WORKER = {}  # (per worker process) the renderer and the weights' Predictor, made once


def _readings(job: tuple) -> tuple[np.ndarray, np.ndarray | None]:
    """(bodies (B, N, 3), copies, seed, route, weights) -> the features of each body's clean inputs, then
    of ``copies`` draws of the route (:data:`ROUTES`), (B, 1 + copies, F), and with ``weights`` the
    shipped joint head's coefficients of each (B, 1 + copies, 50), else None. The features: without
    ``weights``, both views' profiles and outline readings (F = 2 * 1408, front then lateral); with them,
    what the weights' joint head reads (:meth:`JointMaskNet.inputs`, standardized: F = 4352)."""
    from shapemask_studio.core.inference import Predictor
    from shapemask_studio.core.masks import MaskRenderer
    from training.dataset import STORE_PX, _render_one, unpack

    bodies, copies, seed, route, weights = job
    torch.set_num_threads(1)
    if "renderer" not in _WORKER:
        space = BodySpace.load()
        _WORKER["renderer"] = MaskRenderer(space.faces, space.parts, lateral_layout="whole")
    renderer = _WORKER["renderer"]
    rng = np.random.default_rng(seed)
    fronts, laterals = [], []
    for v in bodies:
        stored = [unpack(b, STORE_PX) for b in _render_one(renderer, v, 480)]
        for k in range(1 + copies):
            f, lat = ((network_input(m, view) if k == 0 else make_input(m, view, rng, ROUTES[route]))
                      for m, view in zip(stored, ("front", "lateral")))
            fronts.append(f)
            laterals.append(lat)
    fr, la = np.stack(fronts), np.stack(laterals)
    shape = (len(bodies), 1 + copies, -1)
    if weights is None:
        x = torch.as_tensor(fr)[:, None], torch.as_tensor(la)[:, None]
        return torch.cat([view_profiles(x[0]), view_profiles(x[1])], 1).numpy().reshape(shape), None
    if weights not in _WORKER:
        _WORKER[weights] = Predictor.load(weights)
    p = _WORKER[weights]
    if p.lateral_layout != "whole":
        raise SystemExit(f"{weights} read the {p.lateral_layout!r} lateral layout; this probe renders the whole one")
    width, sigma = p.profile_width("joint"), torch.as_tensor(p.space.sigma)
    feats, coeffs = [], []
    with torch.inference_mode():
        for s in range(0, len(fr), 64):
            f, lat = fr[s:s + 64], la[s:s + 64]
            ins = (p.descriptor("front", f, mirror=p.reads_mirror("joint")), p.descriptor("lateral", lat),
                   *((p.head_profile(f, width), p.head_profile(lat, width)) if width else ()))
            feats.append(p.joint.inputs(*ins).numpy())
            coeffs.append((p.joint(*ins) * sigma).numpy())
    return np.concatenate(feats).reshape(shape), np.concatenate(coeffs).reshape(shape)


def readings(bodies: np.ndarray, copies: int, seed: int, route: str, weights: str | None,
             chunk: int = 200) -> tuple[np.ndarray, np.ndarray | None]:
    jobs = [(bodies[i:i + chunk], copies, seed + i, route, weights) for i in range(0, len(bodies), chunk)]
    with get_context("spawn").Pool(2) as pool:  # (forked after anny and torch ran, the workers hang)
        parts = list(tqdm(pool.imap(_readings, jobs), total=len(jobs), desc="masks", file=sys.stderr))
    return np.concatenate([a for a, _ in parts]), (None if weights is None else np.concatenate([c for _, c in parts]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--train", type=int, default=12000, help="bodies to fit on (the last --val choose the penalty)")
    ap.add_argument("--val", type=int, default=1500)
    ap.add_argument("--test", type=int, default=1000)
    ap.add_argument("--copies", type=int, default=2, help="hand-drawn-like draws of each body")
    ap.add_argument("--seed", type=int, default=11, help="not the population's (0): fresh bodies")
    ap.add_argument("--route", choices=tuple(ROUTES), default="hand_drawn",
                    help="the perturbed inputs: the evaluation's route, or it without the wobble, or the wobble alone")
    ap.add_argument("--weights", default=None,
                    help="read what these weights' joint head reads (descriptors, profiles, outline readings) "
                         "instead of the readings alone, and score the head itself too (e.g. resources/weights)")
    ap.add_argument("--mlp_epochs", type=int, default=0,
                    help="also a correcting MLP (view_floor.mlp_fit) over the ridge fitted on the route's inputs")
    ap.add_argument("--penalties", default="1e-4,1e-3,1e-2,3e-2,1e-1,3e-1,1")
    ap.add_argument("--features", default=None, help="an .npz that keeps the readings: written if absent, else read")
    args = ap.parse_args()
    t0 = time.time()
    space = BodySpace.load()
    cache = Path(args.features) if args.features else None
    if cache is not None and cache.exists():
        with np.load(cache) as z:
            x_train, x_test, y_train, test = z["x_train"], z["x_test"], z["y_train"], z["test"]
            route = str(z["route"]) if "route" in z.files else "hand_drawn"
            weights = str(z["weights"]) if "weights" in z.files else ""
            c_test = z["c_test"] if "c_test" in z.files else None
        if (len(x_train) != args.train or x_train.shape[1] != 1 + args.copies or route != args.route
                or weights != (args.weights or "")):
            raise SystemExit(f"{cache} holds {x_train.shape[:2]} (bodies, 1 + copies) of route {route} read by "
                             f"{weights or 'no network'}, not --train/--copies/--route/--weights")
    else:
        with contextlib.redirect_stdout(sys.stderr):  # anny's skinning backend prints its set-up on stdout
            sampler = PopulationSampler(SpaceConfig(), seed=args.seed)
            train = draw(sampler, args.train, 500)
            test = draw(sampler, args.test, 500)
        y_train = space.project(train).astype(np.float64)
        x_train, _ = readings(train, args.copies, args.seed * 1000, args.route, args.weights)
        x_test, c_test = readings(test, args.copies, args.seed * 1000 + 10 ** 6, args.route, args.weights)
        del train
        if cache is not None:
            np.savez(cache, x_train=x_train, x_test=x_test, y_train=y_train, test=test, route=args.route,
                     weights=args.weights or "", **({} if c_test is None else {"c_test": c_test}))
    print(f"readings: {time.time() - t0:.0f} s", file=sys.stderr)

    penalties = [float(p) for p in args.penalties.split(",")]
    n_fit = args.train - args.val
    val_v = space.to_vertices(y_train[n_fit:])
    copies = list(range(1, 1 + args.copies))
    fits = {"clean": [0], args.route: copies, "both": [0, *copies]}

    def scored(coeffs_of) -> dict[str, float]:
        """``coeffs_of(c)``: the test bodies' coefficients from their inputs ``c`` (0 clean, 1.. the route's
        draws) -> the mean vertex error in mm on the clean inputs and on the route's (over its draws)."""
        return {f"test_{r}_mm": round(float(np.mean([vertex_error_mm(space.to_vertices(coeffs_of(c)), test).mean()
                                                     for c in cs])), 3)
                for r, cs in (("clean", [0]), (args.route, copies))}

    report = {"route": args.route, "reader": args.weights or "profiles and outline readings", "train": args.train,
              "val": args.val, "test": args.test, "copies": args.copies, "seed": args.seed,
              "pca_floor_mm": round(float(vertex_error_mm(space.to_vertices(space.project(test)), test).mean()), 3),
              "mean_body_mm": round(float(vertex_error_mm(space.mean, test).mean()), 3), "fitted_on": {}}
    if c_test is not None:  # the weights' own head, as shipped
        report["shipped_head"] = scored(lambda c: c_test[:, c])
        print("shipped head", report["shipped_head"], file=sys.stderr, flush=True)
    # A feature (almost) constant on the fitted bodies' clean masks says nothing, and standardized by its tiny
    # spread, one other row would swamp the Gram matrix (the nets' standardized inputs have such columns):
    # kept, those whose spread is over 1e-3 of the median one.
    sd = x_train[:n_fit, 0].std(0)
    keep = sd > 1e-3 * np.median(sd)
    x_train, x_test = x_train[..., keep], x_test[..., keep]
    for name, which in fits.items():
        fit_x = np.concatenate([x_train[:n_fit, c] for c in which])
        fit_y = np.concatenate([y_train[:n_fit]] * len(which))
        ridge = Ridge(fit_x, fit_y)
        fitted = ridge.weights(penalties)
        # the penalty that does best on the validation bodies' inputs of the same route(s)
        scores = {p: float(np.mean([vertex_error_mm(space.to_vertices(ridge.predict(w, x_train[n_fit:, c])),
                                                    val_v).mean() for c in which])) for p, w in fitted.items()}
        best = min(scores, key=scores.get)
        w_fit = fitted[best]  # (fitted without the validation bodies: the MLP's start)
        for c in which:
            ridge.add(x_train[n_fit:, c], y_train[n_fit:])
        w = ridge.weights([best])[best]
        report["fitted_on"][name] = {"penalty": best,
                                     "val_mm_by_penalty": {str(p): round(s, 3) for p, s in scores.items()},
                                     **scored(lambda c: ridge.predict(w, x_test[:, c]))}
        if args.mlp_epochs and name != "clean":
            # rows: the fitted bodies' inputs of each route fitted on, then the validation bodies' (a perturbed draw)
            x = np.concatenate([x_train[:n_fit, c] for c in which] + [x_train[n_fit:, which[-1]]])
            y = np.concatenate([y_train[:n_fit]] * len(which) + [y_train[n_fit:]])
            fit, val = slice(0, n_fit * len(which)), slice(n_fit * len(which), len(x))
            predict_fn, val_mm, ridge_val_mm = mlp_fit(x, y, ridge.predict(w_fit, x), fit, val, space, val_v,
                                                       args.mlp_epochs)
            del x
            report["fitted_on"][name]["ridge_plus_mlp"] = {
                "val_mm": round(val_mm, 3), "ridge_val_mm": round(ridge_val_mm, 3),
                **scored(lambda c: predict_fn(x_test[:, c], ridge.predict(w_fit, x_test[:, c])))}
        print(name, report["fitted_on"][name], file=sys.stderr, flush=True)
    report["seconds"] = round(time.time() - t0, 1)
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
