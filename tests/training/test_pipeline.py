"""A tiny end-to-end run of the training pipeline: render -> branches -> features -> joint -> evaluate.

Uses the shipped body space and a stand-in population sampled from it (anny is a
training-only dependency and CI does not install it).
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from shapemask_studio.core.body_space import MM_PER_UNIT, BodySpace
from shapemask_studio.core.errors import ShapeMaskError
from shapemask_studio.core.inference import Predictor

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A stand-in population, bodies file and rendered dataset of ~200 bodies."""
    from training.dataset import RenderConfig, run

    root = tmp_path_factory.mktemp("pipeline")
    space = BodySpace.load()
    rng = np.random.default_rng(0)
    n_base, n_rw, n_gauss = 80, 30, 100
    base = space.sample(n_base + n_rw, rng, scale=0.8)
    rw_index = np.arange(n_base, n_base + n_rw)
    np.savez(root / "population.npz", coeffs=base, split=np.r_[np.zeros(n_base), np.ones(n_rw)].astype(np.int8),
             realworld_index=rw_index, realworld_vertices=space.to_vertices(base[rw_index]),
             joints=space.joints(base))
    coeffs = np.concatenate([base[:n_base], space.sample(n_gauss, rng), base[rw_index]])
    scheme = np.r_[np.zeros(n_base), np.full(n_gauss, 2), np.full(n_rw, 5)].astype(np.int8)
    split = np.r_[np.where(rng.random(n_base + n_gauss) < 0.2, 1, 0), np.full(n_rw, 2)].astype(np.int8)
    np.savez(root / "bodies.npz", coeffs=coeffs.astype(np.float32), scheme=scheme, split=split,
             base_index=np.full(len(coeffs), -1, np.int32),
             scheme_names=np.array(["base", "interp", "gauss", "segmerge", "gan", "realworld"]))
    manifest = run(RenderConfig(bodies=str(root / "bodies.npz"), population=str(root / "population.npz"),
                                out_dir=str(root / "dataset"), render_rows=240, shard_size=64))
    return root, manifest


def test_render_adds_each_base_body_its_own_detail_and_others_a_training_bodys(tiny, tmp_path):
    """The detail bank (exact minus projected vertices of real bodies) is added to the body-space bodies."""
    from training.dataset import RenderConfig, _render_one, run, unpack
    from shapemask_studio.core.masks import MaskRenderer

    root, _ = tiny
    space = BodySpace.load()
    pop = dict(np.load(root / "population.npz"))
    bodies = dict(np.load(root / "bodies.npz"))
    n_base = int((bodies["scheme"] == 0).sum())
    bodies["base_index"] = np.where(bodies["scheme"] == 0, np.arange(len(bodies["scheme"])), -1).astype(np.int32)
    np.savez(tmp_path / "population.npz", **pop)
    np.savez(tmp_path / "bodies.npz", **bodies)
    # A bold "detail": every bank body's arms pushed outwards by its own amount.
    arms = np.isin(space.parts, [2, 3])
    residual = np.zeros((n_base, len(space.parts), 3), np.float16)
    amount = np.linspace(0.02, 0.06, n_base)
    residual[:, arms, 0] = (np.sign(space.mean[arms, 0])[None] * amount[:, None]).astype(np.float16)
    np.savez(tmp_path / "detail.npz", residual=residual, index=np.arange(n_base, dtype=np.int32))
    common = dict(bodies=str(tmp_path / "bodies.npz"), population=str(tmp_path / "population.npz"),
                  render_rows=240, shard_size=64, limit=150)
    with_detail = run(RenderConfig(out_dir=str(tmp_path / "with"), **common))
    without = run(RenderConfig(out_dir=str(tmp_path / "without"), detail="", **common))
    assert with_detail["detail"]["bank_bodies"] == n_base and without["detail"] is None
    a, b = (np.load(tmp_path / d / "masks_000.npy") for d in ("with", "without"))
    changed = [not np.array_equal(x, y) for x, y in zip(a, b)]
    assert all(changed), "every body-space body gets some detail"
    # A base body gets its own.
    renderer = MaskRenderer(space.faces, space.parts, lateral_layout=RenderConfig().lateral_layout)
    own = space.to_vertices(bodies["coeffs"][3]) + residual[3].astype(np.float32)
    np.testing.assert_array_equal(a[3], _render_one(renderer, own, 240))
    # The same again: seeded.
    again = run(RenderConfig(out_dir=str(tmp_path / "again"), **common))
    assert again["rendered_now"] == 150
    np.testing.assert_array_equal(np.load(tmp_path / "again" / "masks_001.npy"), np.load(tmp_path / "with" / "masks_001.npy"))
    assert unpack(a[0][0]).any()
    # A bank that lacks a base body is refused, not skipped.
    np.savez(tmp_path / "short.npz", residual=residual[:5], index=np.arange(5, dtype=np.int32))
    with pytest.raises(SystemExit, match="no detail for"):
        run(RenderConfig(out_dir=str(tmp_path / "short"), detail=str(tmp_path / "short.npz"), **common))


