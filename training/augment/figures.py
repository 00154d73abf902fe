"""Figures of an augment run: gallery, ratio histogram, per-scheme statistics.

``python -m training.augment.figures [--run_dir=data/augment] [--out_dir=docs/figures]``
reads a finished run (``bodies.npz``, ``extras.npz``, ``report.json``) and writes

- ``augment_gallery.png``: rows of bodies of each scheme (paper, Fig. "dataaug"),
  rendered off-screen with PyVista; if no off-screen OpenGL is available, the
  bodies' frontal masks instead (the function says which it used);
- ``ratio_hist.png``: the legs/torso and arms/torso ratios of the base bodies
  with their Gaussian fit and the segment-and-merge levels (paper, Fig. "ratio");
- ``augment_stats.png``: per-scheme ratio, hip width and coefficient spread, and
  the GAN's convergence.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from shapemask_studio.core.body_space import BodySpace

COLORS = {"base": "#4c72b0", "interp": "#55a868", "gauss": "#8fbc8f", "segmerge": "#dd8452",
          "gan": "#c44e52", "anny": "#8172b2", "realworld": "#7f7f7f"}


def _load(run_dir: Path) -> tuple[dict, dict, dict]:
    with np.load(run_dir / "bodies.npz") as z:
        bodies = {k: z[k] for k in z.files}
    with np.load(run_dir / "extras.npz") as z:
        extras = {k: z[k] for k in z.files}
    return bodies, extras, json.loads((run_dir / "report.json").read_text())


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def gallery_rows(bodies: dict, extras: dict, n_per_row: int = 6,
                 seed: int = 0) -> list[tuple[str, list[int], list[str]]]:
    """Which bodies the gallery shows: ``(row label, body rows, captions)`` per row."""
    rng = np.random.default_rng(seed)
    names = [str(s) for s in bodies["scheme_names"]]
    scheme, split = bodies["scheme"], bodies["split"]

    def pick(name: str, n: int) -> list[int]:
        rows = np.flatnonzero((scheme == names.index(name)) & (split == 0))
        return sorted(rng.choice(rows, size=min(n, len(rows)), replace=False).tolist())

    half = n_per_row // 2
    interp, gauss = pick("interp", half), pick("gauss", n_per_row - half)
    out = [("base", pick("base", n_per_row), [""] * n_per_row),
           ("interp / gauss", interp + gauss, ["interp"] * len(interp) + ["gauss"] * len(gauss))]
    # Segment-and-merge: one k = 50 body per legs level, shortest legs first.
    sm_rows = np.flatnonzero(scheme == names.index("segmerge"))
    level, sub_k = extras["segmerge_level"][:, 0], extras["segmerge_subspace_k"]
    chosen, caps = [], []
    for lv in np.unique(level):
        cand = sm_rows[(level == lv) & (sub_k == sub_k.max())]
        if len(cand):
            chosen.append(int(rng.choice(cand)))
            caps.append(f"legs {lv:+g}s")
    if len(chosen) < n_per_row:  # fill with projections into the smaller subspaces
        rest = np.setdiff1d(sm_rows, chosen)
        extra = rng.choice(rest, size=min(n_per_row - len(chosen), len(rest)), replace=False).tolist()
        chosen += extra
        caps += [f"k={sub_k[np.searchsorted(sm_rows, e)]}" for e in extra]
    out.append(("segmerge", chosen[:n_per_row], caps[:n_per_row]))
    out.append(("gan", pick("gan", n_per_row), [""] * n_per_row))
    if "anny" in names and np.any(scheme == names.index("anny")):
        out.append(("anny", pick("anny", n_per_row), [""] * n_per_row))
    return out


def render_gallery(space: BodySpace, bodies: dict, extras: dict, path: Path, n_per_row: int = 6) -> str:
    """Write the gallery; returns ``"pyvista"`` or ``"masks"`` (the fallback used)."""
    rows = gallery_rows(bodies, extras, n_per_row)
    try:
        _gallery_pyvista(space, bodies, rows, path, n_per_row)
        return "pyvista"
    except Exception as exc:  # no off-screen OpenGL here: masks are still a faithful picture
        print(f"pyvista off-screen rendering failed ({exc}); drawing frontal masks instead", file=sys.stderr)
        _gallery_masks(space, bodies, rows, path, n_per_row)
        return "masks"


def _gallery_pyvista(space: BodySpace, bodies: dict, rows, path: Path, n_per_row: int) -> None:
    import pyvista as pv

    pv.OFF_SCREEN = True
    faces = np.hstack([np.full((len(space.faces), 1), 3), space.faces]).astype(np.int64).ravel()
    plotter = pv.Plotter(off_screen=True, shape=(len(rows), n_per_row), window_size=(280 * n_per_row, 440 * len(rows)),
                         border=False)
    try:
        for r, (label, idx, caps) in enumerate(rows):
            verts = space.to_vertices(bodies["coeffs"][idx])
            for c in range(n_per_row):
                plotter.subplot(r, c)
                plotter.set_background("white")
                if c >= len(idx):
                    continue
                scheme = caps[c] if caps[c] in COLORS else label
                mesh = pv.PolyData(verts[c].astype(np.float64), faces)
                plotter.add_mesh(mesh, color=COLORS.get(scheme, "#999999"), smooth_shading=True,
                                 specular=0.2, ambient=0.15)
                # Row name in the first column; per-body captions (scheme, level) where they differ.
                text = "\n".join(([label] if c == 0 else []) + ([caps[c]] if caps[c] else []))
                if text:
                    plotter.add_text(text, position="upper_left", font_size=9, color="black")
                # Three-quarter view from the front (the body faces -Y), Z up.
                plotter.camera_position = [(1.6, -4.2, 0.4), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0)]
                plotter.camera.parallel_projection = True
                plotter.camera.parallel_scale = 1.08
        img = plotter.screenshot(return_img=True)
    finally:
        plotter.close()
    if img is None or img.std() < 1.0:
        raise RuntimeError("the off-screen render came back blank")
    plt = _plt()
    plt.imsave(path, img)


def _gallery_masks(space: BodySpace, bodies: dict, rows, path: Path, n_per_row: int) -> None:
    from shapemask_studio.core.masks import MaskRenderer

    plt = _plt()
    renderer = MaskRenderer(space.faces, space.parts, space.part_names)
    fig, axes = plt.subplots(len(rows), 2 * n_per_row, figsize=(2 * n_per_row * 0.9, len(rows) * 1.9))
    for r, (label, idx, caps) in enumerate(rows):
        verts = space.to_vertices(bodies["coeffs"][idx])
        for c in range(n_per_row):
            for j in range(2):
                ax = axes[r, 2 * c + j]
                ax.axis("off")
                if c < len(idx):
                    ax.imshow(renderer.masks(verts[c])[j], cmap="gray_r", vmin=0, vmax=1)
            if c < len(idx):
                axes[r, 2 * c].set_title(caps[c] or (label if c == 0 else ""), fontsize=7, loc="left")
    fig.suptitle("augmented bodies (frontal | lateral masks)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_ratio_hist(extras: dict, report: dict, path: Path) -> None:
    """Ratio distributions (paper, Fig. "ratio") and where segment-and-merge put its bodies.

    Top: the base bodies' legs/torso and arms/torso ratios with their Gaussian
    fit and the merge levels. Bottom: the kept segment-and-merge bodies, on the
    merged mesh and after projection into each subspace.
    """
    plt = _plt()
    base = extras["base_ratio"]
    mu, cov = extras["ratio_mean"], extras["ratio_cov"]
    sd = np.sqrt(np.diag(cov))
    levels = np.unique(extras["segmerge_level"][:, 0])
    sub_k = extras["segmerge_subspace_k"]
    fig, axes = plt.subplots(2, 2, figsize=(11, 7))
    for j, name in enumerate(("legs/torso", "arms/torso")):
        ax = axes[0, j]
        x = base[:, j]
        ax.hist(x, bins=50, density=True, color=COLORS["base"], alpha=0.6, label=f"donor base bodies (n={len(x)})")
        grid = np.linspace(mu[j] - 4.5 * sd[j], mu[j] + 4.5 * sd[j], 300)
        ax.plot(grid, np.exp(-0.5 * ((grid - mu[j]) / sd[j]) ** 2) / (sd[j] * np.sqrt(2 * np.pi)), "k-", lw=1.5,
                label=f"Gaussian fit: mu = {mu[j]:.3f}, s = {sd[j]:.3f}")
        if j == 0:
            for lv in levels:
                ax.axvline(mu[j] + lv * sd[j], color=COLORS["segmerge"], ls="--", lw=0.9)
            ax.set_title("legs/torso; dashed: merge levels mu + {-3, -1.5, 0, 1.5, 3} s", fontsize=9)
        else:
            ax.set_title("arms/torso (merge levels taken given legs/torso)", fontsize=9)
        ax.set_xlabel(f"{name} length ratio")
        ax.set_ylabel("density")
        ax.legend(fontsize=7, loc="upper right")

        ax = axes[1, j]
        lo, hi = mu[j] - 4.5 * sd[j], mu[j] + 4.5 * sd[j]
        bins = np.linspace(lo, hi, 90)
        ax.hist(extras["segmerge_merged_ratio"][sub_k == sub_k.max(), j], bins=bins, histtype="step", lw=1.4,
                color="k", label="merged mesh")
        shades = plt.cm.Oranges(np.linspace(0.9, 0.4, len(np.unique(sub_k))))
        for kk, col in zip(sorted(np.unique(sub_k), reverse=True), shades):
            ax.hist(extras["segmerge_projected_ratio"][sub_k == kk, j], bins=bins, histtype="step", lw=1.1,
                    color=col, label=f"projected, k = {kk} (n={int((sub_k == kk).sum())})")
        ax.set_title("segment-and-merge bodies kept (after the +-4 sigma check)", fontsize=9)
        ax.set_xlabel(f"{name} length ratio")
        ax.set_ylabel("bodies")
        ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def plot_stats(bodies: dict, extras: dict, report: dict, path: Path) -> None:
    """Per-scheme ratio, hip width, coefficient spread; GAN convergence."""
    plt = _plt()
    names = [str(s) for s in bodies["scheme_names"]]
    scheme, coeffs = bodies["scheme"], bodies["coeffs"].astype(np.float64)
    fig, axes = plt.subplots(2, 3, figsize=(14, 7.5))
    measures = (("measure_legs_torso", "legs/torso length ratio"),
                ("measure_arms_torso", "arms/torso length ratio"),
                ("measure_hip_width", "hip width / body height"))
    for ax, (key, label) in zip(axes[0], measures):
        v = extras[key]
        lo, hi = np.percentile(v, [0.2, 99.8])
        bins = np.linspace(lo, hi, 60)
        for i, n in enumerate(names):
            rows = scheme == i
            if rows.any():
                ax.hist(v[rows], bins=bins, density=True, histtype="step", lw=1.4, color=COLORS[n],
                        label=f"{n} ({rows.sum()})")
        ax.set_xlabel(label)
        ax.set_ylabel("density")
    axes[0, 0].legend(fontsize=7)
    axes[0, 0].set_title("stature proxies (synthetic bodies have no metric stature)", fontsize=9)
    z = coeffs / extras["sigma"]  # the body space's sigma, as the check used it
    ax = axes[1, 0]
    for i, n in enumerate(names):
        rows = scheme == i
        if rows.sum() > 1:
            ax.plot(np.arange(z.shape[1]), z[rows].std(axis=0), color=COLORS[n], lw=1.3, label=n)
    ax.axhline(1.0, color="k", lw=0.6, ls=":")
    ax.set_xlabel("component i")
    ax.set_ylabel("std of coeff_i / sigma_i")
    ax.set_title("coefficient spread per component", fontsize=9)
    ax.legend(fontsize=7)
    ax = axes[1, 1]
    for i, n in enumerate(names):
        rows = scheme == i
        if rows.any():
            ax.hist(z[rows].ravel(), bins=np.linspace(-4.2, 4.2, 85), density=True, histtype="step", lw=1.2,
                    color=COLORS[n], label=n)
    ax.set_yscale("log")
    ax.set_xlabel("coeff_i / sigma_i (all components)")
    ax.set_ylabel("density")
    ax.set_title("coefficient values (the check drops |.| > 4)", fontsize=9)
    ax = axes[1, 2]
    step = extras["gan_step"]
    ax.plot(step, extras["gan_m_global"], color=COLORS["gan"], label="M_global")
    ax.plot(step, extras["gan_loss_real"], color="k", lw=0.8, label="L(x)")
    ax.plot(step, extras["gan_loss_fake"], color="0.5", lw=0.8, label="L(G(z))")
    ax.set_xlabel("GAN step")
    ax.set_ylabel("loss (whitened units)")
    ax2 = ax.twinx()
    ax2.plot(step, extras["gan_k_t"], color="#8172b2", lw=0.8, ls="--", label="k_t")
    ax2.set_ylabel("k_t")
    ax.set_title(f"BEGAN convergence: M_global = {report['gan']['m_global_final']:.3f}", fontsize=9)
    lines = ax.get_legend_handles_labels()
    lines2 = ax2.get_legend_handles_labels()
    ax.legend(lines[0] + lines2[0], lines[1] + lines2[1], fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def make_all(run_dir: Path, out_dir: Path, space: BodySpace) -> dict:
    """Write the three figures of ``run_dir`` into ``out_dir``; returns what was drawn how."""
    bodies, extras, report = _load(Path(run_dir))
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    plot_ratio_hist(extras, report, out_dir / "ratio_hist.png")
    plot_stats(bodies, extras, report, out_dir / "augment_stats.png")
    how = render_gallery(space, bodies, extras, out_dir / "augment_gallery.png")
    return {"gallery": how}


@dataclass(frozen=True)
class FiguresConfig:
    run_dir: str = "data/augment"  # a finished augment run
    out_dir: str = "docs/figures"
    body_space: str = "resources/body_space.npz"


def main(argv: list[str] | None = None) -> int:
    from training.config import REPO, parse_overrides

    cfg = parse_overrides(FiguresConfig, list(sys.argv[1:] if argv is None else argv))
    info = make_all(REPO / cfg.run_dir, REPO / cfg.out_dir, BodySpace.load(REPO / cfg.body_space))
    print(json.dumps(info))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
