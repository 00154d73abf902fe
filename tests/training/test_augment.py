"""Stage ``augment``: a tiny run on a fake population over the shipped body space.

The population is fake (coefficients drawn from the body space's Gaussian) so the
tests need only ``resources/body_space.npz``; a few base bodies are put beyond
4 sigma on purpose, and a second run changes only the real-world bodies. anny's
sampler is replaced by a fake one too (seeded bodies in metres, off-origin), so
the anny scheme's plumbing is tested without anny.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from shapemask_studio.core.body_space import MM_PER_UNIT, BodySpace, normalize_vertices
from shapemask_studio.core.errors import ShapeMaskError
from training.augment import gan, interpolation
from training.augment import pipeline as augment_pipeline
from training.augment.pipeline import SCHEME_NAMES, AugmentConfig, check_bodies, run, sample_anny, split_indices
from training.augment.segment_merge import (
    Landmarks,
    SegmentMerger,
    body_measures,
    build_part_model,
    ratios_from_vertices,
)
from training.config import parse_overrides

N_POP, N_RW, N_OUTLIERS = 260, 60, 2
TINY = dict(n_interp=40, n_clusters=10, n_gauss=60, n_segmerge=48, n_gan=50, gan_steps=150, gan_hidden=64,
            gan_batch=64, segmerge_batch=64, n_anny=30, anny_batch=16, seed=3)
SEEDS_SEEN: list[int] = []  # the seeds the fake anny sampler was called with


def fake_generate_population(cfg):
    """Stands in for anny: ``cfg.n_bodies`` seeded bodies, in metres (1.6-1.9 m), off-origin."""
    SEEDS_SEEN.append(cfg.seed)
    space = BodySpace.load()
    rng = np.random.default_rng(cfg.seed)
    v = space.to_vertices(np.clip(space.sample(cfg.n_bodies, rng), -3 * space.sigma, 3 * space.sigma))
    metres = rng.uniform(1.6, 1.9, cfg.n_bodies)[:, None, None] / 2.0
    return {"vertices": (v * metres + rng.normal(0, 0.5, (cfg.n_bodies, 1, 3))).astype(np.float32)}


@pytest.fixture(scope="module", autouse=True)
def fake_anny():
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(augment_pipeline, "generate_population", fake_generate_population)
        yield


@pytest.fixture(scope="module")
def space() -> BodySpace:
    return BodySpace.load()


def make_population(path, space: BodySpace, rw_offset: float = 0.0) -> dict:
    """A fake population.npz: Gaussian bodies within 3.5 sigma, N_OUTLIERS base ones at 5 sigma."""
    rng = np.random.default_rng(0)
    sig = space.sigma
    coeffs = np.clip(space.sample(N_POP, rng), -3.5 * sig, 3.5 * sig)
    split = np.zeros(N_POP, np.int8)
    rw = np.sort(rng.choice(N_POP, N_RW, replace=False))
    split[rw] = 1
    base = np.flatnonzero(split == 0)
    coeffs[base[:N_OUTLIERS], 10] = 5.0 * sig[10]
    coeffs[rw] += rw_offset * sig
    pop = dict(coeffs=coeffs.astype(np.float32), split=split, realworld_index=rw,
               realworld_vertices=space.to_vertices(coeffs[rw]),
               stature_m=rng.normal(1.7, 0.1, N_POP).astype(np.float32))
    np.savez(path, **pop)
    return pop


def tiny_run(tmp, space, name: str, rw_offset: float = 0.0, **over):
    pop = make_population(tmp / f"{name}_pop.npz", space, rw_offset)
    cfg = AugmentConfig(**{**TINY, **over}, population=str(tmp / f"{name}_pop.npz"), out_dir=str(tmp / name))
    report = run(cfg)
    with np.load(tmp / name / "bodies.npz") as z:
        bodies = {k: z[k] for k in z.files}
    return cfg, pop, report, bodies


@pytest.fixture(scope="module")
def runs(tmp_path_factory, space):
    tmp = tmp_path_factory.mktemp("augment")
    first = tiny_run(tmp, space, "a")
    # Same seed, different real-world bodies: nothing but the real-world rows may change.
    second = tiny_run(tmp, space, "b", rw_offset=0.5)
    return first, second


# ------------------------------------------------------------ the whole stage
def test_output_format(runs):
    cfg, _, _, b = runs[0]
    assert set(b) == {"coeffs", "scheme", "scheme_names", "split", "base_index"}
    m = len(b["coeffs"])
    assert b["coeffs"].shape == (m, 50) and b["coeffs"].dtype == np.float32
    assert b["scheme"].dtype == np.int8 and b["split"].dtype == np.int8 and b["base_index"].dtype == np.int32
    assert tuple(b["scheme_names"]) == SCHEME_NAMES == ("base", "interp", "gauss", "segmerge", "gan", "anny",
                                                          "realworld")
    record = json.loads((Path(cfg.out_dir) / "config.json").read_text())
    assert record["stage"] == "augment" and record["config"]["n_gan"] == TINY["n_gan"]
    assert record["config"]["segmerge_levels"] == [-3.0, -1.5, 0.0, 1.5, 3.0]


def test_counts_and_splits(runs):
    cfg, pop, report, b = runs[0]
    n_base = N_POP - N_RW - N_OUTLIERS
    want = {"base": n_base, "interp": cfg.n_interp, "gauss": cfg.n_gauss, "segmerge": cfg.n_segmerge,
            "gan": cfg.n_gan, "anny": cfg.n_anny, "realworld": N_RW}
    got = {n: int((b["scheme"] == i).sum()) for i, n in enumerate(SCHEME_NAMES)}
    assert got == want
    assert report["counts"]["per_scheme"] == want
    assert report["counts"]["total"] == len(b["coeffs"]) == sum(want.values())
    for i, n in enumerate(SCHEME_NAMES[:-1]):
        rows = b["scheme"] == i
        assert set(np.unique(b["split"][rows])) <= {0, 1}
        n_test, share = int((b["split"][rows] == 1).sum()), round(cfg.test_fraction * want[n])
        # Segment-and-merge splits by merged body (len(subspaces) rows each).
        slack = len(cfg.segmerge_subspaces) - 1 if n == "segmerge" else 0
        assert share <= n_test <= share + slack, n
    assert report["counts"]["per_split"]["realworld"] == N_RW
    assert report["dropped"]["base"] == N_OUTLIERS
    for n in ("interp", "gauss", "segmerge", "gan", "anny"):
        checked = report["schemes"][n]["checked"]
        assert checked["generated"] - checked["dropped"] - checked["unused"] == want[n]


def test_projections_of_one_merge_share_a_split(runs):
    cfg, _, report, b = runs[0]
    with np.load(Path(cfg.out_dir) / "extras.npz") as z:
        merge_id, sub_k = z["segmerge_merge_id"], z["segmerge_subspace_k"]
    split = b["split"][b["scheme"] == SCHEME_NAMES.index("segmerge")]
    assert len(merge_id) == len(split) == cfg.n_segmerge
    assert set(np.unique(sub_k)) <= set(cfg.segmerge_subspaces)
    for m in np.unique(merge_id):
        assert len(np.unique(split[merge_id == m])) == 1


def test_realworld_kept_out_and_last(runs):
    _, pop, _, b = runs[0]
    rw = SCHEME_NAMES.index("realworld")
    tail = slice(len(b["coeffs"]) - N_RW, None)
    assert np.all(b["scheme"][tail] == rw) and np.all(b["split"][tail] == 2)
    assert not np.any(b["scheme"][: len(b["coeffs"]) - N_RW] == rw)
    assert not np.any(b["split"][: len(b["coeffs"]) - N_RW] == 2)
    np.testing.assert_array_equal(b["base_index"][tail], pop["realworld_index"])
    np.testing.assert_array_equal(b["coeffs"][tail], pop["coeffs"][pop["realworld_index"]])
    base_rows = b["scheme"] == SCHEME_NAMES.index("base")
    assert not np.isin(b["base_index"][base_rows], pop["realworld_index"]).any()
    np.testing.assert_array_equal(b["coeffs"][base_rows], pop["coeffs"][b["base_index"][base_rows]])
    synthetic = ~base_rows & (b["scheme"] != rw)
    assert np.all(b["base_index"][synthetic] == -1)


def test_no_body_outside_four_sigma(runs, space):
    _, _, report, b = runs[0]
    kept = b["split"] != 2
    z = b["coeffs"][kept] / space.sigma
    assert np.isfinite(z).all()
    assert np.abs(z).max() <= 4.0
    # The real-world bodies are not filtered; the report says how many are beyond.
    z_rw = np.abs(b["coeffs"][~kept] / space.sigma).max(axis=1)
    assert report["schemes"]["realworld"]["outside_kept"] == int((z_rw > 4.0).sum())


def test_seed_reproduces_and_realworld_does_not_leak(runs):
    (_, _, ra, a), (_, _, rb, b) = runs
    n = len(a["coeffs"]) - N_RW
    assert len(b["coeffs"]) == len(a["coeffs"])
    for key in ("coeffs", "scheme", "split", "base_index"):
        np.testing.assert_array_equal(a[key][:n], b[key][:n])
    assert not np.array_equal(a["coeffs"][n:], b["coeffs"][n:])
    assert ra["gan"]["m_global_final"] == rb["gan"]["m_global_final"]


def test_other_seed_changes_every_scheme(tmp_path, space, runs):
    a = runs[0][3]
    _, _, _, b = tiny_run(tmp_path, space, "s4", seed=TINY["seed"] + 1)
    for name in ("interp", "gauss", "segmerge", "gan", "anny"):
        i = SCHEME_NAMES.index(name)
        assert not np.allclose(a["coeffs"][a["scheme"] == i], b["coeffs"][b["scheme"] == i]), name


def test_anny_bodies_are_projections_of_fresh_samples(space):
    """Each batch is a new seed (never the population's 0); rows are the normalized bodies' projections."""
    SEEDS_SEEN.clear()
    c = sample_anny(space, 40, np.random.default_rng(5), batch=16)
    assert c.shape == (40, 50) and c.dtype == np.float32
    assert len(SEEDS_SEEN) == 3 and len(set(SEEDS_SEEN)) == 3 and 0 not in SEEDS_SEEN
    first = fake_generate_population(dataclasses.replace(augment_pipeline.SpaceConfig(), n_bodies=16,
                                                         seed=SEEDS_SEEN[0]))
    normalized, _, _ = normalize_vertices(first["vertices"])
    np.testing.assert_allclose(c[:16], space.project(normalized), atol=1e-4)
    # Normalized: within the body space's range, not metres off-origin.
    assert np.abs(c / space.sigma).max() < 6


def test_anny_scheme_without_anny_says_how_to_go_on(tmp_path, space, monkeypatch):
    def no_anny(cfg):
        raise ImportError("No module named 'anny'")
    monkeypatch.setattr(augment_pipeline, "generate_population", no_anny)
    with pytest.raises(ShapeMaskError, match="n_anny=0"):
        sample_anny(space, 5, np.random.default_rng(0))
    _, _, report, b = tiny_run(tmp_path, space, "off", n_anny=0)  # switched off: no anny needed
    assert report["counts"]["per_scheme"]["anny"] == 0 and not (b["scheme"] == SCHEME_NAMES.index("anny")).any()


def test_overrides_are_typed():
    cfg = parse_overrides(AugmentConfig, ["--segmerge_levels=-1,0,1", "--segmerge_subspaces=50,5", "--n_gan=7"])
    assert cfg.segmerge_levels == (-1.0, 0.0, 1.0) and cfg.segmerge_subspaces == (50, 5) and cfg.n_gan == 7
    assert json.loads(json.dumps(dataclasses.asdict(cfg)))["segmerge_levels"] == [-1.0, 0.0, 1.0]


# ------------------------------------------------------------------ checks
def test_check_bodies_counts_each_failure():
    sigma = np.ones(3)
    c = np.array([[0, 0, 0], [np.nan, 0, 0], [0, np.inf, 0], [0, 0, 4.0], [0, 0, -4.01]])
    ok, counts = check_bodies(c, sigma, 4.0)
    assert ok.tolist() == [True, False, False, True, False]
    assert counts == {"nonfinite": 2, "outside": 1}


def test_split_is_stratified_and_seeded():
    scheme = np.repeat(np.arange(3), [10, 50, 7]).astype(np.int8)
    s1 = split_indices(scheme, 0.2, np.random.default_rng(1))
    s2 = split_indices(scheme, 0.2, np.random.default_rng(1))
    np.testing.assert_array_equal(s1, s2)
    assert [int(s1[scheme == i].sum()) for i in range(3)] == [2, 10, 1]
    groups = np.arange(len(scheme)) // 4
    s3 = split_indices(scheme, 0.2, np.random.default_rng(1), groups)
    for g in np.unique(groups):
        for i in range(3):
            assert len(np.unique(s3[(groups == g) & (scheme == i)])) <= 1
    assert 10 <= int(s3[scheme == 1].sum()) <= 13


# ------------------------------------------------------ interpolation, Gauss
def test_kmeans_finds_separated_clusters():
    rng = np.random.default_rng(0)
    centres = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]])
    x = np.concatenate([c + rng.normal(0, 0.3, (40, 2)) for c in centres])
    found, labels = interpolation.kmeans(x, 3, np.random.default_rng(1))
    assert np.sort(np.linalg.norm(found[:, None] - centres[None], axis=2).min(axis=0)).max() < 0.2
    assert len(np.unique(labels)) == 3 and np.all(np.bincount(labels) == 40)


def test_interpolation_lies_between_distinct_centroids():
    rng = np.random.default_rng(0)
    cents = rng.normal(size=(5, 4))
    c, info = interpolation.interpolate_centroids(cents, 200, rng)
    i, j = info["pairs"].T
    assert np.all(i != j) and np.all((info["t"] > 0) & (info["t"] < 1))
    np.testing.assert_allclose(c, cents[i] + info["t"][:, None] * (cents[j] - cents[i]), rtol=1e-5, atol=1e-6)


def test_gaussian_samples_follow_sigma():
    sigma = np.array([3.0, 1.0, 0.1])
    c = interpolation.sample_gaussian(sigma, 20000, np.random.default_rng(0))
    np.testing.assert_allclose(c.std(axis=0), sigma, rtol=0.03)
    a = interpolation.sample_gaussian(sigma, 5, np.random.default_rng(1))
    assert np.array_equal(a, interpolation.sample_gaussian(sigma, 5, np.random.default_rng(1)))
    assert not np.array_equal(a, interpolation.sample_gaussian(sigma, 5, np.random.default_rng(2)))


# ----------------------------------------------------------- segment-and-merge
@pytest.fixture(scope="module")
def merger(space):
    base = np.clip(space.sample(150, np.random.default_rng(5)), -3 * space.sigma, 3 * space.sigma)
    return SegmentMerger(space, base)


def test_part_model_is_the_pca_of_reconstructed_parts(space):
    base = space.sample(40, np.random.default_rng(2))
    lm = Landmarks.from_space(space)
    idx = lm.part_idx["leg_l"]
    model = build_part_model(space, base, "leg", idx, [lm.ring["leg_l"]], np.zeros(len(idx), np.int64))
    v = space.to_vertices(base).astype(np.float64)[:, idx]
    local = v - v[:, np.searchsorted(idx, lm.ring["leg_l"])].mean(axis=1, keepdims=True)
    x = (local - local.mean(axis=0)).reshape(len(base), -1)
    s_direct = np.linalg.svd(x, compute_uv=False)[: len(model.sigma)] / np.sqrt(len(base) - 1)
    np.testing.assert_allclose(model.sigma, s_direct, rtol=1e-3, atol=1e-6)
    err = np.abs(model.reconstruct(model.base_coeffs) - local).max()
    assert err * MM_PER_UNIT < 0.05  # full rank: the donors' parts exactly (mm)


def test_merging_a_body_with_itself_gives_it_back(space, merger):
    donors = np.arange(6)
    ratios = merger.base_ratios()[donors]
    full = SegmentMerger(space, merger.base_coeffs, part_components=50)
    merged = full.merge(donors, donors, donors, donors, ratios[:, 0], ratios[:, 1])
    # The merge renormalizes; PCA bodies are only nearly normalized.
    want = normalize_vertices(space.to_vertices(merger.base_coeffs[donors]))[0]
    err_mm = np.linalg.norm(merged - want, axis=-1) * MM_PER_UNIT
    assert err_mm.max() < 0.05


def test_segmerge_ratios_move_the_intended_way(space, merger):
    r = merger.base_ratios()
    mu, sd = r.mean(axis=0), r.std(axis=0)
    d = np.array([1, 2, 3, 4])
    legs_out, arms_out = [], []
    for level in (-3.0, 0.0, 3.0):
        # Legs moved with the arms at the mean, then the arms with the legs at the mean.
        v = merger.merge(d, d[::-1], (d + 1) % 7, (d + 2) % 7, np.full(4, mu[0] + level * sd[0]), np.full(4, mu[1]))
        got = ratios_from_vertices(v, merger.landmarks)
        # Smoothing over the seams moves their centroids a little: within 2%.
        np.testing.assert_allclose(got[:, 0], mu[0] + level * sd[0], rtol=0.02)
        legs_out.append(body_measures(space, space.project(v), merger.landmarks)["legs_torso"])
        v = merger.merge(d, d[::-1], (d + 1) % 7, (d + 2) % 7, np.full(4, mu[0]), np.full(4, mu[1] + level * sd[1]))
        np.testing.assert_allclose(ratios_from_vertices(v, merger.landmarks)[:, 1], mu[1] + level * sd[1], rtol=0.02)
        arms_out.append(body_measures(space, space.project(v), merger.landmarks)["arms_torso"])
    # After projection into the body space (k = 50) the ordering holds for every body.
    assert np.all(np.diff(np.stack(legs_out), axis=0) > 0.5 * sd[0])
    assert np.all(np.diff(np.stack(arms_out), axis=0) > 0.5 * sd[1])


def test_generate_levels_subspaces_and_normalization(space, merger):
    r = merger.base_ratios()
    out = merger.generate(10, np.random.default_rng(0), r.mean(0), np.cov(r.T), subspaces=(50, 15, 5), batch=4)
    c = out["coeffs"]
    assert c.shape == (10, 3, 50) and np.isfinite(c).all()
    assert np.all(c[:, 1, 15:] == 0) and np.all(c[:, 2, 5:] == 0)
    np.testing.assert_array_equal(c[:, 1, :15], c[:, 0, :15])
    assert sorted(np.unique(out["level"][:, 0]).tolist()) == [-3.0, -1.5, 0.0, 1.5, 3.0]
    assert np.all(np.bincount((out["level"][:, 0] * 2 + 6).astype(int))[::3] == 2)  # each level used equally
    v = merger.merge(*out["donors"][:3].T, out["target"][:3, 0], out["target"][:3, 1])
    np.testing.assert_allclose(v[..., 2].min(axis=1), -1.0, atol=1e-5)
    np.testing.assert_allclose(v[..., 2].max(axis=1), 1.0, atol=1e-5)


# --------------------------------------------------------------------- GAN
def test_gan_output_is_finite_with_sane_spread(space):
    x = np.clip(np.random.default_rng(0).standard_normal((600, 50)), -3.5, 3.5).astype(np.float32)
    params = gan.BeganParams(steps=600, hidden=64, batch=64, lr=1e-3, lambda_k=0.01, log_every=25, seed=1)
    g, hist = gan.train_began(x, params)
    s = gan.sample(g, 2000, seed=0)
    assert s.shape == (2000, 50) and np.isfinite(s).all()
    stats = gan.spread_stats(s, x)
    assert 0.3 < stats["std_ratio_mean"] < 2.0
    assert stats["std_ratio_min"] > 0.05  # no component collapsed to a constant
    assert np.abs(s).mean() < 2.0
    assert hist["m_global_final"] < hist["m_global"][0]  # BEGAN's convergence measure falls
    assert all(0.0 <= k <= 1.0 for k in hist["k_t"])


def test_gan_is_seeded():
    x = np.random.default_rng(0).standard_normal((200, 50)).astype(np.float32)
    short = gan.BeganParams(steps=40, hidden=32, batch=32, log_every=10)
    a = gan.sample(gan.train_began(x, short)[0], 100, seed=0)
    np.testing.assert_array_equal(a, gan.sample(gan.train_began(x, short)[0], 100, seed=0))
    assert not np.array_equal(a, gan.sample(gan.train_began(x, dataclasses.replace(short, seed=1))[0], 100, seed=0))
    assert not np.array_equal(a, gan.sample(gan.train_began(x, short)[0], 100, seed=1))


def test_gallery_rows_show_every_scheme(runs):
    from training.augment import figures

    cfg, _, _, b = runs[0]
    with np.load(Path(cfg.out_dir) / "extras.npz") as z:
        extras = {k: z[k] for k in z.files}
    rows = figures.gallery_rows(b, extras, n_per_row=4)
    assert [r[0] for r in rows] == ["base", "interp / gauss", "segmerge", "gan", "anny"]
    for label, picked, caps in rows:
        assert len(picked) == len(caps) == 4, label
        assert np.all(b["split"][picked] == 0), label  # training bodies only


def test_no_scheme_is_built_from_a_test_base_body(tmp_path, space, monkeypatch):
    """The base bodies' split is drawn first: k-means, segment-and-merge and the GAN see only the
    training base bodies (and the base bodies that failed the check), never a test one."""
    from scipy.spatial.distance import cdist

    seen = {}
    kmeans, merger_init, train_began = (interpolation.kmeans, SegmentMerger.__init__, gan.train_began)

    def spy_kmeans(x, *a, **k):
        seen["interp"] = np.array(x)
        return kmeans(x, *a, **k)

    def spy_merger(self, space_, coeffs, *a, **k):
        seen["segmerge"] = np.array(coeffs)
        return merger_init(self, space_, coeffs, *a, **k)

    def spy_gan(x_white, *a, **k):
        seen["gan"] = np.array(x_white, np.float64) * space.sigma
        return train_began(x_white, *a, **k)

    monkeypatch.setattr(interpolation, "kmeans", spy_kmeans)
    monkeypatch.setattr(SegmentMerger, "__init__", spy_merger)
    monkeypatch.setattr(gan, "train_began", spy_gan)
    _, pop, _, b = tiny_run(tmp_path, space, "holdout", n_anny=0)
    base = b["scheme"] == SCHEME_NAMES.index("base")
    test_rows = b["base_index"][base & (b["split"] == 1)]
    train_rows = b["base_index"][base & (b["split"] == 0)]
    assert len(test_rows) == round(0.2 * base.sum())
    white = lambda c: np.asarray(c, np.float64) / space.sigma
    for scheme, donors in seen.items():
        nearest = lambda rows: cdist(white(pop["coeffs"][rows]), white(donors)).min(axis=1)
        assert nearest(test_rows).min() > 1e-2, scheme  # no test base body among the donors
        assert nearest(train_rows).max() < 1e-4, scheme  # every training one
    assert set(seen) == {"interp", "segmerge", "gan"}
