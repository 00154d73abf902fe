"""Stage ``evaluate``: the paper's metrics for the three nets, on clean and differently-made masks.

``python -m training evaluate [--weights=resources/weights]`` writes ``runs/eval/``:
``report.json`` (every number), ``tables.md`` (the model card's tables) and the
figures ``error_hist.png`` (paper Fig. "error"), ``heatmap_<net>.png`` (mean
per-vertex error on the mean body) into ``docs/figures/``.

Metrics (DESIGN.md), in mm for a body scaled to 1.70 m: RMSE_I = max vertex
error, RMSE_II = mean vertex error (Euclidean per vertex), PSNR = 20 log10(MAX_Z)
- 10 log10(RMSE_II^2) with MAX_Z = 1700 mm. Always beside them: the PCA floor
(projection of the true body onto the basis), the mean body, and a
nearest-neighbour baseline (the training body whose masks overlap best).

Mask routes: ``clean`` (the stored renders, app path), ``other_renderer``
(OpenCV's per-triangle polygon fill at another resolution and framing, real-world
bodies only), ``hand_drawn`` (strong perturbations: wobble, gaps, specks, holes,
low resolution, another threshold).
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from tqdm import tqdm

from shapemask_studio.core.body_space import MM_PER_UNIT, BodySpace
from shapemask_studio.core.errors import ShapeMaskError
from shapemask_studio.core.inference import Predictor
from shapemask_studio.core.masks import frame_mask, lateral_faces
from training.config import REPO, git_commit, write_run_record
from training.dataset import MaskDataset, lateral_layout_of
from training.perturb import HAND_DRAWN, make_input, network_input

MAX_Z_MM = 1700.0


@dataclass(frozen=True)
class EvalConfig:
    weights: str = "resources/weights"
    data: str = "data/dataset"
    population: str = "data/space/population.npz"
    out_dir: str = "runs/eval"
    figures_dir: str = "docs/figures"
    synthetic_limit: int = 2000  # a seeded random sample of the synthetic test split (every scheme at its share)
    realworld_limit: int = 0  # 0 = all real-world bodies
    other_renderer: bool = True
    nn_baseline: bool = True
    threads: int = 2
    seed: int = 123


def render_other(vertices: np.ndarray, faces: np.ndarray, view: str, body_rows: int, shift: float) -> np.ndarray:
    """An independent rasterizer: OpenCV's per-triangle fill (8 bits of sub-pixel precision)."""
    p = vertices[:, [0, 2]] if view == "front" else vertices[:, [1, 2]]
    z0, z1 = p[:, 1].min(), p[:, 1].max()
    ppu = body_rows / (z1 - z0)
    xy = np.stack([(p[:, 0] - p[:, 0].min()) * ppu + 10 + shift, (z1 - p[:, 1]) * ppu + 10 + shift], 1)
    h = body_rows + 21
    w = int(xy[:, 0].max()) + 11
    img = np.zeros((h, w), np.uint8)
    pts = np.round(xy * 256).astype(np.int32)[faces]
    for tri in pts:
        cv2.fillConvexPoly(img, tri, 1, lineType=cv2.LINE_8, shift=8)
    if view == "lateral":
        from shapemask_studio.core.masks import fill_enclosed

        return fill_enclosed(img.astype(bool))
    return img.astype(bool)


def metrics(pred_v: np.ndarray, true_v: np.ndarray) -> dict[str, np.ndarray]:
    """(B, N, 3) normalized -> per-body RMSE_I, RMSE_II (mm) and PSNR (dB)."""
    err = np.linalg.norm(pred_v - true_v, axis=-1) * MM_PER_UNIT
    mean = err.mean(axis=1)
    return {"rmse_i": err.max(axis=1), "rmse_ii": mean, "psnr": 20 * np.log10(MAX_Z_MM) - 10 * np.log10(mean ** 2),
            "per_vertex": err}


