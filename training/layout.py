"""Stage ``layout``: the reader that tells a lateral mask's layout (``core.layout.LayoutReader``).

``python -m training layout`` renders bodies of the training split in both lateral layouts
(``core.masks.LATERAL_LAYOUTS``), each with a real body's detail added as the render stage adds it
(``--detail``), each mask clean, through the training perturbations or through the
evaluation's hand-drawn-like route (a third each, drawn at random), makes them network inputs by the
app's path, and fits a logistic regression over their 4x4-cell coverage. It is scored the same way on
the real-world bodies (their exact meshes) and written to ``resources/weights/layout.npz``, with its
manifest entry. About 4 minutes on two cores.
"""

from __future__ import annotations

import json
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass

import numpy as np
import torch

from shapemask_studio.core.body_space import BodySpace
from shapemask_studio.core.errors import ShapeMaskError
from shapemask_studio.core.layout import LayoutReader, layout_features
from shapemask_studio.core.masks import MaskRenderer
from training.config import REPO, git_commit, repo_relative
from training.perturb import HAND_DRAWN, PerturbConfig, network_input, perturb_mask
from training.space import detail_bank

#: the layouts the reader tells apart: (negative, positive)
LAYOUTS = ("whole", "paper")


@dataclass(frozen=True)
class LayoutConfig:
    data: str = "data/dataset"  # its meta.npz: the training split's coefficients
    population: str = "data/space/population.npz"  # the real-world bodies' exact meshes (the test)
    # what the 50 components leave out of a real body, added to each training body as the render stage adds
    # it (a random base body's): "auto" = detail.npz beside the population file where it is there; "" = none
    detail: str = "auto"
    out: str = "resources/weights/layout.npz"
    bodies: int = 6000  # training bodies, each rendered in both layouts
    test: int = 500  # real-world bodies to score it on, both layouts
    ridge: float = 1e-3  # L2 penalty on the standardized weights
    threads: int = 2
    seed: int = 0


def _inputs(space: BodySpace, bodies, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Features and labels (1 = the second layout) of the bodies' lateral masks in both layouts."""
    renderers = [MaskRenderer(space.faces, space.parts, lateral_layout=lay) for lay in LAYOUTS]
    routes = (None, PerturbConfig(), HAND_DRAWN)
    rng = np.random.default_rng(seed)
    x, y = [], []
    for v in bodies:
        for label, renderer in enumerate(renderers):
            mask = renderer.view(v, "lateral")
            route = routes[rng.integers(len(routes))]
            try:
                framed = network_input(mask if route is None else perturb_mask(mask, rng, route), "lateral")
            except ShapeMaskError:  # a perturbation that broke the body (rare): the clean mask
                framed = network_input(mask, "lateral")
            x.append(layout_features(framed))
            y.append(label)
    return np.asarray(x, np.float32), np.asarray(y, np.float32)


def _inputs_parallel(space, bodies: list, seed: int, threads: int):
    """:func:`_inputs` over ``threads`` threads (the rasterizer and OpenCV release the GIL)."""
    chunks = [c for c in np.array_split(np.arange(len(bodies)), max(1, threads)) if len(c)]
    with ThreadPoolExecutor(len(chunks)) as pool:
        parts = list(pool.map(lambda ic: _inputs(space, [bodies[i] for i in ic[1]], seed + ic[0]),
                              enumerate(chunks)))
    return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])


def fit(x: np.ndarray, y: np.ndarray, ridge: float) -> LayoutReader:
    """A logistic regression over standardized features (L-BFGS, to convergence)."""
    shift, scale = x.mean(axis=0), x.std(axis=0) + 1e-3
    a, t = torch.from_numpy((x - shift) / scale), torch.from_numpy(y)
    w = torch.zeros(a.shape[1], dtype=torch.float32, requires_grad=True)
    b = torch.zeros(1, dtype=torch.float32, requires_grad=True)
    opt = torch.optim.LBFGS([w, b], max_iter=500, tolerance_grad=1e-6, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = torch.nn.functional.binary_cross_entropy_with_logits(a @ w + b, t) + ridge * (w ** 2).sum()
        loss.backward()
        return loss

    opt.step(closure)
    return LayoutReader(LAYOUTS, w.detach().numpy().copy(), float(b.item()), shift.astype(np.float32),
                        scale.astype(np.float32))


def accuracy(reader: LayoutReader, x: np.ndarray, y: np.ndarray) -> dict:
    """Share of masks read as their own layout, overall and per layout."""
    z = (x - reader.shift) / reader.scale
    said = (z @ reader.weights + reader.bias) > 0
    return {"all": float((said == (y > 0.5)).mean()),
            **{lay: float((said[y == k] == bool(k)).mean()) for k, lay in enumerate(reader.layouts)}}


def _detail_path(cfg: LayoutConfig):
    """The detail bank to add (``detail_bank``, as the render stage finds it), or None."""
    if not cfg.detail:
        return None
    path = detail_bank(cfg.population, cfg.detail)
    if path.exists():
        return path
    if cfg.detail == "auto":
        return None
    raise SystemExit(f"--detail: no file {cfg.detail}")


def run(cfg: LayoutConfig) -> None:
    from training.manifest import record_artefact

    torch.set_num_threads(cfg.threads)
    t0 = time.time()
    commit = git_commit()  # (before the reader is written: the manifest's commit is the code's, not dirty by it)
    space = BodySpace.load()
    meta_path = REPO / cfg.data / "meta.npz"
    meta = np.load(meta_path) if meta_path.exists() else {"split": np.zeros(0, np.int8)}
    train = np.flatnonzero(meta["split"] == 0)
    if len(train) == 0:
        raise SystemExit(f"{cfg.data} has no training bodies: run `python -m training render` first")
    pick = np.sort(np.random.default_rng(cfg.seed).choice(train, min(cfg.bodies, len(train)), replace=False))
    bodies = [space.to_vertices(meta["coeffs"][i].astype(np.float64)) for i in pick]
    detail = _detail_path(cfg)
    if detail is not None:
        residual = np.load(detail)["residual"]
        rows = np.random.default_rng(cfg.seed + 1).integers(0, len(residual), len(bodies))
        bodies = [v + residual[r].astype(np.float64) for v, r in zip(bodies, rows)]
    x, y = _inputs_parallel(space, bodies, cfg.seed, cfg.threads)
    reader = fit(x, y, cfg.ridge)
    report = {"train": accuracy(reader, x, y), "n_train_bodies": len(bodies),
              "detail": None if detail is None else repo_relative(detail)}
    pop_path = REPO / cfg.population
    if cfg.test and pop_path.exists():
        test = list(np.load(pop_path)["realworld_vertices"][: cfg.test].astype(np.float64))
        xt, yt = _inputs_parallel(space, test, cfg.seed + 100, cfg.threads)
        report.update(test=accuracy(reader, xt, yt), n_test_bodies=len(test))
    report["minutes"] = round((time.time() - t0) / 60, 2)
    out = REPO / cfg.out
    out.parent.mkdir(parents=True, exist_ok=True)
    reader.save(out, report=np.array(json.dumps(report)))
    print(json.dumps(report, indent=2))
    resources = REPO / "resources"
    if out.resolve().is_relative_to(resources.resolve()):
        record_artefact(resources, str(out.resolve().relative_to(resources.resolve())), "layout", asdict(cfg),
                        {"accuracy": report}, commit=commit)
