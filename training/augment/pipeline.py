"""Stage ``augment``: the base bodies, the paper's augmentation schemes ("Data Augmentation"), and fresh anny bodies.

``python -m training augment [--key=value ...]`` reads ``data/space/population.npz``
and ``resources/body_space.npz`` and writes into ``out_dir`` (``data/augment``):

``bodies.npz`` (read by the render stage)

=============  ==============  ==========================================================
key            shape / dtype   meaning
=============  ==============  ==========================================================
coeffs         (M, 50) float32 raw body-space coefficients (not whitened)
scheme         (M,) int8       index into ``scheme_names``
scheme_names   (7,) str        base, interp, gauss, segmerge, gan, anny, realworld
split          (M,) int8       0 train, 1 test (20% of base + synthetic), 2 realworld
base_index     (M,) int32      row of the population for base and realworld bodies, else -1
=============  ==============  ==========================================================

The ``anny`` scheme (beyond the paper, which had no body model to draw from) is
``n_anny`` new bodies from the same anny sampler as the base population (other
seeds), projected onto the body space: more bodies like the real ones than the
4308-body population holds. It needs anny; ``n_anny=0`` switches it off.

The train/test split is seeded and per scheme; the projections of one merged
body (segment-and-merge) share a split. The base bodies' split is drawn first,
and every scheme built from base bodies (the interpolation's k-means centroids,
segment-and-merge's donors and ratio statistics, the GAN's training set) is built
from the *training* base bodies only (and those that failed the check, which are
in neither split): no training body is made from a test base body. (The body
space itself, fitted before, spans every base body.) Until data v8 the schemes
were built from every base body and the split drawn afterwards. Rows are grouped by scheme in
``scheme_names`` order; the real-world bodies
come last, in ``population["realworld_index"]`` order (the render stage renders
their exact vertices, ``population["realworld_vertices"]``, in that order).

``extras.npz``: per-body details the figures use (segment-and-merge levels,
targets, measured ratios and subspace k; the GAN's training history;
the measures of every body). ``report.json``: counts, drops, spreads, ratios,
the GAN's ``M_global`` and timings. ``config.json``: the run record.

Every synthetic and base body is checked (finite, ``|coeff_i| <= 4 sigma_i``
for every i); bodies that fail are dropped and counted, and each synthetic
scheme draws again until it has its count. The real-world bodies are *not*
filtered (they are the real test set; dropping the unusual ones would flatter
every later evaluation): how many lie outside is reported instead. They are
never seen by any scheme.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from shapemask_studio.core.body_space import BodySpace, normalize_vertices
from shapemask_studio.core.errors import ShapeMaskError
from training.augment import gan, interpolation
from training.augment.segment_merge import SegmentMerger, body_measures
from training.config import REPO, write_run_record
from training.space import SpaceConfig, generate_population

SCHEME_NAMES = ("base", "interp", "gauss", "segmerge", "gan", "anny", "realworld")
SPLIT_NAMES = ("train", "test", "realworld")


@dataclass(frozen=True)
class AugmentConfig:
    n_interp: int = 5000  # bodies between k-means centroids (paper: 5k)
    n_clusters: int = 100  # k-means clusters over the base coefficients (paper: 100)
    n_gauss: int = 10000  # bodies drawn from N(0, sigma^2) (paper: 20k; half of them gave way to n_anny)
    n_segmerge: int = 10000  # segment-and-merge bodies, all subspaces together (paper: 10k)
    n_gan: int = 15000  # GAN bodies (paper: 15k)
    # fresh anny bodies, projected (beyond the paper; 0 = off, as the paper). For the same number of training
    # steps, the real-world JointMaskNet error: 15k (v5) 9.78 mm, 60k (v6) 8.76, 100k (v7) 8.49.
    n_anny: int = 100000
    anny_batch: int = 2048  # anny bodies generated at a time (~340 MB of vertices)
    max_abs_sigma: float = 4.0  # a body with any |coeff_i| > max_abs_sigma * sigma_i is dropped
    test_fraction: float = 0.2  # of each scheme's base/synthetic bodies, seeded
    max_rounds: int = 8  # draws per scheme to replace dropped bodies before giving up
    # segment-and-merge
    segmerge_levels: tuple[float, ...] = (-3.0, -1.5, 0.0, 1.5, 3.0)  # ratio targets, in stds (paper)
    segmerge_subspaces: tuple[int, ...] = (50, 30, 15, 5)  # projections of each merged body (paper)
    segmerge_part_components: int = 30  # part-model components a donor's part is rebuilt from
    segmerge_seam_band: float = 0.12  # normalized units (~100 mm) over which a seam is fitted
    segmerge_smooth_band: float = 0.04  # normalized units (~35 mm) each side of a seam smoothed
    segmerge_smooth_iters: int = 10  # Laplacian iterations over that band
    segmerge_arms_given_legs: bool = True  # arms' level on the arms|legs ratio distribution
    segmerge_batch: int = 256  # merged bodies per batch (~40 MB each copy)
    # GAN (BEGAN)
    gan_latent_dim: int = 30  # paper: 30-dim uniform input
    gan_hidden: int = 256  # MLP width
    gan_code_dim: int = 40  # discriminator auto-encoder bottleneck (see gan.BeganParams)
    gan_steps: int = 4000  # ~1-2 min on one CPU core
    gan_batch: int = 256
    gan_lr: float = 2e-4
    gan_gamma: float = 0.9  # BEGAN diversity ratio (higher: more diverse, less realistic)
    gan_lambda_k: float = 0.01  # k_t learning rate
    torch_threads: int = 1  # for the GAN: small MLPs gain nothing from more
    seed: int = 0
    population: str = "data/space/population.npz"
    body_space: str = "resources/body_space.npz"
    out_dir: str = "data/augment"
    figures_dir: str = ""  # e.g. docs/figures; empty: no figures (see training.augment.figures)

    def __post_init__(self):
        # --key=value gives tuples of strings; store numbers so config.json is typed.
        object.__setattr__(self, "segmerge_levels", tuple(float(v) for v in self.segmerge_levels))
        object.__setattr__(self, "segmerge_subspaces", tuple(int(v) for v in self.segmerge_subspaces))

    def gan_params(self) -> gan.BeganParams:
        return gan.BeganParams(latent_dim=self.gan_latent_dim, hidden=self.gan_hidden, code_dim=self.gan_code_dim,
                               steps=self.gan_steps, batch=self.gan_batch, lr=self.gan_lr, gamma=self.gan_gamma,
                               lambda_k=self.gan_lambda_k, seed=self.seed, threads=self.torch_threads,
                               log_every=max(1, min(50, self.gan_steps // 20)))


def _path(p: str) -> Path:
    return REPO / p  # an absolute p stays as it is


# ------------------------------------------------------------------ checks
def check_bodies(coeffs: np.ndarray, sigma: np.ndarray, max_abs_sigma: float) -> tuple[np.ndarray, dict]:
    """Which bodies pass: finite, and within ``max_abs_sigma`` sigmas on every coefficient.

    Parameters
    ----------
    coeffs : (B, k) float
    sigma : (k,) float
    max_abs_sigma : float

    Returns
    -------
    ok : (B,) bool
    counts : dict
        ``nonfinite`` and ``outside`` (finite but beyond the bound) bodies.
    """
    c = np.asarray(coeffs, np.float64)
    finite = np.isfinite(c).all(axis=1)
    with np.errstate(invalid="ignore"):
        inside = (np.abs(c) <= max_abs_sigma * np.asarray(sigma, np.float64)).all(axis=1)
    return finite & inside, {"nonfinite": int((~finite).sum()), "outside": int((finite & ~inside).sum())}


def _fill(draw: Callable[[int], tuple[np.ndarray, dict]], n: int, sigma: np.ndarray, cfg: AugmentConfig):
    """Draw until ``n`` bodies pass :func:`check_bodies`; keep the first ``n`` that pass.

    ``draw(m)`` returns ``(coeffs (m', k), meta)`` with ``m' >= m`` rows and
    ``meta`` a dict of arrays aligned with them.
    """
    kept_c, kept_meta = [], []
    stats = {"generated": 0, "nonfinite": 0, "outside": 0, "rounds": 0}
    have, keep_rate = 0, 1.0
    while have < n and stats["rounds"] < cfg.max_rounds:
        # Ask for what is missing, padded by the keep rate seen so far.
        want = max(1, math.ceil((n - have) / max(keep_rate, 0.05) * (1.05 if stats["rounds"] else 1.0)))
        c, meta = draw(want)
        ok, counts = check_bodies(c, sigma, cfg.max_abs_sigma)
        stats["generated"] += len(c)
        stats["nonfinite"] += counts["nonfinite"]
        stats["outside"] += counts["outside"]
        stats["rounds"] += 1
        kept_c.append(c[ok])
        kept_meta.append({k: v[ok] for k, v in meta.items()})
        have += int(ok.sum())
        keep_rate = max(have, 1) / stats["generated"]
    if have < n:
        raise ShapeMaskError(f"only {have} of {n} bodies passed the +-{cfg.max_abs_sigma} sigma check after "
                             f"{cfg.max_rounds} draws; raise max_rounds or max_abs_sigma")
    if not kept_c:  # n == 0: the scheme is switched off
        return np.zeros((0, len(sigma)), np.float32), {}, {**stats, "dropped": 0, "unused": 0}
    coeffs = np.concatenate(kept_c)[:n].astype(np.float32)
    meta = {k: np.concatenate([m[k] for m in kept_meta])[:n] for k in kept_meta[0]}
    stats["dropped"] = stats["nonfinite"] + stats["outside"]
    # Bodies that passed but were not needed after the last draw are not "dropped".
    stats["unused"] = have - n
    return coeffs, meta, stats


def sample_anny(space: BodySpace, n: int, rng: np.random.Generator, batch: int = 2048) -> np.ndarray:
    """(n, k) coefficients of ``n`` new anny bodies, drawn as the base population is.

    Each batch gets its own seed from ``rng``, so no body repeats the
    population's (seed 0) or another batch's.
    """
    out = []
    for start in range(0, n, batch):
        m = min(batch, n - start)
        try:
            pop = generate_population(dataclasses.replace(SpaceConfig(), n_bodies=m,
                                                          seed=int(rng.integers(1, 2 ** 31))))
        except ImportError as exc:  # anny is a training-only dependency
            raise ShapeMaskError(f"the anny scheme needs the anny package ({exc}); install it or pass "
                                 "--n_anny=0") from exc
        normalized, _, _ = normalize_vertices(pop["vertices"])
        out.append(space.project(normalized))
    return np.concatenate(out).astype(np.float32) if out else np.zeros((0, space.n_components), np.float32)


# ------------------------------------------------------------------ report
def _spread(coeffs: np.ndarray, sigma: np.ndarray) -> dict:
    z = np.asarray(coeffs, np.float64) / sigma
    if not len(z):
        return {}
    std = z.std(axis=0) if len(z) > 1 else np.zeros(z.shape[1])
    return {"std_white_mean": float(std.mean()), "std_white_min": float(std.min()),
            "std_white_max": float(std.max()), "std_white_first5": std[:5].round(4).tolist(),
            "mean_abs_white": float(np.abs(z).mean()), "max_abs_white": float(np.abs(z).max()),
            "rms_norm_white": float(np.sqrt((z ** 2).mean(axis=1)).mean())}


def _stats(v: np.ndarray) -> dict:
    v = np.asarray(v, np.float64)
    if not len(v):
        return {}
    return {"mean": float(v.mean()), "std": float(v.std()), "min": float(v.min()), "max": float(v.max()),
            "p1": float(np.percentile(v, 1)), "p99": float(np.percentile(v, 99))}


def _write_npz(path: Path, **arrays) -> None:
    tmp = path.with_name(path.stem + ".tmp.npz")
    np.savez(tmp, **arrays)
    tmp.replace(path)


def _write_json(path: Path, obj) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(obj, indent=2))
    tmp.replace(path)


def split_indices(scheme: np.ndarray, test_fraction: float, rng: np.random.Generator,
                  groups: np.ndarray | None = None) -> np.ndarray:
    """(M,) int8 split, 0 train / 1 test, ``test_fraction`` of each scheme's rows in test.

    Per scheme (stratified), so that every scheme appears in test at its share.
    Rows that share a group id go to the same split: the projections of one
    merged body into k = 50, 30, 15, 5 are near-copies, and one in train with
    another in test would make the test set partly a training set.

    Parameters
    ----------
    scheme : (M,) int
    test_fraction : float
    rng : numpy.random.Generator
    groups : (M,) int, optional
        Group id per row, compared within a scheme (default: every row alone).
        A scheme's test share may then exceed ``test_fraction`` by less than
        one group.
    """
    groups = np.arange(len(scheme)) if groups is None else np.asarray(groups)
    split = np.zeros(len(scheme), np.int8)
    for s in np.unique(scheme):
        rows = np.flatnonzero(scheme == s)
        n_test = int(round(test_fraction * len(rows)))
        if n_test == 0:
            continue
        ids, inverse, counts = np.unique(groups[rows], return_inverse=True, return_counts=True)
        order = rng.permutation(len(ids))
        n_groups = int(np.searchsorted(np.cumsum(counts[order]), n_test)) + 1
        split[rows[np.isin(inverse, order[:n_groups])]] = 1
    return split


# --------------------------------------------------------------------- run
def run(cfg: AugmentConfig) -> dict:
    """Run the stage; returns the report (also written to ``out_dir/report.json``)."""
    t_start = time.perf_counter()
    out_dir = _path(cfg.out_dir)
    space = BodySpace.load(_path(cfg.body_space))
    pop_path = _path(cfg.population)
    if not pop_path.exists():
        raise ShapeMaskError(f"population not found: {pop_path}; run `python -m training space` first")
    write_run_record(out_dir, "augment", cfg)  # (after the checks: a run refused leaves the last record)
    with np.load(pop_path) as z:
        pop = {k: z[k] for k in ("coeffs", "split", "realworld_index", "stature_m")}
    split_pop = pop["split"]
    base_idx = np.flatnonzero(split_pop == 0)
    rw_idx = np.asarray(pop["realworld_index"], np.int64)
    if not np.array_equal(np.sort(rw_idx), np.flatnonzero(split_pop == 1)):
        raise ShapeMaskError(f"{pop_path}: realworld_index does not match split == 1")
    sigma = space.sigma.astype(np.float64)
    k = space.n_components
    streams = np.random.SeedSequence(cfg.seed).spawn(6)  # the first five as before the anny scheme
    rng_interp, rng_gauss, rng_merge, rng_gan, rng_split, rng_anny = (np.random.default_rng(s) for s in streams)
    timings, drops, blocks = {}, {}, {}
    with gan.torch_threads(cfg.torch_threads):
        # -- base: the real training bodies, checked like every other body
        t = time.perf_counter()
        ok, counts = check_bodies(pop["coeffs"][base_idx], sigma, cfg.max_abs_sigma)
        blocks["base"] = (pop["coeffs"][base_idx][ok].astype(np.float32), {"base_index": base_idx[ok]})
        drops["base"] = {"generated": int(len(ok)), **counts, "dropped": int((~ok).sum()), "rounds": 1, "unused": 0}
        # The base bodies' split first; the schemes below are built from the training ones only.
        base_split = split_indices(np.zeros(int(ok.sum()), np.int8), cfg.test_fraction, rng_split)
        donors = np.ones(len(base_idx), bool)
        donors[np.flatnonzero(ok)[base_split == 1]] = False  # (a body that failed the check is still a donor)
        base_coeffs = pop["coeffs"][base_idx[donors]].astype(np.float32)

        # -- interpolation between k-means centroids, and Gaussian samples
        centroids, labels = interpolation.kmeans(base_coeffs, min(cfg.n_clusters, len(base_coeffs)), rng_interp)

        def draw_interp(m):
            c, info = interpolation.interpolate_centroids(centroids, m, rng_interp)
            return c, {"t": info["t"]}
        c, meta, drops["interp"] = _fill(draw_interp, cfg.n_interp, sigma, cfg)
        blocks["interp"] = (c, meta)
        timings["interp_s"] = time.perf_counter() - t
        t = time.perf_counter()
        c, meta, drops["gauss"] = _fill(lambda m: (interpolation.sample_gaussian(sigma, m, rng_gauss), {}),
                                        cfg.n_gauss, sigma, cfg)
        blocks["gauss"] = (c, meta)
        timings["gauss_s"] = time.perf_counter() - t

        # -- segment-and-merge
        t = time.perf_counter()
        merger = SegmentMerger(space, base_coeffs, part_components=cfg.segmerge_part_components,
                               seam_band=cfg.segmerge_seam_band, smooth_band=cfg.segmerge_smooth_band,
                               smooth_iters=cfg.segmerge_smooth_iters)
        base_ratios = merger.base_ratios()
        ratio_mean, ratio_cov = base_ratios.mean(axis=0), np.cov(base_ratios.T)
        subspaces = cfg.segmerge_subspaces
        if max(subspaces) > k:
            raise ShapeMaskError(f"segmerge_subspaces {subspaces} exceed the body space's k = {k}")

        merges_done = 0

        def draw_merge(m):
            nonlocal merges_done
            g = merger.generate(math.ceil(m / len(subspaces)), rng_merge, ratio_mean, ratio_cov,
                                levels=cfg.segmerge_levels, subspaces=subspaces,
                                arms_given_legs=cfg.segmerge_arms_given_legs, batch=cfg.segmerge_batch)
            n_m, s = len(g["coeffs"]), len(subspaces)
            merge_id = np.arange(merges_done, merges_done + n_m)
            merges_done += n_m
            # One row per projection of each merged body.
            return g["coeffs"].reshape(-1, k), {
                **{key: np.repeat(g[key], s, axis=0) for key in ("level", "target", "merged_ratio")},
                "projected_ratio": g["projected_ratio"].reshape(-1, 2),
                "subspace_k": np.tile(np.asarray(subspaces, np.int16), n_m),
                "merge_id": np.repeat(merge_id, s),
            }

        c, meta, drops["segmerge"] = _fill(draw_merge, cfg.n_segmerge, sigma, cfg)
        blocks["segmerge"] = (c, meta)
        timings["segmerge_s"] = time.perf_counter() - t

        # -- GAN
        t = time.perf_counter()
        x_white = base_coeffs / sigma.astype(np.float32)
        if cfg.n_gan > 0:
            generator, history = gan.train_began(x_white, cfg.gan_params())
        else:
            generator, history = None, {"m_global_final": None, "k_t": [None], "loss_real": [None],
                                        "loss_fake": [None], "m_global": [None], "step": []}
        timings["gan_train_s"] = time.perf_counter() - t

        def draw_gan(m):
            w = gan.sample(generator, m, seed=int(rng_gan.integers(2 ** 31)))
            return (w * sigma).astype(np.float32), {}
        c, meta, drops["gan"] = _fill(draw_gan, cfg.n_gan, sigma, cfg)
        blocks["gan"] = (c, meta)
        timings["gan_s"] = time.perf_counter() - t
        gan_spread = gan.spread_stats(blocks["gan"][0] / sigma, x_white) if cfg.n_gan > 0 else {}

    # -- fresh anny bodies (beyond the paper)
    t = time.perf_counter()
    c, meta, drops["anny"] = _fill(lambda m: (sample_anny(space, m, rng_anny, cfg.anny_batch), {}),
                                   cfg.n_anny, sigma, cfg)
    blocks["anny"] = (c, meta)
    timings["anny_s"] = time.perf_counter() - t

    # -- real-world bodies: kept out of everything above, appended last, not filtered
    rw_coeffs = pop["coeffs"][rw_idx].astype(np.float32)
    rw_ok, rw_counts = check_bodies(rw_coeffs, sigma, cfg.max_abs_sigma)
    if rw_counts["nonfinite"]:
        raise ShapeMaskError(f"{rw_counts['nonfinite']} real-world bodies have non-finite coefficients")

    # -- assemble
    order = [s for s in SCHEME_NAMES if s != "realworld"]
    coeffs = np.concatenate([blocks[s][0] for s in order] + [rw_coeffs]).astype(np.float32)
    scheme = np.concatenate([np.full(len(blocks[s][0]), i, np.int8) for i, s in enumerate(order)]
                            + [np.full(len(rw_coeffs), SCHEME_NAMES.index("realworld"), np.int8)])
    base_index = np.full(len(coeffs), -1, np.int32)
    base_index[: len(blocks["base"][0])] = blocks["base"][1]["base_index"]
    base_index[-len(rw_idx):] = rw_idx
    n_syn = len(coeffs) - len(rw_coeffs)
    groups = np.arange(n_syn)
    sm_rows = np.flatnonzero(scheme[:n_syn] == SCHEME_NAMES.index("segmerge"))
    if len(sm_rows):
        groups[sm_rows] = blocks["segmerge"][1]["merge_id"]
    split = np.concatenate([split_indices(scheme[:n_syn], cfg.test_fraction, rng_split, groups),
                            np.full(len(rw_coeffs), 2, np.int8)])
    # (base rows come first; their split was drawn above. split_indices drew one for them again, unused: left
    # so, since drawing it consumes rng_split's stream, and a seed keeps giving the data it gave)
    split[: len(base_split)] = base_split

    t = time.perf_counter()
    measures = body_measures(space, coeffs, merger.landmarks)
    timings["measures_s"] = time.perf_counter() - t

    out_dir.mkdir(parents=True, exist_ok=True)
    _write_npz(out_dir / "bodies.npz", coeffs=coeffs, scheme=scheme, scheme_names=np.array(SCHEME_NAMES),
               split=split, base_index=base_index)
    sm = blocks["segmerge"][1] or {"level": np.zeros((0, 2)), "target": np.zeros((0, 2)),
                                   "merged_ratio": np.zeros((0, 2)), "projected_ratio": np.zeros((0, 2)),
                                   "subspace_k": np.zeros(0, np.int16), "merge_id": np.zeros(0, np.int64)}
    _write_npz(out_dir / "extras.npz",
               **{f"segmerge_{key}": val for key, val in sm.items()},
               sigma=space.sigma, base_ratio=base_ratios, ratio_mean=ratio_mean, ratio_cov=ratio_cov,
               kmeans_centroids=centroids.astype(np.float32), kmeans_labels=labels,
               interp_t=blocks["interp"][1].get("t", np.zeros(0)),
               **{f"gan_{key}": np.asarray(val, dtype=float) for key, val in history.items()},
               **{f"measure_{key}": val.astype(np.float32) for key, val in measures.items()})

    # -- report
    per_scheme = {}
    for i, name in enumerate(SCHEME_NAMES):
        rows = scheme == i
        entry = {"count": int(rows.sum()),
                 "split": {sn: int(((split == j) & rows).sum()) for j, sn in enumerate(SPLIT_NAMES)},
                 "coeff_spread": _spread(coeffs[rows], sigma),
                 "legs_torso": _stats(measures["legs_torso"][rows]),
                 "arms_torso": _stats(measures["arms_torso"][rows]),
                 "hip_width_of_height": _stats(measures["hip_width"][rows])}
        if name in drops:
            entry["checked"] = drops[name]
        if name in ("base", "realworld"):
            entry["stature_m"] = _stats(pop["stature_m"][base_index[rows]])
        per_scheme[name] = entry
    per_scheme["realworld"]["outside_kept"] = rw_counts["outside"]
    lv = sm["level"]
    per_level = {}
    for j, part in enumerate(("legs", "arms")):
        per_level[part] = {str(L): {"kept": int((lv[:, j] == L).sum()),
                                    "target_mean": float(sm["target"][lv[:, j] == L, j].mean()),
                                    "merged_ratio_mean": float(sm["merged_ratio"][lv[:, j] == L, j].mean()),
                                    "projected_ratio_mean": float(sm["projected_ratio"][lv[:, j] == L, j].mean())}
                           for L in np.unique(lv[:, j])}
    report = {
        "counts": {"total": int(len(coeffs)),
                   "per_scheme": {n: per_scheme[n]["count"] for n in SCHEME_NAMES},
                   "per_split": {sn: int((split == j).sum()) for j, sn in enumerate(SPLIT_NAMES)}},
        "dropped": {n: d["dropped"] for n, d in drops.items()},
        "check": f"finite and |coeff_i| <= {cfg.max_abs_sigma} sigma_i; realworld not filtered",
        "schemes": per_scheme,
        "segmerge": {"base_ratio_mean": ratio_mean.tolist(), "base_ratio_std": np.sqrt(np.diag(ratio_cov)).tolist(),
                     "base_ratio_corr": float(ratio_cov[0, 1] / np.sqrt(ratio_cov[0, 0] * ratio_cov[1, 1])),
                     "head_exponent": merger.head_exponent,
                     "part_variance_kept": {m.name: m.variance_kept(cfg.segmerge_part_components)
                                            for m in (merger.torso, merger.legs, merger.arms)},
                     "kept_per_subspace": {str(kk): int((sm["subspace_k"] == kk).sum()) for kk in subspaces},
                     "per_level": per_level},
        "gan": {"m_global_final": history["m_global_final"], "k_t_final": history["k_t"][-1],
                "loss_real_final": history["loss_real"][-1], "loss_fake_final": history["loss_fake"][-1],
                "m_global_first": history["m_global"][0], **{f"spread_{a}": b for a, b in gan_spread.items()}},
        "timings_s": {**{a: round(b, 2) for a, b in timings.items()},
                      "total_s": round(time.perf_counter() - t_start, 2)},
    }
    _write_json(out_dir / "report.json", report)
    if cfg.figures_dir:
        from training.augment import figures

        t = time.perf_counter()
        figures.make_all(out_dir, _path(cfg.figures_dir), space)
        report["timings_s"]["figures_s"] = round(time.perf_counter() - t, 2)
        _write_json(out_dir / "report.json", report)
    print(json.dumps({"counts": report["counts"], "dropped": report["dropped"],
                      "gan_m_global": report["gan"]["m_global_final"], "timings_s": report["timings_s"]}, indent=2))
    return report