def summarize(m: dict[str, np.ndarray]) -> dict:
    out = {}
    for k in ("rmse_i", "rmse_ii", "psnr"):
        v = m[k]
        out[k] = {"mean": float(v.mean()), "median": float(np.median(v)), "p95": float(np.percentile(v, 95))}
    return out


def _predict_all(p: Predictor, fronts: np.ndarray, laterals: np.ndarray) -> dict[str, np.ndarray]:
    out = {}
    for net in ("frontal", "lateral", "joint"):
        cs = []
        for s in range(0, len(fronts), 256):
            c, _ = p.predict_inputs(fronts[s:s + 256] if net != "lateral" else None,
                                    laterals[s:s + 256] if net != "frontal" else None, net)
            cs.append(c)
        out[net] = np.concatenate(cs)
    return out


def run(cfg: EvalConfig) -> dict:
    torch.set_num_threads(cfg.threads)
    out_dir = REPO / cfg.out_dir
    fig_dir = REPO / cfg.figures_dir
    if not (REPO / cfg.data / "manifest.json").is_file():
        raise ShapeMaskError(f"--data {cfg.data}: no rendered dataset there (no manifest.json); run "
                             "`python -m training render` or name the dataset's folder")
    p = Predictor.load(REPO / cfg.weights)
    data_layout = lateral_layout_of(REPO / cfg.data)
    if data_layout != p.lateral_layout:
        raise SystemExit(f"{cfg.weights} read lateral masks of the {p.lateral_layout!r} layout, {cfg.data} holds the "
                         f"{data_layout!r} layout: evaluate on a dataset rendered the same way")
    fig_dir.mkdir(parents=True, exist_ok=True)
    write_run_record(out_dir, "evaluate", cfg)  # (after the checks: a run refused leaves the last record)
    space = p.space
    rng = np.random.default_rng(cfg.seed)
    pop = np.load(REPO / cfg.population)
    # what evaluated them (the report ships beside the weights: resources/eval_report.json)
    report: dict = {"weights": p.info, "evaluation": {"commit": git_commit(), "config": asdict(cfg),
                                                      "date": time.strftime("%Y-%m-%d", time.gmtime())},
                    "splits": {}}
    t_start = time.time()
    per_vertex_for_heatmap = {}
    for split, name in ((2, "realworld"), (1, "synthetic_test")):
        if split == 2:  # the real-world bodies are in population order: the first N
            ds = MaskDataset(REPO / cfg.data, split, sigma=space.sigma, limit=cfg.realworld_limit)
        else:  # the synthetic split is grouped by scheme: a random sample keeps every scheme's share
            ds = MaskDataset(REPO / cfg.data, split, sigma=space.sigma)
            if cfg.synthetic_limit and len(ds) > cfg.synthetic_limit:
                ds.take(np.sort(np.random.default_rng(cfg.seed).choice(len(ds), cfg.synthetic_limit, replace=False)))
        if len(ds) == 0:
            continue
        schemes = ds.scheme[ds.index]
        coeffs_true = ds.coeffs[ds.index]
        if split == 2:
            true_v = pop["realworld_vertices"][: len(ds)]
        else:
            true_v = space.to_vertices(coeffs_true)
        floor_v = space.to_vertices(space.project(true_v))
        routes: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        clean_f, clean_l, hand_f, hand_l = [], [], [], []
        for i in tqdm(range(len(ds)), desc=f"{name} masks"):
            mf, ml = ds.mask(i, "front"), ds.mask(i, "lateral")
            clean_f.append(network_input(mf, "front"))
            clean_l.append(network_input(ml, "lateral"))
            hand_f.append(make_input(mf, "front", rng, HAND_DRAWN))
            hand_l.append(make_input(ml, "lateral", rng, HAND_DRAWN))
        routes["clean"] = (np.stack(clean_f), np.stack(clean_l))
        routes["hand_drawn"] = (np.stack(hand_f), np.stack(hand_l))
        if split == 2 and cfg.other_renderer:
            lf = lateral_faces(space.faces, space.parts, space.part_names, p.lateral_layout)
            of, ol = [], []
            for i in tqdm(range(len(ds)), desc="other renderer"):
                rows = int(rng.integers(150, 400))
                shift = float(rng.uniform(0, 1))
                of.append(network_input(render_other(true_v[i], space.faces, "front", rows, shift), "front"))
                ol.append(network_input(render_other(true_v[i], lf, "lateral", rows, shift), "lateral"))
            routes["other_renderer"] = (np.stack(of), np.stack(ol))
        res = {"n_bodies": len(ds),
               "pca_floor": summarize(metrics(floor_v, true_v)),
               "mean_body": summarize(metrics(np.broadcast_to(space.mean, true_v.shape), true_v)),
               "routes": {}}
        if cfg.nn_baseline:
            res["nearest_neighbour"] = summarize(metrics(_nearest_neighbour(cfg, space, *routes["clean"]), true_v))
        for route, (fr, la) in routes.items():
            preds = _predict_all(p, fr, la)
            res["routes"][route] = {}
            for net, c in preds.items():
                m = metrics(space.to_vertices(c), true_v)
                s = summarize(m)
                s["per_region_mm"] = {n: float(m["per_vertex"][:, space.parts == k].mean())
                                      for k, n in enumerate(space.part_names)}
                if split == 1:
                    s["per_scheme_mm"] = {n: float(m["rmse_ii"][schemes == k].mean())
                                          for k, n in enumerate(ds.scheme_names) if np.any(schemes == k)}
                res["routes"][route][net] = s
                if route == "clean" and split == 2:
                    per_vertex_for_heatmap[net] = m["per_vertex"].mean(axis=0)
                    res.setdefault("_hist", {})[net] = {k: m[k].tolist() for k in ("rmse_i", "rmse_ii", "psnr")}
        report["splits"][name] = res
    report["seconds"] = round(time.time() - t_start, 1)
    hist = {k: v.pop("_hist", None) for k, v in report["splits"].items()}
    if hist.get("realworld"):
        plot_histograms(hist["realworld"], fig_dir / "error_hist.png")
    for net, pv in per_vertex_for_heatmap.items():
        plot_heatmap(space, pv, fig_dir / f"heatmap_{net}.png", f"{net}: mean per-vertex error (mm), real-world")
    (out_dir / "report.json").write_text(json.dumps(report, indent=2))
    (out_dir / "tables.md").write_text(tables_md(report))
    print(tables_md(report))
    return report


