"""Probe (not a pipeline stage): how low can each net's error go on what its view shows at all?

An oracle far better informed than any mask: it knows the exact 2D position of every vertex that the
view shows (FrontalNet: x, z of every vertex; LateralNet: y, z of the head, torso and left leg, the
parts the lateral mask keeps by the paper's layout; JointMaskNet: both), framed as a mask is framed
(centred on the view's own bounding box, scaled by its own height). A linear map from that to the 50
coefficients is fitted by ridge on fresh bodies drawn exactly as the real-world ones are, and scored
on other fresh bodies as the nets are (mean vertex error in mm at 1.70 m, PCA floor included).

A mask carries much less than these positions (an outline, at 128 px), so a net that reads a mask is
not expected to reach the oracle's figure; a target below it asks the view for information it does
not hold. The fit is linear: on these bodies (a Gaussian-like shape space and a 2 deg pose jitter,
small enough for rotations to act almost linearly) the best nonlinear map is not expected to do much
better, but this is an estimate, not a proof. ``3d`` (every coordinate of every vertex) checks the
method: it must come out at the PCA floor.

Those positions include the skin near the joints, which moves with the arms even where the arms are
cut away, and the inside of the outline, which no mask shows. So the probe also reads what a lateral
mask does show, its outline, and nothing else: the front and back extent of each row of the lateral
silhouette (``lateral_outline_960``: the exact render at 960 body rows, 1.8 mm a pixel at 1.70 m;
``lateral_outline_128``: the framed 128 px network input, its coverage giving the sub-pixel edge),
resampled to 240 rows; and the frontal outline likewise, each part on its own (``frontal_outline_960``,
head and torso together; a little more than a mask shows, where parts overlap), and both
(``joint_outline_960``). The outline views are read by the same ridge, and by the ridge plus a small
MLP (two hidden layers of 512) that corrects it, started at zero and kept at its best epoch on the
validation bodies. ``lateral_outline_arms_960`` and ``joint_outline_arms_960`` read the lateral view
with the arms and the right leg kept: not the paper's layout, but what keeping them would add.

    .venv/bin/python scripts/probes/view_floor.py [--train 20000] [--test 2000] [--every 6]

Needs the ``train`` extra (anny). Prints one JSON object (see resources/MODEL_CARD.md).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from shapemask_studio.core.body_space import BodySpace, normalize_vertices, vertex_error_mm  # noqa: E402
from training.space import PopulationSampler, SpaceConfig  # noqa: E402

#: The parts the lateral mask keeps (DESIGN.md: arms and the right leg removed).
LATERAL_PARTS = ("head", "torso", "leg_l")


def framed(v: np.ndarray, horizontal: int) -> np.ndarray:
    """(B, n, 3) -> (B, n, 2): the view's (horizontal, z) coordinates as a mask frames them, centred
    on their own bounding box and scaled by their own height."""
    h, z = v[..., horizontal], v[..., 2]
    z0, z1 = z.min(1, keepdims=True), z.max(1, keepdims=True)
    scale = 2.0 / (z1 - z0)
    hc = 0.5 * (h.min(1, keepdims=True) + h.max(1, keepdims=True))
    return np.stack([(h - hc) * scale, (z - 0.5 * (z0 + z1)) * scale], axis=-1)


VIEWS = ("frontal", "lateral", "lateral_whole_body", "joint", "3d", "lateral_outline_960", "lateral_outline_128",
         "frontal_outline_960", "joint_outline_960", "lateral_outline_arms_960", "joint_outline_arms_960")
OUTLINE_VIEWS = VIEWS[5:]
#: Views made of two others, side by side.
JOINED = {"joint": ("frontal", "lateral"), "joint_outline_960": ("frontal_outline_960", "lateral_outline_960"),
          "joint_outline_arms_960": ("frontal_outline_960", "lateral_outline_arms_960")}


def components(names) -> set[str]:
    """The views that ``names`` need computed (a joined view needs its two parts)."""
    return {c for n in names for c in JOINED.get(n, (n,))}


def views(v: np.ndarray, lateral_sel: np.ndarray, every: int, names) -> dict[str, np.ndarray]:
    """Per information set that is not a joined one, (B, features) float32."""
    sub = np.arange(v.shape[1]) % every == 0
    out = {}
    if "frontal" in names:
        out["frontal"] = framed(v[:, sub], 0).reshape(len(v), -1)
    if "lateral" in names:
        out["lateral"] = framed(v[:, sub & lateral_sel], 1).reshape(len(v), -1)
    if "lateral_whole_body" in names:
        out["lateral_whole_body"] = framed(v[:, sub], 1).reshape(len(v), -1)
    if "3d" in names:
        out["3d"] = v[:, sub].reshape(len(v), -1)
    if {"lateral_outline_960", "lateral_outline_128", "frontal_outline_960"} & set(names):
        o = outlines(v, _outlines)
        n = 2 * OUTLINE_ROWS
        out["lateral_outline_960"], out["lateral_outline_128"] = o[:, :n], o[:, n:2 * n]
        out["frontal_outline_960"] = o[:, 2 * n:]
    if "lateral_outline_arms_960" in names:
        out["lateral_outline_arms_960"] = outlines(v, _lateral_arms_outlines)
    return {k: out[k] for k in names}


OUTLINE_ROWS = 240


def outline(img: np.ndarray, rows: int = OUTLINE_ROWS) -> np.ndarray:
    """A lateral silhouette (H, W), bool or coverage in [0, 1] -> (2 * rows,) front and back extent of
    each row, the rows resampled to span the body, centred on the outline's bounding box and scaled by
    the body's height. A coverage image gives the sub-pixel edge (the edge pixels' coverage)."""
    cov = np.asarray(img, np.float32)
    on = cov > 0
    body = np.flatnonzero(on.any(axis=1))
    r0, r1 = body[0], body[-1]
    left, right, have = np.zeros(r1 - r0 + 1), np.zeros(r1 - r0 + 1), np.zeros(r1 - r0 + 1, bool)
    for i, r in enumerate(range(r0, r1 + 1)):
        cols = np.flatnonzero(on[r])
        if len(cols):
            have[i] = True
            left[i] = cols[0] + 1.0 - cov[r, cols[0]]
            right[i] = cols[-1] + cov[r, cols[-1]]
    idx = np.arange(r1 - r0 + 1)
    left, right = (np.interp(idx, idx[have], e[have]) for e in (left, right))
    at = np.linspace(0, r1 - r0, rows)
    left, right = np.interp(at, idx, left), np.interp(at, idx, right)
    centre, scale = 0.5 * (left.min() + right.max()), 2.0 / (r1 - r0 + 1)
    return np.concatenate([(left - centre) * scale, (right - centre) * scale]).astype(np.float32)


#: The frontal view's parts, each outlined on its own (head and torso together).
FRONT_PARTS = (("head", "torso"), ("arm_l",), ("arm_r",), ("leg_l",), ("leg_r",))


def part_outlines(img: np.ndarray, r0: int, r1: int, centre: float, rows: int = OUTLINE_ROWS) -> np.ndarray:
    """One part's frontal render (bool) -> (2 * rows,) its left and right extent on the body's rows
    ``r0..r1`` resampled, centred and scaled as the body; rows the part does not reach are 0."""
    at = np.linspace(r0, r1, rows).round().astype(int)
    left, right = np.zeros(rows), np.zeros(rows)
    for i, r in enumerate(at):
        cols = np.flatnonzero(img[r])
        if len(cols):
            left[i], right[i] = cols[0] - centre, cols[-1] + 1 - centre
    scale = 2.0 / (r1 - r0 + 1)
    return np.concatenate([left, right]) * scale


def _outlines(bodies: np.ndarray) -> np.ndarray:
    """(B, N, 3) -> (B, 7 * 2 * OUTLINE_ROWS): the lateral outline of the exact 960-row render, the same
    of the 128 px input, and the frontal 960-row render's five parts, each outlined on its own."""
    from shapemask_studio.core.masks import MaskRenderer, render_view

    space = BodySpace.load()
    renderer = MaskRenderer(space.faces, space.parts)
    part_faces = [space.faces[np.isin(space.parts, [space.part_names.index(n) for n in names])[space.faces].all(1)]
                  for names in FRONT_PARTS]
    every = np.arange(space.n_vertices)
    out = []
    for v in bodies:
        row = [outline(renderer.view(v, "lateral", body_rows=960)), outline(renderer.view_mask(v, "lateral"))]
        whole = renderer.view(v, "front", body_rows=960)
        on_rows, on_cols = np.flatnonzero(whole.any(1)), np.flatnonzero(whole.any(0))
        centre = 0.5 * (on_cols[0] + on_cols[-1] + 1)
        for faces in part_faces:  # the whole body's framing (``used``: every vertex)
            img = render_view(v, faces, "front", body_rows=960, used=every)[0]
            row.append(part_outlines(img, on_rows[0], on_rows[-1], centre))
        out.append(np.concatenate(row))
    return np.stack(out).astype(np.float32)


