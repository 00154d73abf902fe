"""The PCA body space: file contents per DESIGN.md, mappings, sampling, joints, bad files."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest
import torch

from shapemask_studio.core import skeleton
from shapemask_studio.core.body_space import MM_PER_UNIT, PART_NAMES, BodySpace, normalize_vertices, vertex_error_mm
from shapemask_studio.core.errors import ShapeMaskError
from shapemask_studio.core.resources import resource_path, sha256_of

N_VERTICES = 13718
N_FACES = 27420
K = 50


# ------------------------------------------------------------------ contents
def test_shapes_and_dtypes(body_space):
    bs = body_space
    assert bs.mean.shape == (N_VERTICES, 3) and bs.mean.dtype == np.float32
    assert bs.basis.shape == (K, N_VERTICES, 3) and bs.basis.dtype == np.float32
    assert bs.sigma.shape == (K,)
    assert bs.faces.shape == (N_FACES, 3) and bs.faces.dtype == np.int32
    assert bs.parts.shape == (N_VERTICES,) and bs.parts.dtype == np.int8
    assert bs.part_names == PART_NAMES == ("head", "torso", "arm_l", "arm_r", "leg_l", "leg_r")
    assert bs.n_components == K and bs.n_vertices == N_VERTICES
    for a in (bs.mean, bs.basis, bs.sigma):
        assert np.all(np.isfinite(a))


def test_file_keys():
    with np.load(resource_path("body_space.npz"), allow_pickle=False) as z:
        keys = set(z.files)
    required = {"mean", "basis", "sigma", "faces", "parts", "part_names"}
    documented = required | {"joint_names", "joint_parents", "joint_coeff_map", "joint_mean", "stature_mean_m"}
    assert required <= keys
    assert keys <= documented, f"undocumented keys {sorted(keys - documented)}: add them to body_space's docstring"


def test_manifest_records_the_shipped_file():
    path = resource_path("body_space.npz")
    entry = json.loads(resource_path("manifest.json").read_text())["artefacts"]["body_space.npz"]
    assert entry["sha256"] == sha256_of(path)
    assert entry["anny_version"] and entry["config"] and entry["commit"]


def test_faces_are_valid_triangles(body_space):
    f = body_space.faces
    assert f.min() == 0 and f.max() == N_VERTICES - 1
    assert np.all((f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2]))
    assert len(np.unique(f)) == N_VERTICES, "every vertex is used by some face"


def test_basis_is_orthonormal(body_space):
    flat = body_space.basis.reshape(K, -1).astype(np.float64)
    np.testing.assert_allclose(flat @ flat.T, np.eye(K), atol=1e-4)


def test_sigma_is_positive_and_descending(body_space):
    s = body_space.sigma
    assert np.all(s > 0)
    assert np.all(np.diff(s) <= 0), "components must be ordered by variance"


def test_mean_body_is_normalized(body_space):
    v = body_space.mean
    z = v[:, 2]
    # The mean of normalized bodies is close to, not exactly, normalized.
    assert -1.02 < z.min() < -0.97 and 0.97 < z.max() < 1.02
    assert abs(v[:, 0].mean()) < 1e-3 and abs(v[:, 1].mean()) < 1e-3


def test_part_labels(body_space):
    bs = body_space
    counts = np.bincount(bs.parts, minlength=len(PART_NAMES))
    assert len(counts) == len(PART_NAMES) and np.all(counts > 100), dict(zip(PART_NAMES, counts))
    x = bs.mean[:, 0]
    # +X is the body's left.
    for name, sign in (("arm_l", 1), ("leg_l", 1), ("arm_r", -1), ("leg_r", -1)):
        assert np.mean(sign * x[bs.part_mask(name)] > 0) > 0.95, name
    z = bs.mean[:, 2]
    assert np.median(z[bs.part_mask("head")]) > np.median(z[bs.part_mask("torso")]) > np.median(z[bs.part_mask("leg_l")])
    assert bs.part_mask("arm_l", "arm_r").sum() == counts[2] + counts[3]


# ------------------------------------------------------------------ mapping
def test_round_trip_to_vertices_and_project(body_space, rng):
    c = body_space.sample(8, rng)
    v = body_space.to_vertices(c)
    assert v.shape == (8, N_VERTICES, 3) and v.dtype == np.float32
    np.testing.assert_allclose(body_space.project(v), c, atol=1e-3)
    # A body's projection onto the space is the closest body in it: projecting twice changes nothing.
    noisy = v[0] + rng.normal(0, 0.01, v[0].shape).astype(np.float32)
    once = body_space.to_vertices(body_space.project(noisy))
    np.testing.assert_allclose(body_space.to_vertices(body_space.project(once)), once, atol=1e-4)


def test_zero_coefficients_give_the_mean(body_space):
    np.testing.assert_allclose(body_space.to_vertices(np.zeros(K)), body_space.mean, atol=1e-6)


def test_fewer_coefficients_pad_with_zeros(body_space, rng):
    c = body_space.sample(3, rng)
    c10 = c.copy()
    c10[:, 10:] = 0
    np.testing.assert_allclose(body_space.to_vertices(c[:, :10]), body_space.to_vertices(c10), atol=1e-5)
    np.testing.assert_allclose(body_space.project(body_space.to_vertices(c10), k=10), c[:, :10], atol=1e-3)


def test_batched_and_single_agree(body_space, rng):
    c = body_space.sample(5, rng)
    v = body_space.to_vertices(c)
    for i in range(5):
        vi = body_space.to_vertices(c[i])
        assert vi.shape == (N_VERTICES, 3)
        np.testing.assert_allclose(vi, v[i], atol=1e-5)
        np.testing.assert_allclose(body_space.project(vi), body_space.project(v)[i], atol=1e-4)
    j = body_space.joints(c)
    for i in range(5):
        np.testing.assert_allclose(body_space.joints(c[i]), j[i], atol=1e-5)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_torch_matches_numpy_and_is_differentiable(body_space, rng, dtype):
    c = body_space.sample(4, rng)
    ct = torch.tensor(c, dtype=dtype, requires_grad=True)
    vt = body_space.to_vertices_torch(ct)
    assert vt.shape == (4, N_VERTICES, 3) and vt.dtype == dtype
    np.testing.assert_allclose(vt.detach().numpy(), body_space.to_vertices(c), atol=1e-4)
    single = body_space.to_vertices_torch(ct[1].detach())
    assert single.shape == (N_VERTICES, 3)
    np.testing.assert_allclose(single.numpy(), vt[1].detach().numpy(), atol=1e-5)

    weights = torch.tensor(rng.normal(size=(N_VERTICES, 3)), dtype=dtype)
    (vt * weights).sum().backward()
    # d/dc sum(w * (mean + c @ B)) = B @ w, for every body of the batch.
    expected = body_space.basis.reshape(K, -1).astype(np.float64) @ weights.numpy().astype(np.float64).ravel()
    assert ct.grad is not None
    np.testing.assert_allclose(ct.grad.numpy(), np.broadcast_to(expected, (4, K)), rtol=1e-3, atol=1e-2)


def test_sampling_statistics(body_space):
    c = body_space.sample(4000, np.random.default_rng(1))
    assert c.shape == (4000, K) and c.dtype == np.float32
    np.testing.assert_allclose(c.std(axis=0), body_space.sigma, rtol=0.08)
    assert np.all(np.abs(c.mean(axis=0)) < 0.1 * body_space.sigma)
    half = body_space.sample(4000, np.random.default_rng(1), scale=0.5)
    np.testing.assert_allclose(half, 0.5 * c, rtol=1e-5, atol=1e-7)
    # Same seed, same bodies.
    np.testing.assert_array_equal(body_space.sample(3, np.random.default_rng(7)), body_space.sample(3, np.random.default_rng(7)))


def test_sampled_bodies_look_like_bodies(body_space):
    v = body_space.to_vertices(body_space.sample(16, np.random.default_rng(2)))
    z = v[..., 2]
    assert np.all(z.min(axis=1) > -1.1) and np.all(z.max(axis=1) < 1.1)
    width = v[..., 0].max(axis=1) - v[..., 0].min(axis=1)
    assert np.all((width > 0.3) & (width < 1.5))


# ------------------------------------------------------------------ normalize
def test_normalize_vertices(body_space, rng):
    canonical = body_space.to_vertices(body_space.sample(3, rng)) * np.float32(0.87) + np.float32([0.2, -1.5, 0.9])
    out, offset, scale = normalize_vertices(canonical)
    assert out.shape == canonical.shape and out.dtype == np.float32
    assert offset.shape == (3, 3) and scale.shape == (3,)
    np.testing.assert_allclose(out[..., 2].min(axis=1), -1, atol=1e-5)
    np.testing.assert_allclose(out[..., 2].max(axis=1), 1, atol=1e-5)
    np.testing.assert_allclose(out[..., 0].mean(axis=1), 0, atol=1e-5)
    np.testing.assert_allclose(out[..., 1].mean(axis=1), 0, atol=1e-5)
    # The returned offset and scale undo it.
    np.testing.assert_allclose(out / scale[:, None, None] + offset[:, None, :], canonical, atol=1e-5)
    one, off1, s1 = normalize_vertices(canonical[1])
    np.testing.assert_allclose(one, out[1], atol=1e-6)
    np.testing.assert_allclose(off1, offset[1], atol=1e-6)
    assert isinstance(s1, float) and s1 == pytest.approx(scale[1])


def test_normalize_is_idempotent_on_normalized_bodies(body_space, rng):
    v, _, _ = normalize_vertices(body_space.to_vertices(body_space.sample(1, rng))[0])
    again, offset, scale = normalize_vertices(v)
    np.testing.assert_allclose(again, v, atol=1e-5)
    assert scale == pytest.approx(1.0, abs=1e-5)
    np.testing.assert_allclose(offset, 0, atol=1e-5)


@pytest.mark.parametrize(
    "bad",
    [np.zeros((10, 3)), np.full((10, 3), np.nan), np.ones((1, 10, 3))],
    ids=["flat", "nan", "batched-flat"],
)
def test_normalize_rejects_degenerate_bodies(bad):
    with pytest.raises(ShapeMaskError):
        normalize_vertices(bad)


def test_vertex_error_mm(body_space):
    v = body_space.mean
    shifted = v + np.float32([0, 0, 0.01])
    np.testing.assert_allclose(vertex_error_mm(shifted, v), 0.01 * MM_PER_UNIT, rtol=1e-3)
    assert MM_PER_UNIT == 850.0


# ------------------------------------------------------------------ joints
def test_joints(body_space, rng):
    bs = body_space
    assert bs.joint_names == skeleton.JOINT_NAMES
    np.testing.assert_array_equal(bs.joint_parents, [skeleton.parent_index(j) for j in skeleton.JOINTS])
    j = bs.joints(np.zeros(K))
    assert j.shape == (len(skeleton.JOINTS), 3)
    np.testing.assert_allclose(j, bs.joint_mean, atol=1e-6)
    jb = bs.joints(bs.sample(6, rng))
    assert jb.shape == (6, len(skeleton.JOINTS), 3)
    assert bs.joints(bs.sample(2, rng)[:, :10]).shape == (2, len(skeleton.JOINTS), 3)

    name = {n: i for i, n in enumerate(bs.joint_names)}
    for joints in (j, *jb):
        assert joints[name["head"], 2] > joints[name["neck"], 2] > joints[name["pelvis"], 2] > joints[name["knee_l"], 2]
        assert joints[name["shoulder_l"], 0] > 0 > joints[name["shoulder_r"], 0]
        assert joints[name["hip_l"], 0] > 0 > joints[name["hip_r"], 0]
        assert np.all(np.abs(joints) < 1.2)


def test_joints_follow_the_body(body_space):
    """A joint regressor that ignored the coefficients would pass the shape checks."""
    bs = body_space
    c = np.zeros(K, np.float32)
    c[0] = 3 * bs.sigma[0]
    v0, v1 = bs.to_vertices(np.zeros(K)), bs.to_vertices(c)
    j0, j1 = bs.joints(np.zeros(K)), bs.joints(c)
    moved_v = np.abs(v1 - v0).max()
    moved_j = np.abs(j1 - j0).max()
    assert moved_j > 0.05 * moved_v


def test_joints_missing_raises(body_space):
    data = body_space.to_arrays()
    del data["joint_coeff_map"], data["joint_mean"]
    with pytest.raises(ShapeMaskError, match="joint"):
        BodySpace.from_arrays(data).joints(np.zeros(K))


# ------------------------------------------------------------------ files
def test_save_load_round_trip(body_space, tmp_path):
    path = tmp_path / "space.npz"
    np.savez(path, **body_space.to_arrays())
    back = BodySpace.load(path)
    for key in ("mean", "basis", "sigma", "faces", "parts", "joint_parents", "joint_coeff_map", "joint_mean"):
        np.testing.assert_array_equal(getattr(back, key), getattr(body_space, key), err_msg=key)
    assert back.part_names == body_space.part_names and back.joint_names == body_space.joint_names
    assert back.stature_mean_m == pytest.approx(body_space.stature_mean_m)


def test_missing_file_raises(tmp_path):
    with pytest.raises(ShapeMaskError, match="not found"):
        BodySpace.load(tmp_path / "nope.npz")


def test_missing_default_resource_raises(tmp_path, monkeypatch):
    monkeypatch.setenv("SHAPEMASK_RESOURCES", str(tmp_path))
    with pytest.raises(ShapeMaskError):
        BodySpace.load()


def test_corrupt_files_raise(body_space, tmp_path):
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"this is not a zip file" * 100)
    empty = tmp_path / "empty.npz"
    empty.write_bytes(b"")
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(resource_path("body_space.npz").read_bytes()[:100_000])
    pickled = tmp_path / "pickled.npz"
    np.savez(pickled, mean=np.array([{"a": 1}], dtype=object), basis=body_space.basis[:2], sigma=body_space.sigma[:2],
             faces=body_space.faces, parts=body_space.parts)
    for path in (garbage, empty, truncated, pickled):
        with pytest.raises(ShapeMaskError):
            BodySpace.load(path)


def test_corrupt_member_raises(body_space, tmp_path):
    """A zip whose member is damaged (CRC error) fails on read, inside ``load``."""
    good = tmp_path / "good.npz"
    np.savez(good, mean=body_space.mean, basis=body_space.basis[:2], sigma=body_space.sigma[:2],
             faces=body_space.faces, parts=body_space.parts)
    raw = bytearray(good.read_bytes())
    with zipfile.ZipFile(good) as zf:
        info = zf.getinfo("mean.npy")
    start = info.header_offset + 30 + len(info.filename) + 1000  # inside the data
    raw[start:start + 64] = bytes(64)
    bad = tmp_path / "bad.npz"
    bad.write_bytes(bytes(raw))
    with pytest.raises(ShapeMaskError):
        BodySpace.load(bad)


def test_incomplete_or_mismatched_files_raise(body_space, tmp_path):
    lacking = tmp_path / "lacking.npz"
    np.savez(lacking, mean=body_space.mean, sigma=body_space.sigma)
    with pytest.raises(ShapeMaskError, match="lacks keys"):
        BodySpace.load(lacking)
    mismatched = tmp_path / "mismatched.npz"
    np.savez(mismatched, mean=body_space.mean[:100], basis=body_space.basis[:2], sigma=body_space.sigma[:2],
             faces=body_space.faces, parts=body_space.parts)
    with pytest.raises(ShapeMaskError, match="basis shape"):
        BodySpace.load(mismatched)


@pytest.mark.parametrize("key, bad, words", [
    ("sigma", lambda a: a[:40], "sigma"), ("sigma", lambda a: a * 0, "sigma"), ("sigma", lambda a: a * np.nan, "sigma"),
    ("faces", lambda a: a + 20000, "faces"), ("faces", lambda a: -a, "faces"), ("parts", lambda a: a[:10], "parts"),
    ("parts", lambda a: a + 10, "parts"), ("mean", lambda a: np.full(a.shape, "x"), "'mean' is not an array"),
    ("basis", lambda a: a * np.inf, "not finite"), ("joint_mean", None, "joint regressor"),
    ("stature_mean_m", lambda a: np.array(["tall"]), "stature"),
])
def test_arrays_that_make_no_body_space_are_refused_by_name(body_space, tmp_path, key, bad, words):
    """A body space file whose arrays are of another length, out of range or not numbers: refused when it is
    read, saying which (they loaded, and failed later in a prediction, or gave the mean body silently)."""
    arrays = dict(body_space.to_arrays())
    if bad is None:
        del arrays[key]
    else:
        arrays[key] = bad(arrays[key])
    path = tmp_path / "bad.npz"
    np.savez(path, **arrays)
    with pytest.raises(ShapeMaskError, match=words):
        BodySpace.load(path)


def test_mirror_swaps_left_and_right(body_space, renderer, rng):
    """The mirrored coefficients are the projection of the mirrored body, whose frontal mask is the
    body's flipped left-right (the body's left on the image's right, DESIGN.md); twice is the identity."""
    coeffs = body_space.sample(3, rng)
    mirrored = body_space.mirror(coeffs)
    assert mirrored.shape == coeffs.shape and mirrored.dtype == np.float32
    assert body_space.mirror(coeffs[0]).shape == coeffs[0].shape
    np.testing.assert_allclose(body_space.mirror(mirrored), coeffs, atol=0.02 * body_space.sigma.max())
    assert np.abs(mirrored - coeffs).max() > 0.1 * body_space.sigma.max()  # (it does move bodies)
    flip = np.array([-1, 1, 1], np.float32)
    for c, m in zip(coeffs, mirrored):
        v = body_space.to_vertices(c)
        vm = body_space.to_vertices(m)
        # vertex by vertex: the mirrored body's vertex set is the body's, reflected
        twin = np.argmin(np.linalg.norm(body_space.mean[:, None] - (body_space.mean * flip)[None, ::50], axis=2), axis=0)
        assert vertex_error_mm(vm[twin], v[::50] * flip).mean() < 1.5
        fa, fb = renderer.view_mask(v, "front"), renderer.view_mask(vm, "front")[:, ::-1]
        assert np.abs(fa - fb).mean() < 0.01, np.abs(fa - fb).mean()
    # the left arm is the mirrored body's right arm
    left, right = body_space.part_mask("arm_l"), body_space.part_mask("arm_r")
    v, vm = body_space.to_vertices(coeffs[0]), body_space.to_vertices(mirrored[0])
    assert abs(v[left, 0].mean() + vm[right, 0].mean()) < 0.01