def _nearest_neighbour(cfg: EvalConfig, space: BodySpace, fronts: np.ndarray, laterals: np.ndarray) -> np.ndarray:
    """Vertices of the training body whose (64 px) masks overlap the query's best (soft IoU)."""
    train = MaskDataset(REPO / cfg.data, 0, sigma=space.sigma)
    small = lambda m: cv2.resize(m.astype(np.float32), (64, 64), interpolation=cv2.INTER_AREA).ravel()
    db = np.empty((len(train), 2 * 4096), np.float32)
    for i in tqdm(range(len(train)), desc="NN database"):
        db[i, :4096] = small(frame_mask(train.mask(i, "front"), 128) > 0.5)
        db[i, 4096:] = small(frame_mask(train.mask(i, "lateral"), 128) > 0.5)
    q = np.stack([np.concatenate([small(f > 0.5), small(l > 0.5)]) for f, l in zip(fronts, laterals)])
    db_sum = db.sum(axis=1)
    best = np.empty(len(q), np.int64)
    for s in range(0, len(q), 128):
        inter = q[s:s + 128] @ db.T
        union = q[s:s + 128].sum(axis=1, keepdims=True) + db_sum[None] - inter
        best[s:s + 128] = np.argmax(inter / union, axis=1)
    return space.to_vertices(train.coeffs[train.index[best]])