def _lateral_arms_outlines(bodies: np.ndarray) -> np.ndarray:
    """(B, N, 3) -> (B, 2 * OUTLINE_ROWS): the outline of the exact 960-row lateral render of the whole
    body, the arms and the right leg kept (not the paper's layout: what keeping them would add)."""
    from shapemask_studio.core.masks import render_view

    faces = BodySpace.load().faces
    return np.stack([outline(render_view(v, faces, "lateral", body_rows=960)[0]) for v in bodies])


def outlines(bodies: np.ndarray, work=_outlines, processes: int = 2, chunk: int = 250) -> np.ndarray:
    from multiprocessing import get_context

    parts = [bodies[i:i + chunk] for i in range(0, len(bodies), chunk)]
    with get_context("fork").Pool(processes) as pool:
        return np.concatenate(list(tqdm(pool.imap(work, parts), total=len(parts), desc="outlines",
                                        file=sys.stderr)))


def mlp_fit(x: np.ndarray, y: np.ndarray, base: np.ndarray, fit: slice, val: slice, space: BodySpace,
            val_v: np.ndarray, epochs: int = 100, seed: int = 0):
    """A small MLP that corrects a linear map: coefficients = ``base`` (the ridge's, fitted on ``fit``) +
    MLP(x), its last layer zero at the start, so that it begins as the ridge. Trained on ``fit`` with Adam
    and a cosine schedule on the raw coefficients (their squared error is the vertex error's); the epoch
    best on ``val`` (whose bodies' vertices are ``val_v``) is kept, the ridge itself (epoch 0) included.
    Returns (predict function (x, base), validation mm kept, the ridge's validation mm)."""
    torch.manual_seed(seed)
    mu, sd = x[fit].mean(0), x[fit].std(0) + 1e-8
    ys = y[fit].std()
    xt = torch.as_tensor((x - mu) / sd, dtype=torch.float32)
    rt = torch.as_tensor((y - base) / ys, dtype=torch.float32)
    net = torch.nn.Sequential(torch.nn.Linear(x.shape[1], 512), torch.nn.ReLU(), torch.nn.Linear(512, 512),
                              torch.nn.ReLU(), torch.nn.Linear(512, y.shape[1]))
    torch.nn.init.zeros_(net[-1].weight)
    torch.nn.init.zeros_(net[-1].bias)
    n_fit = fit.stop - fit.start
    opt = torch.optim.AdamW(net.parameters(), lr=5e-4, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, epochs * ((n_fit + 255) // 256))

    def val_mm() -> float:
        net.eval()
        with torch.no_grad():
            pred = base[val] + net(xt[val]).numpy() * ys
        return float(vertex_error_mm(space.to_vertices(pred), val_v).mean())

    ridge_mm = best = val_mm()
    best_state = {k: v.clone() for k, v in net.state_dict().items()}
    for _ in range(epochs):
        net.train()
        for b in torch.randperm(n_fit).split(256):
            i = b + fit.start
            loss = ((net(xt[i]) - rt[i]) ** 2).sum(1).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
        mm = val_mm()
        if mm < best:
            best, best_state = mm, {k: v.clone() for k, v in net.state_dict().items()}
    net.load_state_dict(best_state)
    net.eval()

    def predict_fn(xs: np.ndarray, base_s: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return base_s + net(torch.as_tensor((xs - mu) / sd, dtype=torch.float32)).numpy() * ys

    return predict_fn, best, ridge_mm


def draw(sampler: PopulationSampler, n: int, batch: int) -> np.ndarray:
    out = []
    for start in tqdm(range(0, n, batch), desc="bodies", file=sys.stderr):
        ph, lc, rotvecs = sampler.draw(min(batch, n - start))
        out.append(normalize_vertices(sampler.run(ph, lc, rotvecs)["vertices"].numpy())[0].astype(np.float32))
    return np.concatenate(out)


class Ridge:
    """Standardized ridge regression, y ~ x, at several penalties (relative to the mean diagonal of the
    standardized Gram matrix) from one eigendecomposition; ``add`` grows the Gram matrix by more rows."""

    def __init__(self, x: np.ndarray, y: np.ndarray):
        self.mu, self.sd, self.y_mean = x.mean(0), x.std(0) + 1e-8, y.mean(0)
        self.xtx = np.zeros((x.shape[1],) * 2)
        self.xty = np.zeros((x.shape[1], y.shape[1]))
        self.add(x, y)

    def add(self, x: np.ndarray, y: np.ndarray) -> None:
        xs = ((x - self.mu) / self.sd).astype(np.float64)
        self.xtx += xs.T @ xs
        self.xty += xs.T @ (y - self.y_mean)

    def weights(self, penalties) -> dict[float, np.ndarray]:
        lam, vec = np.linalg.eigh(self.xtx)
        proj = vec.T @ self.xty
        scale = lam.mean()
        return {p: vec @ (proj / (lam + p * scale)[:, None]) for p in penalties}

    def predict(self, w: np.ndarray, x: np.ndarray) -> np.ndarray:
        return ((x - self.mu) / self.sd) @ w + self.y_mean


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--train", type=int, default=20000)
    ap.add_argument("--val", type=int, default=2000, help="bodies (of --train) that choose the penalty")
    ap.add_argument("--test", type=int, default=2000)
    ap.add_argument("--every", type=int, default=6, help="keep every n-th vertex")
    ap.add_argument("--seed", type=int, default=11, help="not the population's (0): fresh bodies")
    ap.add_argument("--batch", type=int, default=500)
    ap.add_argument("--penalties", default="1e-7,1e-6,1e-5,1e-4,1e-3,1e-2")
    ap.add_argument("--views", default=",".join(VIEWS), help=f"any of {', '.join(VIEWS)}")
    ap.add_argument("--mlp_epochs", type=int, default=100, help="for the outline views; 0: ridge only")
    ap.add_argument("--features", default=None,
                    help="an .npz that keeps the bodies' features: written if absent, else read (then the "
                         "drawing options are ignored)")
    args = ap.parse_args()
    t0 = time.time()
    space = BodySpace.load()
    names = args.views.split(",")
    if set(names) - set(VIEWS):
        raise SystemExit(f"unknown views {set(names) - set(VIEWS)}")
    cache = Path(args.features) if args.features else None
    f_train, f_test, test, y_train = {}, {}, None, None
    if cache is not None and cache.exists():  # features of an earlier run (the same bodies)
        with np.load(cache) as z:
            test, y_train = z["test"], z["y_train"]
            have = {k[len("train_"):] for k in z.files if k.startswith("train_")}
            f_train = {n: z[f"train_{n}"] for n in components(names) & have}
            f_test = {n: z[f"test_{n}"] for n in components(names) & have}
        if len(y_train) != args.train:
            raise SystemExit(f"{cache} holds {len(y_train)} training bodies, not --train {args.train}")
    missing = components(names) - set(f_train)
    if missing:
        cached_test = test
        with contextlib.redirect_stdout(sys.stderr):  # anny's skinning backend prints its set-up on stdout
            sampler = PopulationSampler(SpaceConfig(), seed=args.seed)
            train = draw(sampler, args.train, args.batch)
            test = draw(sampler, args.test, args.batch)
        if cached_test is not None and (cached_test.shape != test.shape or not np.allclose(cached_test, test)):
            raise SystemExit(f"{cache} holds other bodies than --seed {args.seed} draws")
        if train.shape[1] != space.n_vertices:
            raise SystemExit("the body space has another topology than anny's")
        lateral_sel = space.part_mask(*LATERAL_PARTS)
        y_train = space.project(train).astype(np.float64)
        f_train.update(views(train, lateral_sel, args.every, missing))
        f_test.update(views(test, lateral_sel, args.every, missing))
        del train
        if cache is not None:
            data = {}
            if cache.exists():
                with np.load(cache) as z:
                    data = {k: z[k] for k in z.files}
            data.update(test=test, y_train=y_train, **{f"train_{n}": v for n, v in f_train.items()},
                        **{f"test_{n}": v for n, v in f_test.items()})
            np.savez(cache, **data)
    for n, (a, b) in JOINED.items():
        if n in names:
            f_train[n] = np.concatenate([f_train[a], f_train[b]], 1)
            f_test[n] = np.concatenate([f_test[a], f_test[b]], 1)
    f_train, f_test = {n: f_train[n] for n in names}, {n: f_test[n] for n in names}
    floor = float(vertex_error_mm(space.to_vertices(space.project(test)), test).mean())
    mean_body = float(vertex_error_mm(space.mean, test).mean())
    penalties = [float(p) for p in args.penalties.split(",")]
    fit, val = slice(0, args.train - args.val), slice(args.train - args.val, args.train)
    report = {"train": args.train, "val": args.val, "test": args.test, "every": args.every, "seed": args.seed,
              "pose_jitter_deg": SpaceConfig().pose_jitter_deg, "pca_floor_mm": round(floor, 3),
              "mean_body_mm": round(mean_body, 3), "views": {}}
    val_v = space.to_vertices(y_train[val])  # the validation bodies' projections

    def per_part(err: np.ndarray) -> dict[str, float]:
        return {p: round(float(err[:, space.parts == i].mean()), 2) for i, p in enumerate(space.part_names)}

    for name, x in f_train.items():
        keep = x[fit].std(0) > 1e-6  # a column constant on the fitted bodies (a part never on that row) says nothing
        x, x_test = x[:, keep], f_test[name][:, keep]
        ridge = Ridge(x[fit], y_train[fit])
        fitted = ridge.weights(penalties)
        scores = {p: float(vertex_error_mm(space.to_vertices(ridge.predict(w, x[val])), val_v).mean())
                  for p, w in fitted.items()}
        best = min(scores, key=scores.get)
        w_fit = fitted[best]  # fitted without the validation bodies: the MLP's start
        ridge.add(x[val], y_train[val])
        w = ridge.weights([best])[best]
        err = vertex_error_mm(space.to_vertices(ridge.predict(w, x_test)), test)
        report["views"][name] = {"features": int(keep.sum()), "penalty": best,
                                 "val_mm_by_penalty": {str(p): round(s, 3) for p, s in scores.items()},
                                 "mean_vertex_error_mm": round(float(err.mean()), 3),
                                 "median_mm": round(float(np.median(err.mean(1))), 3), "per_part_mm": per_part(err)}
        if name in OUTLINE_VIEWS and args.mlp_epochs:
            predict_fn, val_mm, ridge_val_mm = mlp_fit(x, y_train, ridge.predict(w_fit, x), fit, val, space, val_v,
                                                       args.mlp_epochs)
            base_test = ridge.predict(w_fit, x_test)
            err = vertex_error_mm(space.to_vertices(predict_fn(x_test, base_test)), test)
            base_err = vertex_error_mm(space.to_vertices(base_test), test)
            report["views"][name]["ridge_plus_mlp"] = {
                "val_mm": round(val_mm, 3), "ridge_val_mm": round(ridge_val_mm, 3),
                "its_ridge_alone_mm": round(float(base_err.mean()), 3),
                "mean_vertex_error_mm": round(float(err.mean()), 3),
                "per_part_mm": per_part(err)}
        print(name, report["views"][name], file=sys.stderr, flush=True)
    report["seconds"] = round(time.time() - t0, 1)
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