def test_render_stage_writes_shards_and_meta(tiny):
    root, manifest = tiny
    assert manifest["bodies"] == 210
    assert manifest["per_split"]["realworld"] == 30
    meta = np.load(root / "dataset" / "meta.npz")
    assert meta["coeffs"].shape == (210, 50)
    shards = sorted((root / "dataset").glob("masks_*.npy"))
    assert len(shards) == 4
    bits = np.load(shards[0], mmap_mode="r")
    assert bits.shape[1:] == (2, 256 * 256 // 8)
    from training.dataset import MaskDataset, oversampled

    ds = MaskDataset(root / "dataset", 0)
    f, lat, w = ds[0]
    assert f.shape == (1, 128, 128) and lat.shape == (1, 128, 128) and w.shape == (50,)
    assert 0.0 <= float(f.min()) and float(f.max()) <= 1.0
    # Different bodies give different masks (no stale renders).
    assert not np.array_equal(ds.mask(0, "front"), ds.mask(1, "front"))
    # Oversampling lists each base (real) body more often, and only those.
    over = MaskDataset(root / "dataset", 0, oversample_base=3)
    n_base = int(ds.is_base.sum())
    assert n_base > 0 and len(over) == len(ds) + 2 * n_base and over.is_base.sum() == 3 * n_base
    assert set(over.index[len(ds):]) == set(ds.index[ds.is_base])
    np.testing.assert_array_equal(oversampled(np.array([0, 1, 0, 1], bool), 3), [0, 1, 2, 3, 1, 1, 3, 3])
    np.testing.assert_array_equal(oversampled(np.array([0, 1], bool), 1), [0, 1])


def test_render_resumes_only_shards_of_the_same_inputs(tiny, tmp_path):
    import shutil

    from training.dataset import RenderConfig, run

    root, _ = tiny
    out = tmp_path / "dataset"
    shutil.copytree(root / "dataset", out)
    same = dict(bodies=str(root / "bodies.npz"), population=str(root / "population.npz"), out_dir=str(out),
                render_rows=240, shard_size=64)
    assert run(RenderConfig(**same))["rendered_now"] == 0  # every shard kept: a resume
    bodies = dict(np.load(root / "bodies.npz"))
    bodies["coeffs"] = bodies["coeffs"] * 0.9  # other bodies: the kept shards would not match their labels
    np.savez(tmp_path / "other.npz", **bodies)
    with pytest.raises(SystemExit, match="other inputs: bodies_sha256"):
        run(RenderConfig(**{**same, "bodies": str(tmp_path / "other.npz")}))
    record = (out / "config.json").read_text()
    with pytest.raises(SystemExit, match="other inputs: render_rows"):
        run(RenderConfig(**{**same, "render_rows": 200}))
    assert (out / "config.json").read_text() == record, "a refused run leaves its record as it was"


def test_train_evaluate_end_to_end(tiny):
    from training.evaluate import EvalConfig, run as evaluate
    from shapemask_studio.core.nets import (OUTLINE, PROFILE, STANDARDIZED_CLIP, JointArgs, JointMaskNet, fast_bf16_cpu,
                                            front_descriptors, mask_outline, mask_profiles)
    from training.dataset import MaskDataset
    from training.train import (BranchConfig, FeatureConfig, JointConfig, export_weights, load_branch, run_branch,
                                run_features, run_joint)

    root, _ = tiny
    data = str(root / "dataset")
    runs = {}
    for view in ("frontal", "lateral"):
        runs[view] = run_branch(BranchConfig(view=view, data=data, run_dir=str(root / f"b_{view}"), epochs=2,
                                             batch=16, val_every=5, val_limit=20, workers=0, threads=1,
                                             warmup_steps=2))
        log = (runs[view] / "log.csv").read_text()
        assert "val_mm" in log
        ck = torch.load(runs[view] / "ckpt.pt", weights_only=True)
        assert ck["args"]["preset"] == "cpu" and ck["step"] > 0
    feats = run_features(FeatureConfig(data=data, frontal_run=str(runs["frontal"]), lateral_run=str(runs["lateral"]),
                                       out=str(root / "features" / "features.npz"), threads=1))
    f = np.load(feats)
    assert f["train_front"].shape[1] == 512
    made = feats.stat().st_mtime_ns
    again = run_features(FeatureConfig(data=data, frontal_run=str(runs["frontal"]), lateral_run=str(runs["lateral"]),
                                       out=str(root / "features" / "features.npz"), threads=2))
    assert again == feats and feats.stat().st_mtime_ns == made, "the same branches and data: the file is kept"
    n_train = int((np.load(root / "dataset" / "meta.npz")["split"] == 0).sum())
    assert len(f["train_front"]) == 2 * n_train  # clean + one perturbed copy
    # the mirrored frontal masks' descriptors, row for row: the frontal branch of the flipped mask
    assert f["train_front_mirror"].shape == f["train_front"].shape
    assert not np.allclose(f["train_front_mirror"], f["train_front"])
    branch = load_branch(runs["frontal"])
    x = MaskDataset(data, 0, views=("front",), limit=2)[1][0][None]  # (1, 1, 128, 128)
    with torch.no_grad():
        d = front_descriptors(branch, x.contiguous(memory_format=torch.channels_last), fast_bf16_cpu())
    np.testing.assert_allclose(f["train_front_mirror"][1], d[0, 512:].numpy(), atol=0.02, rtol=0.02)
    # and both views' coverage profiles and outline readings, row for row
    for view in ("front", "lateral"):
        assert f[f"train_{view}_profile"].shape == (2 * n_train, PROFILE)
        assert f[f"train_{view}_outline"].shape == (2 * n_train, OUTLINE)
    lat = MaskDataset(data, 0, views=("lateral",), limit=2)[1][0][None]
    np.testing.assert_allclose(f["train_front_profile"][1], mask_profiles(x)[0].numpy(), atol=0.05)
    np.testing.assert_allclose(f["train_lateral_profile"][1], mask_profiles(lat)[0].numpy(), atol=0.05)
    np.testing.assert_allclose(f["train_front_outline"][1], mask_outline(x)[0].numpy(), atol=0.07)
    np.testing.assert_allclose(f["train_lateral_outline"][1], mask_outline(lat)[0].numpy(), atol=0.07)
    # a joint head that reads them: by default one layer, the ridge regression of the training rows,
    # which fits them better than the mean does; or the paper's three layers, trained
    joint = run_joint(JointConfig(features=str(feats), run_dir=str(root / "joint"), threads=1))
    ck = torch.load(joint / "ckpt.pt", weights_only=True)
    assert ck["args"]["profiles"] and ck["args"]["outline"] and ck["args"]["linear"] and ck["args"]["front_mirror"]
    head = JointMaskNet(JointArgs(**ck["args"])).eval()
    head.load_state_dict(ck["model"])
    front = torch.from_numpy(np.concatenate([f["train_front"], f["train_front_mirror"]], 1).astype(np.float32))
    rest = [torch.from_numpy(f["train_lateral"].astype(np.float32))] + [
        torch.from_numpy(np.concatenate([f[f"train_{v}_profile"], f[f"train_{v}_outline"]], 1).astype(np.float32))
        for v in ("front", "lateral")]
    target = torch.from_numpy(f["train_target"].astype(np.float32))
    with torch.no_grad():
        fit = ((head(front, *rest) - target) ** 2).mean()
        # the residual MLP, trained on what the ridge leaves, fits the training rows' vertices better still
        sigma2 = torch.as_tensor(BodySpace.load().sigma, dtype=torch.float32) ** 2
        ridge_only = ((head.fc(head.inputs(front, *rest)) - target) ** 2 * sigma2).sum(1).mean()
        with_res = ((head(front, *rest) - target) ** 2 * sigma2).sum(1).mean()
    assert fit < 0.5 * ((target - target.mean(0)) ** 2).mean(), fit
    assert ck["args"]["residual"] == JointConfig.residual > 0 and head.res[-1].weight.abs().max() > 0
    assert with_res < ridge_only, (with_res, ridge_only)
    log = (joint / "log.csv").read_text().splitlines()
    assert len(log) == 2 + JointConfig.residual_epochs and (joint / "curves.png").exists()  # header, ridge, epochs
    # FrontalNet's and LateralNet's readouts, from the same normal equations: each the ridge of its own
    # view's columns (descriptor(s), profiles, outlines), as a fit of those columns alone gives it
    from training.dataset import oversampled
    from training.train import _gram, _solve_ridge
    rows = torch.from_numpy(oversampled(f["train_base"], 3))
    for view, keys in (("frontal", ("front", "front_mirror", "front_profile", "front_outline")),
                       ("lateral", ("lateral", "lateral_profile", "lateral_outline"))):
        r = ck["readouts"][view]
        xv = torch.from_numpy(np.concatenate([f[f"train_{k}"] for k in keys], 1).astype(np.float32))
        torch.testing.assert_close(r["shift"], xv.mean(0), atol=1e-3, rtol=1e-4)
        xv = (xv - r["shift"]) / r["scale"]
        w, b = _solve_ridge(*_gram(xv, target, rows), ck["config"]["ridge"] * len(rows))
        torch.testing.assert_close(r["weight"], w, atol=1e-4, rtol=1e-3)
        torch.testing.assert_close(r["bias"], b, atol=1e-4, rtol=1e-3)
        assert r["mirror"] == (view == "frontal") and np.isfinite(r["val_mm"])
        fit = ((xv @ w.T + b - target) ** 2).mean()
        assert fit < 0.7 * ((target - target.mean(0)) ** 2).mean(), (view, fit)
    layers = run_joint(JointConfig(features=str(feats), run_dir=str(root / "layers"), linear=False, residual=0,
                                  epochs=2, threads=1))
    with pytest.raises(SystemExit, match="residual corrects the ridge head"):
        run_joint(JointConfig(features=str(feats), run_dir=str(root / "layers_res"), linear=False, threads=1))
    assert "mlp.6.weight" in torch.load(layers / "ckpt.pt", weights_only=True)["model"]
    assert (layers / "curves.png").exists()
    # a clear error where the profiles, the outlines or the mirrored descriptors were not extracted
    no_profiles = root / "features" / "no_profiles.npz"
    np.savez(no_profiles, **{k: f[k] for k in f.files if not k.endswith("_profile")})
    with pytest.raises(SystemExit, match="no coverage profiles"):
        run_joint(JointConfig(features=str(no_profiles), run_dir=str(root / "joint_np"), epochs=1, threads=1))
    no_outlines = root / "features" / "no_outlines.npz"  # as written before the outlines (v10)
    np.savez(no_outlines, **{k: f[k] for k in f.files if not k.endswith("_outline")})
    with pytest.raises(SystemExit, match="no outline readings"):
        run_joint(JointConfig(features=str(no_outlines), run_dir=str(root / "joint_no"), threads=1))
    v10 = run_joint(JointConfig(features=str(no_outlines), run_dir=str(root / "joint_v10"), outline=False, threads=1))
    assert not torch.load(v10 / "ckpt.pt", weights_only=True)["args"]["outline"]
    # a head without profiles reads no outlines: features from before both (v9) need only --profiles=false
    v9_feats = root / "features" / "v9.npz"
    np.savez(v9_feats, **{k: f[k] for k in f.files if not k.endswith(("_profile", "_outline"))})
    v9 = run_joint(JointConfig(features=str(v9_feats), run_dir=str(root / "joint_v9"), profiles=False, threads=1))
    v9_args = torch.load(v9 / "ckpt.pt", weights_only=True)["args"]
    assert not v9_args["profiles"] and not v9_args["outline"]
    plain = root / "features" / "plain.npz"
    np.savez(plain, **{k: f[k] for k in f.files if not k.endswith("_front_mirror")})
    with pytest.raises(SystemExit, match="no mirrored frontal descriptors"):
        run_joint(JointConfig(features=str(plain), run_dir=str(root / "joint_plain"), epochs=1, threads=1))
    export_weights(runs["frontal"], runs["lateral"], joint, root / "weights", "cpu")
    # shipping records, per file, its hash, the run's config and the commit the run trained at
    from shapemask_studio.core.resources import sha256_of
    from training.pipeline import ship
    shipped = root / "shipped"
    shipped.mkdir()
    ship(runs["frontal"], runs["lateral"], joint, "cpu", resources=shipped)
    entries = json.loads((shipped / "manifest.json").read_text())["artefacts"]
    for name, run in (("frontal", runs["frontal"]), ("lateral", runs["lateral"]), ("joint", joint)):
        e, rec = entries[f"weights/{name}.pt"], json.loads((run / "config.json").read_text())
        assert e["sha256"] == sha256_of(shipped / "weights" / f"{name}.pt") and e["config"] == rec["config"]
        assert e["run_commit"] == rec["commit"] and e["stage"] == rec["stage"]
    assert entries["weights/frontal.pt"]["readout"]["commit"] == json.loads((joint / "config.json").read_text())["commit"]
    # a shipped branch file stands for its run: its descriptors are the run's, and shipped again under
    # another joint head it keeps its weights and the run and commit its manifest entry names
    from_files = np.load(run_features(FeatureConfig(
        data=data, frontal_run=str(shipped / "weights" / "frontal.pt"), lateral_run=str(shipped / "weights" / "lateral.pt"),
        out=str(root / "features" / "from_files.npz"), threads=1, limit=6)))
    from_runs = np.load(run_features(FeatureConfig(data=data, frontal_run=str(runs["frontal"]),
                                                   lateral_run=str(runs["lateral"]), limit=6,
                                                   out=str(root / "features" / "from_runs.npz"), threads=1)))
    for k in ("train_front", "train_front_mirror", "test_lateral", "realworld_lateral_outline"):
        np.testing.assert_array_equal(from_files[k], from_runs[k])
    with pytest.raises(SystemExit, match="--frontal_run .*not a frontal branch's weights"):
        run_features(FeatureConfig(data=data, frontal_run=str(shipped / "weights" / "joint.pt"),
                                   lateral_run=str(runs["lateral"]), out=str(root / "features" / "x.npz"), threads=1))
    bare_head = run_joint(JointConfig(features=str(feats), run_dir=str(root / "joint_again"), readouts=False,
                                      threads=1))
    ship(shipped / "weights" / "frontal.pt", runs["lateral"], bare_head, "cpu", resources=shipped)
    again = json.loads((shipped / "manifest.json").read_text())["artefacts"]["weights/frontal.pt"]
    assert again["runs"][0] == entries["weights/frontal.pt"]["runs"][0] == str(runs["frontal"])
    assert again["run_commit"] == entries["weights/frontal.pt"]["run_commit"] and "readout" not in again
    refiled = torch.load(shipped / "weights" / "frontal.pt", weights_only=True)
    assert not refiled["args"]["readout"] and not any(k.startswith("readout") for k in refiled["state_dict"])
    for k, v in torch.load(runs["frontal"] / "ckpt.pt", weights_only=True)["model"].items():
        assert torch.equal(refiled["state_dict"][k], v), k
    before = (shipped / "weights" / "joint.pt").read_bytes()
    with pytest.raises(SystemExit, match="trained with the cpu preset, not 'paper'"):  # (it was recorded as given)
        ship(runs["frontal"], runs["lateral"], joint, "paper", resources=shipped)
    assert (shipped / "weights" / "joint.pt").read_bytes() == before
    ship(runs["frontal"], runs["lateral"], joint, "", resources=shipped)  # (the runs' own preset)
    assert json.loads((shipped / "manifest.json").read_text())["artefacts"]["weights/joint.pt"]["preset"] == "cpu"
    ship(runs["frontal"], runs["lateral"], joint, "cpu", resources=shipped)  # (as the rest of the test had it)
    p = Predictor.load(root / "weights")
    assert p.info["preset"] == "cpu" and p.joint.args.front_mirror and p.joint.args.profiles and p.joint.args.outline
    # the branches' files carry the readouts; the single-view nets predict through them
    assert p.frontal.args.readout and p.frontal.args.readout_mirror and p.lateral.args.readout
    assert not p.lateral.args.readout_mirror
    framed = {v: MaskDataset(data, 0, views=(v,), limit=1)[0][0][0].numpy() for v in ("front", "lateral")}

    def read_out(branch, z):  # the readout over its standardized, clipped inputs, written out
        return branch.readout(((z - branch.readout_shift) / branch.readout_scale).clamp(-STANDARDIZED_CLIP,
                                                                                        STANDARDIZED_CLIP))

    with torch.no_grad():
        for net, view, branch in (("frontal", "front", p.frontal), ("lateral", "lateral", p.lateral)):
            c, used = p.predict_inputs(framed["front"] if view == "front" else None,
                                       framed["lateral"] if view == "lateral" else None, net)
            t = torch.from_numpy(framed[view])[None, None]
            d = front_descriptors(branch, t) if view == "front" else branch.descriptor(t)
            z = torch.cat([d, mask_profiles(t), mask_outline(t)], 1)
            want = (read_out(branch, z) * p._sigma)[0].numpy()
            if view == "front":  # and the mirror image's reading (its descriptors swapped), mirrored back
                tm = t.flip(-1)
                zm = torch.cat([d[:, 512:], d[:, :512], mask_profiles(tm), mask_outline(tm)], 1)
                wm = (read_out(branch, zm) * p._sigma)[0].numpy()
                want = (want + p.space.mirror(wm)) / 2
            assert used == net
            np.testing.assert_allclose(c, want, atol=1e-4, rtol=1e-4)
    # a joint run without them (or one from before them): the branches keep their own heads
    bare = run_joint(JointConfig(features=str(feats), run_dir=str(root / "joint_bare"), readouts=False, threads=1))
    assert "readouts" not in torch.load(bare / "ckpt.pt", weights_only=True)
    export_weights(runs["frontal"], runs["lateral"], bare, root / "weights_bare", "cpu")
    q = Predictor.load(root / "weights_bare")
    assert not q.frontal.args.readout and not q.lateral.args.readout and not q.reads_mirror("lateral")
    assert q.predict_inputs(framed["front"], None, "frontal")[0].shape == (50,)
    report = evaluate(EvalConfig(weights=str(root / "weights"), data=data, population=str(root / "population.npz"),
                                 out_dir=str(root / "eval"), figures_dir=str(root / "eval"), synthetic_limit=20,
                                 realworld_limit=12, threads=1))
    rw = report["splits"]["realworld"]
    for route in ("clean", "hand_drawn", "other_renderer"):
        for net in ("frontal", "lateral", "joint"):
            s = rw["routes"][route][net]
            assert np.isfinite(s["rmse_ii"]["mean"]) and s["rmse_i"]["mean"] >= s["rmse_ii"]["mean"]
    # The real-world bodies here are body-space bodies, so the PCA floor is ~0.
    assert rw["pca_floor"]["rmse_ii"]["mean"] < 0.1 < rw["mean_body"]["rmse_ii"]["mean"]
    assert (root / "eval" / "error_hist.png").exists()
    assert (root / "eval" / "heatmap_joint.png").exists()
    assert "| clean | joint |" in (root / "eval" / "tables.md").read_text()
    saved = json.loads((root / "eval" / "report.json").read_text())
    assert saved["splits"]["realworld"]["n_bodies"] == 12
    # what evaluated them: the commit and the settings
    assert saved["evaluation"]["commit"] and saved["evaluation"]["config"]["realworld_limit"] == 12
    # The synthetic sample is drawn across the split's schemes, and reported per scheme.
    syn = saved["splits"]["synthetic_test"]
    assert syn["n_bodies"] == 20
    per_scheme = syn["routes"]["clean"]["joint"]["per_scheme_mm"]
    assert len(per_scheme) >= 2 and all(np.isfinite(v) for v in per_scheme.values())


def test_a_cut_off_branch_resumes_to_the_same_weights_and_another_run_is_refused(tiny, tmp_path):
    from training.train import EXIT_INCOMPLETE, BranchConfig, export_weights, run_branch

    root, _ = tiny
    cfg = dict(view="frontal", data=str(root / "dataset"), epochs=2, batch=16, val_every=1000, val_limit=8,
               workers=0, threads=1, warmup_steps=2)
    full = run_branch(BranchConfig(run_dir=str(tmp_path / "full"), **cfg))
    cut = tmp_path / "cut"
    with pytest.raises(SystemExit) as stopped:  # cut off in its first epoch
        run_branch(BranchConfig(run_dir=str(cut), max_steps=3, **cfg))
    assert stopped.value.code == EXIT_INCOMPLETE
    with pytest.raises(SystemExit, match="stopped at step 3"):  # an unfinished branch is not exported
        export_weights(cut, cut, cut, tmp_path / "w", "cpu")
    with pytest.raises(SystemExit, match="another run.*lr"):  # nor resumed with other settings
        run_branch(BranchConfig(run_dir=str(cut), **{**cfg, "lr": 5e-4}))
    with pytest.raises(SystemExit, match="perturbation_streams"):  # (one stream of perturbations a loader worker)
        run_branch(BranchConfig(run_dir=str(cut), **{**cfg, "workers": 2}))
    run_branch(BranchConfig(run_dir=str(cut), **cfg))  # resumed: the same data order and perturbations
    a = torch.load(full / "ckpt.pt", weights_only=True)
    b = torch.load(cut / "ckpt.pt", weights_only=True)
    assert a["step"] == b["step"] == a["total"]
    for k, v in a["model"].items():
        assert torch.equal(v, b["model"][k]), k


def test_a_ctrl_c_stops_a_branch_at_a_step_saved_and_it_resumes_to_the_same_weights(tiny, tmp_path, monkeypatch,
                                                                                      capsys):
    """A Ctrl-C used to end training with a traceback and nothing saved since the last validation; a branch
    trained to its end and started again said it resumed; the bar redrew every step in a log."""
    import re
    import signal

    import training.train as train
    from training.train import EXIT_INCOMPLETE, BranchConfig, run_branch

    root, _ = tiny
    cfg = dict(view="frontal", data=str(root / "dataset"), epochs=1, batch=16, val_every=1000, val_limit=8,
               workers=0, threads=1, warmup_steps=2)
    full = run_branch(BranchConfig(run_dir=str(tmp_path / "full"), **cfg))
    err = capsys.readouterr().err
    assert len(re.findall(r"\d+/\d+ \[", err)) <= 3, "the bar draws at its own pace (30 s) in a log, not each step"
    real_loss, calls = train.shape_loss, []

    def ctrl_c_in_step_3(*args):
        calls.append(1)
        if len(calls) == 3:
            os.kill(os.getpid(), signal.SIGINT)
        return real_loss(*args)

    monkeypatch.setattr(train, "shape_loss", ctrl_c_in_step_3)
    before = signal.getsignal(signal.SIGINT)
    cut = tmp_path / "cut"
    code = _exit_code_of_a_ctrl_c(lambda: run_branch(BranchConfig(run_dir=str(cut), **cfg)), "the training unsaved")
    monkeypatch.setattr(train, "shape_loss", real_loss)
    assert code == EXIT_INCOMPLETE and signal.getsignal(signal.SIGINT) is before
    assert "stopped at step 3/" in capsys.readouterr().err
    assert torch.load(cut / "ckpt.pt", weights_only=True)["step"] == 3, "saved at the step it stopped at"
    run_branch(BranchConfig(run_dir=str(cut), **cfg))
    a, b = (torch.load(d / "ckpt.pt", weights_only=True) for d in (full, cut))
    for k, v in a["model"].items():
        assert torch.equal(v, b["model"][k]), k
    record, saved = (cut / "config.json").read_text(), (cut / "ckpt.pt").stat().st_mtime_ns
    capsys.readouterr()
    run_branch(BranchConfig(run_dir=str(cut), **cfg))
    out = capsys.readouterr().out
    assert "trained to its end already" in out and "resuming" not in out
    assert (cut / "config.json").read_text() == record and (cut / "ckpt.pt").stat().st_mtime_ns == saved


def test_a_sigterm_stops_the_branch_command_as_a_ctrl_c_does(tiny, tmp_path):
    """A SIGTERM (a job manager's, `kill`) killed the training unsaved."""
    from training.train import EXIT_INCOMPLETE

    root, _ = tiny
    script = ("import os, signal, sys\n"
              "import training.train as train\n"
              "real, calls = train.shape_loss, []\n"
              "def loss(*a):\n"
              "    calls.append(1)\n"
              "    if len(calls) == 4:\n"
              "        os.kill(os.getpid(), signal.SIGTERM)\n"
              "    return real(*a)\n"
              "train.shape_loss = loss\n"
              "from training.__main__ import main\n"
              "raise SystemExit(main(sys.argv[1:]))\n")
    run = tmp_path / "run"
    done = subprocess.run([sys.executable, "-c", script, "train-branch", "--view=lateral", f"--data={root / 'dataset'}",
                           f"--run_dir={run}", "--epochs=1", "--batch=16", "--val_limit=8", "--workers=0",
                           "--threads=1", "--warmup_steps=2"], capture_output=True, text=True, timeout=120,
                          env={**os.environ, "PYTHONPATH": str(REPO)})
    assert done.returncode == EXIT_INCOMPLETE, done.stderr[-2000:]
    assert "stopped at step 4/" in done.stderr and "SIGTERM" in done.stderr and "Traceback" not in done.stderr
    assert torch.load(run / "ckpt.pt", weights_only=True)["step"] == 4


def test_an_interrupted_stage_command_says_so_in_one_line(monkeypatch, capsys):
    import training.dataset
    from training.__main__ import main

    def interrupted(cfg):
        raise KeyboardInterrupt

    monkeypatch.setattr(training.dataset, "run", interrupted)
    try:
        code = main(["render"])
    except KeyboardInterrupt:
        pytest.fail("a Ctrl-C ends the command with a traceback")
    err = capsys.readouterr().err
    assert code == 130 and err.count("\n") == 1 and "interrupted" in err


def test_a_cut_off_input_file_is_named_with_the_stage_that_makes_it_again(tiny, tmp_path):
    """A features file, a meta.npz or a mask shard cut off (a copy stopped part-way) gave a zipfile or mmap
    traceback; render started again on the folder kept the cut-off shard (it checked only that it was there)."""
    import shutil

    from training.dataset import MaskDataset, RenderConfig, run
    from training.train import FeatureConfig, JointConfig, _features_made_from, run_joint

    feats = _synthetic_features(tmp_path / "features.npz", n_train=100, n_test=20)
    cut = tmp_path / "cut.npz"
    cut.write_bytes(feats.read_bytes()[: feats.stat().st_size // 2])
    with pytest.raises(ShapeMaskError, match="cut.npz is cut off or not a features file.*run extract-features again"):
        run_joint(JointConfig(features=str(cut), run_dir=str(tmp_path / "joint"), threads=1))
    assert _features_made_from(cut) is None, "a features file cut off is extracted again"
    root, _ = tiny
    data = tmp_path / "dataset"
    shutil.copytree(root / "dataset", data)
    shard = data / "masks_001.npy"
    whole = shard.read_bytes()
    shard.write_bytes(whole[: len(whole) // 2])
    with pytest.raises(ShapeMaskError, match="masks_001.npy is cut off.*run render again"):
        MaskDataset(data, 0)
    made = run(RenderConfig(bodies=str(root / "bodies.npz"), population=str(root / "population.npz"),
                            out_dir=str(data), render_rows=240, shard_size=64))
    assert made["rendered_now"] == 64 and shard.read_bytes() == whole, "the cut-off shard, and it alone, made again"
    meta = data / "meta.npz"
    meta.write_bytes(meta.read_bytes()[:1000])
    with pytest.raises(ShapeMaskError, match="meta.npz is cut off.*run render again"):
        MaskDataset(data, 0)


def test_a_run_record_a_checkpoint_and_a_dataset_stay_tied_together(tiny, tmp_path):
    """A refused resume leaves the run's record as it was; a resumed run keeps the commit it began at; a branch
    stopped early is no input for the descriptors; masks rendered otherwise under the same path are not resumed
    on; a split smaller than one batch is refused (it used to spin for ever)."""
    import shutil

    from training.train import BranchConfig, FeatureConfig, run_branch, run_features

    root, _ = tiny
    data = tmp_path / "dataset"
    shutil.copytree(root / "dataset", data)
    cfg = dict(view="frontal", data=str(data), epochs=1, batch=16, val_every=1000, val_limit=8, workers=0, threads=1,
               warmup_steps=2)
    cut = tmp_path / "cut"
    with pytest.raises(SystemExit):
        run_branch(BranchConfig(run_dir=str(cut), max_steps=2, **cfg))
    record = json.loads((cut / "config.json").read_text())
    with pytest.raises(SystemExit, match="another run.*lr"):
        run_branch(BranchConfig(run_dir=str(cut), **{**cfg, "lr": 5e-4}))
    assert json.loads((cut / "config.json").read_text()) == record, "the refused run's settings are not recorded"
    with pytest.raises(SystemExit, match="stopped at step 2"):
        run_features(FeatureConfig(data=str(data), frontal_run=str(cut), lateral_run=str(cut),
                                   out=str(tmp_path / "f.npz"), threads=1))
    key = data / "render_key.json"
    rendered = json.loads(key.read_text())
    key.write_text(json.dumps({**rendered, "render_rows": rendered["render_rows"] + 1}))
    with pytest.raises(SystemExit, match="how the dataset's masks were rendered changed .render_rows"):
        run_branch(BranchConfig(run_dir=str(cut), **cfg))
    key.write_text(json.dumps(rendered))  # (the same key, written otherwise)
    with open(cut / "log.csv", "a") as fh:  # as a run killed after logging step 50, its checkpoint at step 2
        fh.write("50,1e-3,0.1,0.5,,9\n")
    run_branch(BranchConfig(run_dir=str(cut), **cfg))
    steps = [int(line.split(",")[0]) for line in (cut / "log.csv").read_text().splitlines()[1:]]
    assert steps == sorted(set(steps)), "no step logged twice"
    resumed = json.loads((cut / "config.json").read_text())
    assert resumed["commit"] == record["commit"] and len(resumed["resumed_at"]) == 1
    with pytest.raises(SystemExit, match="fewer than one batch"):
        run_branch(BranchConfig(run_dir=str(tmp_path / "big"), **{**cfg, "batch": 4096}))
    # the same run started twice: the second is refused while the first holds the folder
    (tmp_path / "busy").mkdir()
    holder = subprocess.Popen([sys.executable, "-c", "import fcntl, sys, time; fh = open(sys.argv[1], 'w'); "
                               "fcntl.flock(fh, fcntl.LOCK_EX); print('held', flush=True); time.sleep(60)",
                               str(tmp_path / "busy" / ".lock")], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(SystemExit, match="being trained by another process"):
            run_branch(BranchConfig(run_dir=str(tmp_path / "busy"), **cfg))
    finally:
        holder.kill()
        holder.wait()


def test_all_keeps_a_stage_done_with_the_same_settings_and_makes_it_again_otherwise(tmp_path, capsys):
    from training.pipeline import _done, _mark_done

    out = tmp_path / "augment"
    out.mkdir()
    bodies = out / "bodies.npz"
    key = {"config": {"n_gan": 15000, "levels": (1.0, 2.0)}, "population_sha256": "abc"}
    assert not _done(out, "augment", key, (bodies,))  # never run
    bodies.write_bytes(b"x")
    _mark_done(out, "augment", key, (bodies,))
    assert _done(out, "augment", key, (bodies,)) and "kept" in capsys.readouterr().out
    assert not _done(out, "augment", {**key, "population_sha256": "def"}, (bodies,)), "other input"
    # the stage run alone since, into the same folder: its output is another (it was kept, stale)
    bodies.write_bytes(b"y")
    assert not _done(out, "augment", key, (bodies,)) and "changed since" in capsys.readouterr().out
    bodies.unlink()
    assert not _done(out, "augment", key, (bodies,)), "its output is gone"
    # (the space stage's outputs are more than the body space: a population gone is made again)
    bodies.write_bytes(b"x")
    assert not _done(out, "augment", key, (bodies, out / "population.npz"))
    (out / ".augment_done.json").write_text("{cut")
    assert not _done(out, "augment", key, (bodies,))


@pytest.mark.parametrize("flag, ships, figures", [("--ship=false", False, "runs/eval"), (None, True, "docs/figures")])
def test_a_run_that_ships_nothing_leaves_the_shipped_figures_alone(flag, ships, figures, monkeypatch):
    """``all --ship=false`` used to write its figures over docs/figures, which shows the shipped weights."""
    import training.evaluate
    import training.pipeline
    import training.train

    calls = {}
    for name in ("run_features", "run_joint", "export_weights"):
        monkeypatch.setattr(training.train, name, lambda *a, **k: None)
    monkeypatch.setattr(training.evaluate, "run", lambda cfg: calls.setdefault("evaluate", cfg))
    monkeypatch.setattr(training.pipeline, "ship", lambda *a: calls.setdefault("ship", a))
    training.pipeline.run_all(["--preset=full", "--from=joint"] + ([flag] if flag else []))
    assert calls["evaluate"].figures_dir == figures and calls["evaluate"].out_dir == "runs/eval"
    assert ("ship" in calls) == ships


def test_the_stage_command_refuses_what_it_cannot_do_with_a_message(tmp_path, capsys, monkeypatch):
    from training.__main__ import main

    with pytest.raises(SystemExit, match="unknown option --bogus for ShipConfig"):  # (it used to drop them)
        main(["ship", "--frontal-run=runs/x", "--bogus=1"])
    with pytest.raises(SystemExit, match="no such file"):
        main(["train-joint", f"--features={tmp_path / 'missing.npz'}", f"--run_dir={tmp_path / 'j'}"])
    assert not (tmp_path / "j" / "config.json").exists(), "a refused run records nothing"
    assert main(["evaluate", f"--weights={tmp_path / 'none'}", f"--out_dir={tmp_path / 'e'}"]) == 2
    assert "error" in capsys.readouterr().err
    # a word that is no boolean, a value of another type, a TOML key that is no option: refused (``--ship=ture``
    # was false, a TOML key went on to a TypeError), and nothing runs
    with pytest.raises(SystemExit, match="--ship=ture: expected --ship=true or --ship=false"):
        main(["all", "--ship=ture"])
    with pytest.raises(SystemExit, match="--ridge=abc: not a float"):
        main(["train-joint", "--ridge=abc"])
    (tmp_path / "c.toml").write_text("ridge = 0.1\nbogus = 1\n")
    with pytest.raises(SystemExit, match="unknown option .*c.toml: bogus for JointConfig"):
        main(["train-joint", f"--config={tmp_path / 'c.toml'}"])
    (tmp_path / "c.toml").write_text("linear = 3\n")
    with pytest.raises(SystemExit, match="linear = 3: expected bool"):
        main(["train-joint", f"--config={tmp_path / 'c.toml'}"])
    for line, says in (('out_dir = 5', "expected str"), ("segmerge_subspaces = [50.7]", "expected int"),
                       ("segmerge_levels = 1.5", "expected a list"), ('segmerge_levels = ["x"]', "could not convert")):
        (tmp_path / "c.toml").write_text(line + "\n")
        with pytest.raises(SystemExit, match=says):
            main(["augment", f"--config={tmp_path / 'c.toml'}"])
    with pytest.raises(SystemExit, match="--segmerge_levels=a,b: not a tuple"):
        main(["augment", "--segmerge_levels=a,b"])
    # every stage lists its options
    assert main(["render", "--help"]) == 0 and "--render_rows=480" in capsys.readouterr().out
    assert main(["all", "--help"]) == 0 and "--from" in capsys.readouterr().out
    # a typo in --eval_report removed the shipped report and shipped the weights anyway
    res = tmp_path / "res"
    res.mkdir()
    (res / "eval_report.json").write_text("{}")
    from training.pipeline import ship

    with pytest.raises(ShapeMaskError, match="no such file; nothing was shipped"):
        ship(tmp_path / "f", tmp_path / "l", tmp_path / "j", "cpu", tmp_path / "typo.json", resources=res)
    assert (res / "eval_report.json").exists() and not (res / "weights").exists()
    # a missing dataset is named as missing (it read as one "of the 'paper' layout")
    assert main(["evaluate", f"--data={tmp_path / 'nope'}", f"--out_dir={tmp_path / 'e2'}"]) == 2
    assert "no rendered dataset there" in capsys.readouterr().err and not (tmp_path / "e2").exists()
    # the space stage without anny: the message, no traceback, no record
    monkeypatch.setitem(sys.modules, "anny", None)
    assert main(["space", f"--out_dir={tmp_path / 'sp'}"]) == 2
    assert "setup.sh --train" in capsys.readouterr().err and not (tmp_path / "sp" / "config.json").exists()
    monkeypatch.setenv("WORLD_SIZE", "2")
    assert main(["render"]) == 2 and "only train-branch runs under torchrun" in capsys.readouterr().err


def test_a_branch_fine_tunes_from_a_shipped_weights_file_on_hand_drawn_like_masks(tiny, tmp_path):
    """``--init resources/weights/frontal.pt`` starts from the shipped branch (its readout left out), another
    view's or the joint head's file is refused; ``--hand_drawn_share`` makes that share of the training masks
    through the evaluation's hand-drawn-like route, and 0 leaves the training perturbations as they were."""
    from training.dataset import MaskDataset
    from training.train import BranchConfig, FeatureConfig, _init_state, branch_args, run_branch, run_features

    root, _ = tiny

    def run_lateral(where):
        return run_branch(BranchConfig(view="lateral", data=str(root / "dataset"), run_dir=str(where / "lat"),
                                       epochs=0.2, batch=16, val_every=1000, val_limit=8, workers=0, threads=1))

    shipped = torch.load(REPO / "resources/weights/frontal.pt", weights_only=True)
    state = _init_state(REPO / "resources/weights/frontal.pt", branch_args("cpu", "front"), "frontal")
    assert state and not any(k.startswith("readout") for k in state)
    for k, v in state.items():
        assert torch.equal(v, shipped["state_dict"][k]), k
    cfg = dict(view="frontal", data=str(root / "dataset"), epochs=1, batch=16, val_every=1000, val_limit=8,
               workers=0, threads=1, warmup_steps=2, max_steps=2)
    for bad, why in (("lateral.pt", "not a frontal branch"), ("joint.pt", "not a frontal branch")):
        with pytest.raises(SystemExit, match=why):
            run_branch(BranchConfig(run_dir=str(tmp_path / bad), init=f"resources/weights/{bad}", **cfg))
    (tmp_path / "junk.pt").write_bytes(b"not torch")
    with pytest.raises(SystemExit, match="not a branch run folder nor a weights file"):
        run_branch(BranchConfig(run_dir=str(tmp_path / "junk"), init=str(tmp_path / "junk.pt"), **cfg))
    torch.save({**shipped, "body_space_sha256": "0" * 64}, tmp_path / "other_space.pt")
    with pytest.raises(SystemExit, match="another body space"):
        run_branch(BranchConfig(run_dir=str(tmp_path / "other"), init=str(tmp_path / "other_space.pt"), **cfg))
    with pytest.raises(SystemExit, match="hand_drawn_share"):
        run_branch(BranchConfig(run_dir=str(tmp_path / "share"), hand_drawn_share=1.5, **cfg))
    # fine-tuned from the shipped file on half hand-drawn-like masks, then its descriptors: the copies'
    # masks through the route (extract-features --hand_drawn_share), the clean rows the same
    run = run_branch(BranchConfig(run_dir=str(tmp_path / "ft"), init="resources/weights/frontal.pt",
                                  hand_drawn_share=0.5, **{**cfg, "max_steps": 0, "epochs": 0.3}))
    ck = torch.load(run / "ckpt.pt", weights_only=True)
    assert ck["step"] == ck["total"] > 0 and ck["config"]["hand_drawn_share"] == 0.5
    feats = {share: np.load(run_features(FeatureConfig(
        data=str(root / "dataset"), frontal_run=str(run), lateral_run=str(run_lateral(tmp_path)), limit=12,
        out=str(tmp_path / f"f{share}.npz"), threads=1, hand_drawn_share=share))) for share in (0.0, 1.0)}
    n = len(feats[0.0]["train_front"]) // 2  # the clean rows, then the perturbed copy's
    for k in ("train_front", "train_lateral_outline"):
        np.testing.assert_array_equal(feats[0.0][k][:n], feats[1.0][k][:n])
        assert not np.array_equal(feats[0.0][k][n:], feats[1.0][k][n:])

    def inputs(share):
        ds = MaskDataset(root / "dataset", 0, views=("front",), perturb=7, hand_drawn_share=share)
        return np.stack([ds[i][0].numpy() for i in range(24)])

    plain = MaskDataset(root / "dataset", 0, views=("front",), perturb=7)
    np.testing.assert_array_equal(inputs(0.0), np.stack([plain[i][0].numpy() for i in range(24)]))
    clean = np.stack([MaskDataset(root / "dataset", 0, views=("front",))[i][0].numpy() for i in range(24)])
    changed = lambda x: (np.abs(x - clean).reshape(len(x), -1).max(axis=1) > 0.5).mean()  # noqa: E731
    # the route leaves no mask clean (but for the rare draw that changes nothing); the training perturbations
    # leave a quarter of them clean (p_clean 0.25)
    assert changed(inputs(1.0)) > 0.9 and changed(inputs(1.0)) > changed(inputs(0.0))


def test_a_whole_lateral_layout_goes_from_the_render_to_the_weights_and_is_never_mixed(tiny, tmp_path):
    """``--lateral_layout=whole``: the dataset, the lateral branch, the features, the joint head and the
    weights all say which lateral masks they hold or read; a stage refuses another layout's inputs."""
    from training.dataset import MaskDataset, RenderConfig, lateral_layout_of, run
    from training.evaluate import EvalConfig, run as evaluate
    from training.train import BranchConfig, FeatureConfig, JointConfig, export_weights, run_branch, run_features, run_joint

    from shapemask_studio.core.errors import ShapeMaskError

    root, _ = tiny
    common = dict(bodies=str(root / "bodies.npz"), population=str(root / "population.npz"), render_rows=240,
                  shard_size=64)
    paper, whole = tmp_path / "paper", tmp_path / "whole"
    for layout, out in (("paper", paper), ("whole", whole)):
        assert run(RenderConfig(out_dir=str(out), lateral_layout=layout, **common))["lateral_layout"] == layout
        assert lateral_layout_of(out) == layout
    (tmp_path / "old").mkdir()  # a dataset rendered before the option: the paper's layout
    (tmp_path / "old" / "manifest.json").write_text(json.dumps({"bodies": 210, "store_px": 256}))
    assert lateral_layout_of(tmp_path / "old") == "paper"
    paper_ds, whole_ds = MaskDataset(paper, 0), MaskDataset(whole, 0)
    assert whole_ds.lateral_layout == "whole"
    for i in range(5):  # the same bodies and frontal masks; the side silhouette now holds the arms too
        np.testing.assert_array_equal(paper_ds.mask(i, "front"), whole_ds.mask(i, "front"))
        assert whole_ds.mask(i, "lateral").sum() > paper_ds.mask(i, "lateral").sum()
    with pytest.raises(ValueError, match="unknown lateral layout"):
        run(RenderConfig(out_dir=str(tmp_path / "bad"), lateral_layout="sideways", **common))

    branch = dict(epochs=1, batch=16, val_every=1000, val_limit=8, workers=0, threads=1, warmup_steps=2)
    runs = {(view, "paper"): run_branch(BranchConfig(view=view, data=str(paper),
                                                     run_dir=str(tmp_path / f"{view}_paper"), **branch))
            for view in ("frontal", "lateral")}
    # the whole layout's lateral branch fine-tuned from the paper layout's (--init), not from random init
    runs["lateral", "whole"] = run_branch(BranchConfig(view="lateral", data=str(whole), run_dir=str(tmp_path / "lw"),
                                                       init=str(runs["lateral", "paper"]), **branch))
    ck = torch.load(runs["lateral", "whole"] / "ckpt.pt", weights_only=True)
    assert ck["lateral_layout"] == "whole" and ck["config"]["init"] == str(runs["lateral", "paper"])
    assert "lateral_layout" not in torch.load(runs["frontal", "paper"] / "ckpt.pt", weights_only=True)
    with pytest.raises(SystemExit, match="another network"):  # a frontal branch cannot start a lateral one
        run_branch(BranchConfig(view="lateral", data=str(whole), run_dir=str(tmp_path / "bad_init"),
                                init=str(runs["frontal", "paper"]), **branch))
    with pytest.raises(SystemExit, match="another run"):  # a paper-layout run is not resumed on whole-layout data
        run_branch(BranchConfig(view="lateral", data=str(whole), run_dir=str(runs["lateral", "paper"]), **branch))
    feats = {}
    for layout, data in (("paper", paper), ("whole", whole)):
        feats[layout] = run_features(FeatureConfig(
            data=str(data), frontal_run=str(runs["frontal", "paper"]), lateral_run=str(runs["lateral", layout]),
            out=str(tmp_path / f"features_{layout}.npz"), threads=1,
            reuse_front=str(tmp_path / "features_paper.npz") if layout == "whole" else ""))
    with pytest.raises(SystemExit, match="'paper' layout.*holds the 'whole' layout"):
        run_features(FeatureConfig(data=str(whole), frontal_run=str(runs["frontal", "paper"]),
                                   lateral_run=str(runs["lateral", "paper"]), out=str(tmp_path / "mixed.npz"), threads=1))
    fp, fw = np.load(feats["paper"]), np.load(feats["whole"])
    assert str(fw["lateral_layout"]) == "whole" and str(fp["lateral_layout"]) == "paper"
    for k in ("train_front", "train_front_mirror", "train_front_outline", "test_front_profile", "realworld_target"):
        np.testing.assert_array_equal(fw[k], fp[k])  # the frontal columns reused as they were
    assert not np.array_equal(fw["train_lateral_outline"], fp["train_lateral_outline"])
    few = tmp_path / "few.npz"  # other rows than this run's: refused, not mixed in
    np.savez(few, **{k: (fp[k][:3] if fp[k].ndim else fp[k]) for k in fp.files})
    with pytest.raises(SystemExit, match="does not hold this run's train rows"):
        run_features(FeatureConfig(data=str(whole), frontal_run=str(runs["frontal", "paper"]),
                                   lateral_run=str(runs["lateral", "whole"]), out=str(tmp_path / "f.npz"), threads=1,
                                   reuse_front=str(few)))
    # the lateral columns reused where only the frontal branch changed (here the same one: every column as
    # extracting them all gives); a file of other masks (another seed), of the other layout, or both views
    # reused: refused
    whole_run = dict(data=str(whole), frontal_run=str(runs["frontal", "paper"]), lateral_run=str(runs["lateral", "whole"]),
                     threads=1)
    fa = np.load(run_features(FeatureConfig(out=str(tmp_path / "again.npz"), reuse_lateral=str(feats["whole"]),
                                            **whole_run)))
    assert json.loads(str(fa["extract_config"]))["reuse_lateral"] == str(feats["whole"])
    for k in set(fw.files) - {"extract_config", "made_from"}:  # (how each was made differs)
        np.testing.assert_array_equal(fa[k], fw[k])
    for reuse, match in ((dict(reuse_lateral=str(feats["whole"]), seed=1), r"other settings \(seed 0, this run 1\)"),
                         (dict(reuse_lateral=str(feats["paper"])), "'paper' layout, .* the 'whole' one"),
                         (dict(reuse_lateral=str(feats["whole"]), reuse_front=str(feats["whole"])), "nothing to extract"),
                         (dict(reuse_lateral=str(tmp_path / "none.npz")), "no features file")):
        with pytest.raises(SystemExit, match=match):
            run_features(FeatureConfig(out=str(tmp_path / "refused.npz"), **reuse, **whole_run))
    joints = {layout: run_joint(JointConfig(features=str(feats[layout]), run_dir=str(tmp_path / f"joint_{layout}"),
                                            threads=1)) for layout in feats}
    with pytest.raises(SystemExit, match="'paper' layout.*'whole' layout"):
        export_weights(runs["frontal", "paper"], runs["lateral", "whole"], joints["paper"], tmp_path / "w_mixed", "cpu")
    export_weights(runs["frontal", "paper"], runs["lateral", "whole"], joints["whole"], tmp_path / "w_whole", "cpu")
    p = Predictor.load(tmp_path / "w_whole")
    assert p.lateral_layout == "whole" and p.info["lateral_layout"] == "whole"
    assert p.renderer.lateral_layout == "whole" and len(p.renderer.lateral) == len(p.space.faces)
    # hand-mixed files (a paper-layout joint head beside a whole-layout lateral branch): a clear error
    export_weights(runs["frontal", "paper"], runs["lateral", "paper"], joints["paper"], tmp_path / "w_paper", "cpu")
    import shutil

    shutil.copy(tmp_path / "w_paper" / "joint.pt", tmp_path / "w_whole" / "joint.pt")
    with pytest.raises(ShapeMaskError, match="different trainings"):
        Predictor.load(tmp_path / "w_whole")
    with pytest.raises(SystemExit, match="'paper' layout, .* holds the 'whole' layout"):
        evaluate(EvalConfig(weights=str(tmp_path / "w_paper"), data=str(whole), population=str(root / "population.npz"),
                            out_dir=str(tmp_path / "eval"), figures_dir=str(tmp_path / "eval"), threads=1))


def _synthetic_features(path: Path, n_train: int = 600, n_test: int = 100) -> Path:
    """A features file as extract-features writes it (both frontal readings, the lateral descriptor, both views'
    profiles and outline readings), of random inputs whose targets are a noisy linear function of them."""
    from shapemask_studio.core.nets import DESCRIPTOR, OUTLINE, PROFILE

    rng = np.random.default_rng(0)
    widths = {"front": DESCRIPTOR, "front_mirror": DESCRIPTOR, "lateral": DESCRIPTOR, "front_profile": PROFILE,
              "lateral_profile": PROFILE, "front_outline": OUTLINE, "lateral_outline": OUTLINE}
    mix = {k: rng.normal(0, 0.05, (w, 50)) for k, w in widths.items()}
    out = {}
    for split, n in (("train", n_train), ("test", n_test)):
        cols = {k: rng.random((n, w)).astype(np.float32) for k, w in widths.items()}
        out.update({f"{split}_{k}": v for k, v in cols.items()})
        target = sum(v @ mix[k] for k, v in cols.items())
        out[f"{split}_target"] = (target - target.mean(0) + rng.normal(0, 0.1, target.shape)).astype(np.float32)
    out["train_base"] = np.arange(n_train) < 50
    np.savez(path, **out)
    return path


def test_the_manifest_records_the_joint_head_that_is_there_not_a_later_runs_config(tmp_path):
    """A train-joint run killed before it saved its head leaves its config.json over the head's run: ship
    recorded that config (another ridge, other epochs) for the head it shipped."""
    from training.config import write_run_record
    from training.pipeline import _joint_record
    from training.train import JointConfig, run_joint

    cfg = JointConfig(features=str(_synthetic_features(tmp_path / "features.npz")), run_dir=str(tmp_path / "joint"),
                      residual_epochs=1, batch=64, threads=1, profiles=False, readouts=False)
    run = run_joint(cfg)
    assert _joint_record(run)["config"]["ridge"] == cfg.ridge
    write_run_record(run, "train-joint", dataclasses.replace(cfg, ridge=0.5, residual_epochs=400))  # (then killed)
    record = _joint_record(run)
    assert record["config"]["ridge"] == cfg.ridge and record["config"]["residual_epochs"] == 1
    assert record["commit"] != "unknown"


def test_a_cut_off_joint_fit_resumes_to_the_same_head(tmp_path, monkeypatch, capsys):
    """The residual MLP's epochs are saved as it trains: a fit cut off after its second epoch goes on from
    there to the same head and log as one not cut off, and leaves no partial fit behind; a partial fit of
    other settings is set aside, not resumed. A Ctrl-C in an epoch stops it saved (it used to end with a
    traceback); a resumed fit keeps its commit in its record (it lost it); a head fitted already with the same
    settings to the same features is kept (it was fitted again)."""
    import signal

    import training.train as train
    from training.train import JOINT_PARTIAL, JointConfig, run_joint

    feats = _synthetic_features(tmp_path / "features.npz")
    cfg = dict(features=str(feats), residual_epochs=4, batch=64, threads=1,
               profiles=False, readouts=False)  # (the descriptors alone: small solves)
    full = run_joint(JointConfig(run_dir=str(tmp_path / "full"), **cfg))
    assert not (full / JOINT_PARTIAL).exists()

    real_save = train.save_atomic

    def killed_after_two_epochs(obj, path):
        real_save(obj, path)
        if path.name == JOINT_PARTIAL and obj["epoch"] == 2:
            raise KeyboardInterrupt

    monkeypatch.setattr(train, "save_atomic", killed_after_two_epochs)
    cut = tmp_path / "cut"
    with pytest.raises(KeyboardInterrupt):
        run_joint(JointConfig(run_dir=str(cut), **cfg))
    monkeypatch.setattr(train, "save_atomic", real_save)
    assert (cut / JOINT_PARTIAL).is_file() and not (cut / "ckpt.pt").exists()
    capsys.readouterr()
    run_joint(JointConfig(run_dir=str(cut), **cfg))
    assert "resumed after epoch 2 of 4" in capsys.readouterr().out
    a, b = (torch.load(d / "ckpt.pt", weights_only=True) for d in (full, cut))
    for k, v in a["model"].items():
        assert torch.equal(v, b["model"][k]), k
    assert (full / "log.csv").read_text() == (cut / "log.csv").read_text(), "each epoch logged once"
    assert not (cut / JOINT_PARTIAL).exists()

    assert len(json.loads((cut / "config.json").read_text()).get("resumed_at", [])) == 1, \
        "a resumed fit keeps the commit it began at"
    saved = (cut / "ckpt.pt").stat().st_mtime_ns
    capsys.readouterr()
    run_joint(JointConfig(run_dir=str(cut), **cfg))  # (as `all` started again does)
    assert "already, kept" in capsys.readouterr().out and (cut / "ckpt.pt").stat().st_mtime_ns == saved

    (cut / "ckpt.pt").unlink()  # a Ctrl-C in the third epoch: the two before it are saved, and resumed from
    real_lr, steps = train.lr_at, []

    def ctrl_c_in_epoch_3(*args):
        steps.append(1)
        if len(steps) == 2 * ((600 + 2 * 50) // 64) + 3:  # (10 steps an epoch)
            os.kill(os.getpid(), signal.SIGINT)
        return real_lr(*args)

    monkeypatch.setattr(train, "lr_at", ctrl_c_in_epoch_3)
    code = _exit_code_of_a_ctrl_c(lambda: run_joint(JointConfig(run_dir=str(cut), **cfg)), "the fit with a traceback")
    monkeypatch.setattr(train, "lr_at", real_lr)
    assert code == train.EXIT_INCOMPLETE
    assert "stopped in epoch 3 of 4 (SIGINT); the 2 epochs before it saved" in capsys.readouterr().err
    run_joint(JointConfig(run_dir=str(cut), **cfg))
    assert "resumed after epoch 2 of 4" in capsys.readouterr().out
    b = torch.load(cut / "ckpt.pt", weights_only=True)
    for k, v in a["model"].items():
        assert torch.equal(v, b["model"][k]), k

    (cut / "ckpt.pt").unlink()
    monkeypatch.setattr(train, "save_atomic", killed_after_two_epochs)
    with pytest.raises(KeyboardInterrupt):
        run_joint(JointConfig(run_dir=str(cut), **cfg))
    monkeypatch.setattr(train, "save_atomic", real_save)
    capsys.readouterr()
    other = run_joint(JointConfig(run_dir=str(cut), **{**cfg, "residual_lr": 5e-4}))
    assert "other settings or features: starting over" in capsys.readouterr().out
    assert len((other / "log.csv").read_text().splitlines()) == 2 + 4


def test_loss_terms():
    from training.train import lam_at, shape_loss

    sigma2 = torch.tensor([4.0, 1.0])
    pred = torch.tensor([[1.0, 0.0]])
    target = torch.zeros(1, 2)
    # l = 0: plain mean squared whitened error; l = 1: relative vertex term.
    assert shape_loss(pred, target, sigma2, 0.0).item() == pytest.approx(0.5)
    assert shape_loss(pred, target, sigma2, 1.0).item() == pytest.approx(4.0 / 5.0)
    assert lam_at(0, 100, 0.8, 0.5) == 0.0 and lam_at(50, 100, 0.8, 0.5) == pytest.approx(0.8)


def test_mean_vertex_mm_matches_vertices():
    from training.train import mean_vertex_mm

    space = BodySpace.load()
    rng = np.random.default_rng(1)
    c1, c2 = space.sample(2, rng)
    sigma = torch.as_tensor(space.sigma)
    got = mean_vertex_mm(torch.as_tensor(c1 / space.sigma)[None], torch.as_tensor(c2 / space.sigma)[None], space, sigma)
    want = np.linalg.norm(space.to_vertices(c1) - space.to_vertices(c2), axis=1).mean() * MM_PER_UNIT
    assert float(got[0]) == pytest.approx(want, rel=1e-3)


@pytest.mark.slow
def test_torchrun_two_process_cpu_training(tiny, tmp_path):
    root, _ = tiny
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    torchrun = Path(sys.executable).with_name("torchrun")
    cmd = [str(torchrun), "--nproc_per_node=2", "--master_port=29633", "-m", "training", "train-branch",
           "--view=frontal", f"--data={root / 'dataset'}", f"--run_dir={tmp_path / 'ddp'}", "--epochs=1",
           "--batch=8", "--val_limit=8", "--val_every=1000", "--workers=0"]
    out = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    ck = torch.load(tmp_path / "ddp" / "ckpt.pt", weights_only=True)
    # Each of the 2 ranks sees half of an epoch: steps = epoch / (2 * 8), where an epoch
    # lists every training body once and each base (real) body oversample_base times.
    meta = np.load(root / "dataset" / "meta.npz")
    train = meta["split"] == 0
    n_epoch = int(train.sum()) + (ck["config"]["oversample_base"] - 1) * int((train & (meta["scheme"] == 0)).sum())
    assert ck["config"]["oversample_base"] == 3 and n_epoch > train.sum()
    assert ck["step"] == n_epoch // 16


def test_the_layout_stage_fits_a_reader_that_tells_the_layouts_apart(tiny, tmp_path):
    """``python -m training layout``: both layouts of training bodies in, a reader out that loads and reads
    the real-world bodies' masks; written outside resources/, it leaves the manifest alone."""
    from shapemask_studio.core.layout import LayoutReader
    from training.layout import LayoutConfig, run

    root, _ = tiny
    manifest = (REPO / "resources" / "manifest.json").read_bytes()
    out = tmp_path / "layout.npz"
    run(LayoutConfig(data=str(root / "dataset"), population=str(root / "population.npz"), out=str(out),
                     bodies=60, test=20, threads=1))
    reader = LayoutReader.load(out)
    report = json.loads(str(np.load(out)["report"]))
    assert report["n_train_bodies"] == 60 and report["n_test_bodies"] == 20
    assert report["test"]["all"] >= 0.9 and report["train"]["all"] >= 0.95, report
    assert reader.layouts == ("whole", "paper")
    from shapemask_studio.core.masks import MaskRenderer, prepare_mask

    space = BodySpace.load()
    v = np.load(root / "population.npz")["realworld_vertices"][0]
    for layout in reader.layouts:  # it names each layout as itself (not the labels swapped)
        mask = MaskRenderer(space.faces, space.parts, lateral_layout=layout).view(v, "lateral")
        assert reader.layout(prepare_mask(mask, "lateral")[0]) == layout
    assert (REPO / "resources" / "manifest.json").read_bytes() == manifest
    with pytest.raises(SystemExit, match="no training bodies"):
        run(LayoutConfig(data=str(tmp_path / "empty"), out=str(out)))


def test_a_ctrl_c_reaching_a_loader_worker_is_left_to_the_trainer(monkeypatch, capsys):
    """Loader workers forked inside the stop block inherit its handler: Ctrl-C reaches the whole process group,
    and each worker printed the stop message too (with 2 workers, three times)."""
    import signal

    from training.train import StopRequest

    with StopRequest() as stop:
        parent = os.getpid()
        monkeypatch.setattr(os, "getpid", lambda: parent + 1)  # (as in a worker)
        stop._handle(signal.SIGINT, None)
        assert stop.signal is None and capsys.readouterr().err == ""
        monkeypatch.setattr(os, "getpid", lambda: parent)
        stop._handle(signal.SIGINT, None)
        assert stop.signal == "SIGINT" and "stopping after the step" in capsys.readouterr().err


def _exit_code_of_a_ctrl_c(run, ended: str):
    """The exit code with which ``run()``, sent a Ctrl-C on the way, stops (it must stop with one, not let the
    KeyboardInterrupt through: that would have ended ``ended``)."""
    try:
        with pytest.raises(SystemExit) as stopped:
            run()
    except KeyboardInterrupt:
        pytest.fail(f"a Ctrl-C ended {ended}")
    return stopped.value.code