def plot_histograms(hist: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    nets = ("frontal", "lateral", "joint")
    fig, axes = plt.subplots(2, 3, figsize=(13, 6.5))
    for j, net in enumerate(nets):
        h = hist[net]
        ax = axes[0, j]
        ax.hist(h["rmse_ii"], bins=40, alpha=0.7, label="RMSE_II (mean)")
        ax.hist(h["rmse_i"], bins=40, alpha=0.5, label="RMSE_I (max)")
        ax.set_title(f"{net}: vertex error, mm at 1.70 m")
        ax.set_xlabel("mm")
        ax.legend()
        axes[1, j].hist(h["psnr"], bins=40, color="tab:green")
        axes[1, j].set_title(f"{net}: PSNR (dB)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def plot_heatmap(space: BodySpace, per_vertex_mm: np.ndarray, path: Path, title: str) -> None:
    """Front and side views of the mean body, triangles coloured by mean vertex error."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import PolyCollection

    v, f = space.mean, space.faces
    face_err = per_vertex_mm[f].mean(axis=1)
    vmax = float(np.percentile(per_vertex_mm, 99))
    fig, axes = plt.subplots(1, 2, figsize=(8, 7))
    for ax, (h, depth, sign) in zip(axes, ((0, 1, 1), (1, 0, -1))):
        # Painter's algorithm: far triangles first (front view looks along +Y, side along -X).
        d = v[f, depth].mean(axis=1) * sign
        order = np.argsort(-d)
        polys = np.stack([v[f][:, :, h], v[f][:, :, 2]], axis=-1)[order]
        pc = PolyCollection(polys, array=face_err[order], cmap="inferno", clim=(0, vmax), edgecolors="none")
        ax.add_collection(pc)
        ax.set_xlim(v[:, h].min() - 0.05, v[:, h].max() + 0.05)
        ax.set_ylim(-1.05, 1.05)
        ax.set_aspect("equal")
        ax.axis("off")
    fig.colorbar(pc, ax=axes, label="mm", shrink=0.7)
    fig.suptitle(title)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def tables_md(report: dict) -> str:
    lines = []
    for split, res in report["splits"].items():
        lines.append(f"\n**{split}** ({res['n_bodies']} bodies), mm at 1.70 m; PSNR in dB\n")
        lines.append("| route | net | RMSE_II mean | median | p95 | RMSE_I mean | PSNR mean |")
        lines.append("|---|---|---|---|---|---|---|")
        for label in ("pca_floor", "mean_body", "nearest_neighbour"):
            if label in res:
                s = res[label]
                lines.append(f"| - | {label} | {s['rmse_ii']['mean']:.2f} | {s['rmse_ii']['median']:.2f} | "
                             f"{s['rmse_ii']['p95']:.2f} | {s['rmse_i']['mean']:.1f} | {s['psnr']['mean']:.1f} |")
        for route, nets in res["routes"].items():
            for net, s in nets.items():
                lines.append(f"| {route} | {net} | {s['rmse_ii']['mean']:.2f} | {s['rmse_ii']['median']:.2f} | "
                             f"{s['rmse_ii']['p95']:.2f} | {s['rmse_i']['mean']:.1f} | {s['psnr']['mean']:.1f} |")
        clean = res["routes"].get("clean", {}).get("joint")
        if clean:
            lines.append("\nPer region, joint net, clean masks (mean vertex error, mm): "
                         + ", ".join(f"{k} {v:.2f}" for k, v in clean["per_region_mm"].items()))
        if clean and "per_scheme_mm" in clean:
            lines.append("\nPer scheme, joint net, clean masks (mean vertex error, mm): "
                         + ", ".join(f"{k} {v:.2f}" for k, v in clean["per_scheme_mm"].items()))
    return "\n".join(lines) + "\n"
