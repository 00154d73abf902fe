"""Stage ``space``: the base population from anny, the PCA body space, the joint regressor.

``python -m training space [--n_bodies=4308 ...]`` writes

- ``data/space/population.npz``: every base body's coefficients, phenotype and
  local-change parameters, stature, joints, the split (``train`` / ``realworld``)
  and the held-out real-world bodies' exact vertices (not their projection);
- ``resources/body_space.npz`` (keys in ``shapemask_studio.core.body_space``);
- ``data/space/floor.json``: the PCA floor (projection error of held-out bodies).
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from shapemask_studio.core.body_space import MM_PER_UNIT, PART_NAMES, BodySpace, normalize_vertices
from shapemask_studio.core.errors import ShapeMaskError
from shapemask_studio.core.skeleton import JOINTS
from training.config import REPO, write_run_record

# Body-level local changes (not the face, hands or feet), matched on anny's labels.
BODY_LOCAL_CHANGES = re.compile(
    r"^(l-|r-)?(torso|hip|stomach|breast|buttocks|upperarm|lowerarm|upperleg|lowerleg|leg-valgus|"
    r"upperlegs|lowerlegs|neck|pelvis|bulge|measure-)"
)
POSE_JITTER_BONES = ("upperarm01.L", "upperarm01.R", "upperleg01.L", "upperleg01.R", "neck01")


@dataclass(frozen=True)
class SpaceConfig:
    n_bodies: int = 4308  # base population size, like the paper's CAESAR set
    n_realworld: int = 1000  # held out of the PCA and of training: the "real-world" test subset
    n_components: int = 50  # k of the PCA
    min_age_years: float = 18.0  # adults only (morphological age)
    max_age_years: float = 80.0
    local_change_std: float = 0.2  # std of each body-level local change (anny range [-1, 1])
    local_change_asym_std: float = 0.05  # left/right difference on top of a shared value
    pose_jitter_deg: float = 2.0  # std of the rotation at shoulders, hips, neck, spine
    batch: int = 256
    seed: int = 0
    out_dir: str = "data/space"
    resources_dir: str = "resources"
    # Only (re)write the detail bank (``detail.npz``) from the population and the existing body
    # space, for data made before the bank existed; the PCA and every other file stay as they are.
    detail_only: bool = False


#: ``data/space/detail.npz``: what the 50 components leave out of each body of the PCA's own
#: training bodies (``residual (n, N, 3) float16``, exact minus projected, normalized frame;
#: ``index (n,) int32``, their population rows). The render stage adds it to the bodies it draws,
#: so that training masks show what masks of real bodies show (fingers, feet, muscle relief).
DETAIL_FILE = "detail.npz"


def detail_bank(population: str, detail: str) -> Path:
    """The detail bank a stage's ``--detail`` names (``render``, ``layout``): ``auto``, the one beside the
    population file; otherwise that path (whether it is there is the caller's to check; "" names none)."""
    return (REPO / population).parent / DETAIL_FILE if detail == "auto" else REPO / detail


def save_detail(out_dir: Path, normalized: np.ndarray, coeffs: np.ndarray, space: BodySpace, index: np.ndarray) -> Path:
    """Write the detail bank of the bodies ``index`` (population rows) of ``normalized`` (their exact vertices)."""
    residual = normalized - space.to_vertices(coeffs)
    path = out_dir / DETAIL_FILE
    tmp = out_dir / "detail.tmp.npz"
    np.savez(tmp, residual=residual.astype(np.float16), index=np.asarray(index, np.int32))
    tmp.replace(path)
    return path


def _part_of_bone(label: str) -> str:
    if label in ("head", "eye.L", "eye.R"):
        return "head"
    side = "l" if label.endswith(".L") else "r"
    if re.match(r"(shoulder01|upperarm|lowerarm|wrist|finger|metacarpal)", label):
        return f"arm_{side}"
    if re.match(r"(upperleg|lowerleg|foot|toe)", label):
        return f"leg_{side}"
    return "torso"


def vertex_parts(model) -> np.ndarray:
    """(N,) int8 part index of each vertex: the part of its heaviest skinning bone."""
    w = model.vertex_bone_weights.detach().cpu().numpy()
    idx = model.vertex_bone_indices.detach().cpu().numpy()
    bone = idx[np.arange(len(idx)), w.argmax(axis=1)]
    bone_part = np.array([PART_NAMES.index(_part_of_bone(b)) for b in model.bone_labels], np.int8)
    return bone_part[bone]


def rotation_matrices(rotvec: torch.Tensor) -> torch.Tensor:
    """(n, 3) rotation vectors (radians) -> (n, 4, 4) homogeneous rotations (Rodrigues)."""
    n = len(rotvec)
    angle = rotvec.norm(dim=1, keepdim=True).clamp_min(1e-12)
    axis = rotvec / angle
    k = torch.zeros(n, 3, 3, dtype=torch.float64)
    k[:, 0, 1], k[:, 0, 2], k[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    k = k - k.transpose(1, 2)
    a = angle[:, :, None]
    r = torch.eye(3, dtype=torch.float64) + torch.sin(a) * k + (1 - torch.cos(a)) * (k @ k)
    out = torch.eye(4, dtype=torch.float64).repeat(n, 1, 1)
    out[:, :3, :3] = r
    return out


class PopulationSampler:
    """Draws anny bodies as the base population is drawn (phenotypes, local changes, pose jitter).

    ``draw(n)`` returns anny's inputs and the jitter as rotation vectors, so that a probe can
    change the pose (``scripts/probes/hidden_pose.py``); ``vertices`` runs anny on them.
    The random streams are those of :func:`generate_population` (the population is unchanged).
    """

    def __init__(self, cfg: "SpaceConfig", seed: int | None = None):
        import anny
        from anny.shape_distribution import SimpleShapeDistribution

        self.cfg = cfg
        seed = cfg.seed if seed is None else seed
        torch.manual_seed(seed)
        self.gen = torch.Generator().manual_seed(seed)
        self.model = anny.Anny(local_changes="default", phenotypes="all")
        age = torch.distributions.Uniform(
            torch.tensor(cfg.min_age_years, dtype=torch.float64), torch.tensor(cfg.max_age_years, dtype=torch.float64)
        )
        self.dist = SimpleShapeDistribution(self.model, morphological_age_distribution=age)
        self.labels = list(self.model.local_change_labels)
        self.body = [i for i, l in enumerate(self.labels) if BODY_LOCAL_CHANGES.match(l)]
        # l-/r- pairs share one value (bodies are near-symmetric) plus a small asymmetry.
        self.pair_of = {}
        for i in self.body:
            l = self.labels[i]
            if l.startswith("r-") and ("l-" + l[2:]) in self.labels:
                self.pair_of[i] = self.labels.index("l-" + l[2:])

    def draw(self, n: int) -> tuple[dict, torch.Tensor, dict[str, torch.Tensor]]:
        """(phenotype kwargs, local changes (n, L), {jittered bone: (n, 3) rotation vector})."""
        cfg, gen = self.cfg, self.gen
        _, ph = self.dist.sample(n)
        lc = torch.zeros(n, len(self.labels), dtype=torch.float64)
        lc[:, self.body] = torch.randn(n, len(self.body), generator=gen, dtype=torch.float64) * cfg.local_change_std
        for r, l in self.pair_of.items():
            lc[:, r] = lc[:, l] + torch.randn(n, generator=gen, dtype=torch.float64) * cfg.local_change_asym_std
        lc = lc.clamp(-1, 1)
        rotvecs = {b: torch.randn(n, 3, generator=gen, dtype=torch.float64) * math.radians(cfg.pose_jitter_deg)
                   for b in POSE_JITTER_BONES}
        return ph, lc, rotvecs

    def run(self, ph: dict, lc: torch.Tensor, rotvecs: dict[str, torch.Tensor]) -> dict:
        """anny's output for these inputs (``vertices``, ``bone_poses``, ...)."""
        pose = {b: rotation_matrices(v) for b, v in rotvecs.items()}
        with torch.no_grad():
            return self.model(pose_parameters=pose, phenotype_kwargs=ph, local_changes_kwargs=lc)


def generate_population(cfg: SpaceConfig):
    """Sample the base population with anny. Returns a dict of numpy arrays."""
    import anny

    sampler = PopulationSampler(cfg)
    model = sampler.model
    joint_bones = [model.bone_labels.index(j.anny_bone) for j in JOINTS]

    verts, joints, phen, local, stature = [], [], [], [], []
    for start in tqdm(range(0, cfg.n_bodies, cfg.batch), desc="anny bodies"):
        n = min(cfg.batch, cfg.n_bodies - start)
        ph, lc, rotvecs = sampler.draw(n)
        out = sampler.run(ph, lc, rotvecs)
        v = out["vertices"].numpy()
        j = out["bone_poses"][:, joint_bones, :3, 3].numpy()
        verts.append(v.astype(np.float32))
        joints.append(j.astype(np.float32))
        phen.append(np.stack([ph[k].numpy() for k in model.phenotype_labels], axis=1).astype(np.float32))
        local.append(lc[:, sampler.body].numpy().astype(np.float32))
        stature.append((v[..., 2].max(1) - v[..., 2].min(1)).astype(np.float32))
    return {
        "vertices": np.concatenate(verts),
        "joints": np.concatenate(joints),
        "phenotypes": np.concatenate(phen),
        "phenotype_labels": np.array(model.phenotype_labels),
        "local_changes": np.concatenate(local),
        "local_change_labels": np.array([sampler.labels[i] for i in sampler.body]),
        "stature_m": np.concatenate(stature),
        "faces": model.get_triangular_faces().numpy().astype(np.int32),
        "parts": vertex_parts(model),
        "anny_version": anny.__version__,
    }


def build_pca(train_vertices: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """PCA of (B, N, 3) normalized bodies -> mean (N,3), basis (k,N,3), sigma (k,)."""
    b, n, _ = train_vertices.shape
    mean = train_vertices.mean(axis=0)
    x = (train_vertices - mean).reshape(b, -1).astype(np.float64)
    gram = x @ x.T  # (B, B): cheaper than an SVD of (B, 3N)
    evals, evecs = np.linalg.eigh(gram)
    order = np.argsort(evals)[::-1][:k]
    evals, evecs = evals[order], evecs[:, order]
    basis = (evecs.T @ x) / np.sqrt(np.maximum(evals, 1e-12))[:, None]
    # Re-orthonormalize against round-off, and fix each direction's sign for reproducibility.
    q, _ = np.linalg.qr(basis.T)
    basis = q.T * np.sign(np.sum(q.T * basis, axis=1, keepdims=True))
    sigma = np.sqrt(evals / (b - 1))
    return mean.astype(np.float32), basis.reshape(k, n, 3).astype(np.float32), sigma.astype(np.float32)


def pca_floor(space: BodySpace, vertices: np.ndarray, ks=(5, 10, 15, 30, 50)) -> dict:
    """Mean and max vertex error (mm at 1.70 m) of bodies projected onto k components."""
    rows = {}
    for k in ks:
        c = space.project(vertices, k=k)
        err = np.linalg.norm(space.to_vertices(c) - vertices, axis=-1) * MM_PER_UNIT
        rows[str(k)] = {"mean_mm": float(err.mean()), "max_mm": float(err.max(axis=1).mean()),
                        "worst_mm": float(err.max())}
    return rows


def fit_joint_regressor(coeffs: np.ndarray, joints: np.ndarray, ridge: float = 1e-3):
    """Linear map coefficients -> joints: returns (joint_mean (J,3), joint_coeff_map (J,3,k))."""
    b, k = coeffs.shape
    x = np.concatenate([np.ones((b, 1)), coeffs], axis=1).astype(np.float64)
    y = joints.reshape(b, -1).astype(np.float64)
    reg = ridge * np.eye(k + 1)
    reg[0, 0] = 0
    w = np.linalg.solve(x.T @ x + reg, x.T @ y)  # (k+1, J*3)
    j = joints.shape[1]
    return w[0].reshape(j, 3).astype(np.float32), w[1:].T.reshape(j, 3, k).astype(np.float32)


#: how far (in the body space's units, the body ~1 high) a rebuilt body space's arrays may be from the
#: stored one's and still be the same body space: another CPU's floating point, not another build
SAME_SPACE_ATOL = 1e-6


def same_quads(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether two triangulations of one mesh differ at most in which diagonal splits a quad, anny's
    ``get_triangular_faces`` splitting each quad into two consecutive rows along its shorter diagonal (a
    quad whose diagonals are equally long is split by rounding: another CPU splits it the other way).
    Where the rows differ they must come in such pairs, each with the same four boundary edges, in the
    same direction (so the same quad, facing the same way)."""
    if a.shape != b.shape:
        return False
    rows = np.flatnonzero((a != b).any(axis=1))
    if len(rows) % 2 or np.any(rows[1::2] != rows[::2] + 1):
        return False

    def boundary(tris: np.ndarray) -> set:
        edges = {(int(t[i]), int(t[(i + 1) % 3])) for t in tris for i in range(3)}
        return {e for e in edges if e[::-1] not in edges}

    return all(len(boundary(a[r:r + 2])) == 4 and boundary(a[r:r + 2]) == boundary(b[r:r + 2]) for r in rows[::2])


def same_body_space(path: Path, space: BodySpace) -> bool:
    """Whether the body space stored at ``path`` is ``space`` but for floating-point noise and the
    split of tied quads (:func:`same_quads`)."""
    if not path.exists():
        return False
    try:
        with np.load(path) as z:
            old = {k: z[k] for k in z.files}
    except (OSError, ValueError):
        return False
    new = space.to_arrays()
    if set(old) != set(new):
        return False
    for k, v in new.items():
        v, o = np.asarray(v), old[k]
        if v.shape != o.shape:
            return False
        if k == "faces":
            if not same_quads(o, v):
                return False
        elif v.dtype.kind == "f":
            if not np.allclose(o, v, rtol=0, atol=SAME_SPACE_ATOL):
                return False
        elif not np.array_equal(o, v):
            return False
    return True


def run(cfg: SpaceConfig) -> dict:
    from shapemask_studio.core import skeleton

    out_dir = REPO / cfg.out_dir
    if cfg.detail_only:
        return _detail_only(cfg, out_dir)
    try:
        import anny  # noqa: F401  (a training-only dependency)
    except ImportError as exc:
        raise ShapeMaskError(f"the space stage draws its bodies with the anny package ({exc}); install the training "
                             "dependencies: `bash scripts/setup.sh --train`") from None
    write_run_record(out_dir, "space", cfg)
    pop = generate_population(cfg)
    normalized, offset, scale = normalize_vertices(pop["vertices"])
    joints_n = ((pop["joints"] - offset[:, None, :]) * scale[:, None, None]).astype(np.float32)

    rng = np.random.default_rng(cfg.seed)
    order = rng.permutation(cfg.n_bodies)
    realworld = np.sort(order[: cfg.n_realworld])
    train = np.sort(order[cfg.n_realworld:])
    mean, basis, sigma = build_pca(normalized[train], cfg.n_components)
    space = BodySpace(mean=mean, basis=basis, sigma=sigma, faces=pop["faces"], parts=pop["parts"],
                      stature_mean_m=float(pop["stature_m"][train].mean()))
    coeffs = space.project(normalized).astype(np.float32)

    # Joint regressor fitted on the PCA bodies' coefficients of the training split,
    # checked on the held-out real-world bodies.
    jm, jmap = fit_joint_regressor(coeffs[train], joints_n[train])
    space = dataclasses.replace(
        space, joint_names=tuple(j.name for j in JOINTS),
        joint_parents=np.array([skeleton.parent_index(j) for j in JOINTS], np.int16),
        joint_coeff_map=jmap, joint_mean=jm)
    jerr = np.linalg.norm(space.joints(coeffs[realworld]) - joints_n[realworld], axis=-1) * MM_PER_UNIT
    floor = pca_floor(space, normalized[realworld])
    report = {
        "pca_floor_realworld": floor,
        "joint_error_mm": {"mean": float(jerr.mean()), "p95": float(np.percentile(jerr, 95)),
                           "per_joint": {j.name: float(e) for j, e in zip(JOINTS, jerr.mean(axis=0))}},
        "stature_m": {"mean": float(pop["stature_m"].mean()), "std": float(pop["stature_m"].std()),
                      "min": float(pop["stature_m"].min()), "max": float(pop["stature_m"].max())},
        "explained_variance_top10": (sigma[:10] ** 2 / np.sum(sigma ** 2)).tolist(),
        "anny_version": pop["anny_version"],
    }
    (out_dir / "floor.json").write_text(json.dumps(report, indent=2))
    np.savez(
        out_dir / "population.npz",
        coeffs=coeffs, joints=joints_n, split=np.where(np.isin(np.arange(cfg.n_bodies), realworld), 1, 0).astype(np.int8),
        phenotypes=pop["phenotypes"], phenotype_labels=pop["phenotype_labels"],
        local_changes=pop["local_changes"], local_change_labels=pop["local_change_labels"],
        stature_m=pop["stature_m"], realworld_index=realworld,
        realworld_vertices=normalized[realworld],
    )
    save_detail(out_dir, normalized[train], coeffs[train], space, train)
    res = REPO / cfg.resources_dir
    res.mkdir(parents=True, exist_ok=True)
    if same_body_space(res / "body_space.npz", space):
        # (rebuilt on another CPU: the weights made for the shipped file still load, and the dataset's
        # fingerprint names it)
        print(f"space: {res / 'body_space.npz'} holds this body space already (to {SAME_SPACE_ATOL:g}, the same "
              "quads); kept as it is", file=sys.stderr)
    else:
        tmp = res / "body_space.tmp.npz"
        np.savez_compressed(tmp, **space.to_arrays())
        tmp.replace(res / "body_space.npz")
        from training.manifest import record_artefact

        record_artefact(res, "body_space.npz", "space", cfg, extra={"anny_version": pop["anny_version"],
                                                                    "pca_floor_realworld": floor})
    print(json.dumps({"pca_floor_realworld": floor, "joint_error_mm": report["joint_error_mm"]["mean"]}, indent=2))
    return report


def _detail_only(cfg: SpaceConfig, out_dir: Path) -> dict:
    """The detail bank for an existing population and body space (the population drawn again: same streams)."""
    space = BodySpace.load(REPO / cfg.resources_dir / "body_space.npz")
    stored = np.load(out_dir / "population.npz")
    if len(stored["coeffs"]) != cfg.n_bodies:
        raise SystemExit(f"population.npz holds {len(stored['coeffs'])} bodies, the config says {cfg.n_bodies}")
    normalized, _, _ = normalize_vertices(generate_population(cfg)["vertices"])
    train = np.flatnonzero(stored["split"] == 0)
    coeffs = space.project(normalized[train]).astype(np.float32)
    drift = float(np.abs(coeffs - stored["coeffs"][train]).max())
    if drift > 1e-3:
        raise SystemExit(f"the population drawn again differs from population.npz (coefficients {drift:.2g} apart)")
    path = save_detail(out_dir, normalized[train], coeffs, space, train)
    residual_mm = np.linalg.norm(np.load(path)["residual"].astype(np.float32), axis=-1) * MM_PER_UNIT
    report = {"detail": str(path.relative_to(REPO)), "bodies": int(len(train)),
              "mean_residual_mm": round(float(residual_mm.mean()), 3), "coefficient_drift": drift}
    print(json.dumps(report, indent=2))
    return report


def shaded_view(ax, vertices: np.ndarray, faces: np.ndarray, yaw_deg: float = 25.0) -> None:
    """Draw a mesh (canonical frame) on a matplotlib axis: Lambert-shaded, painter's algorithm."""
    from matplotlib.collections import PolyCollection

    a = np.radians(yaw_deg)
    rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    v = vertices @ rot.T
    tri = v[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
    light = np.array([-0.4, -0.8, 0.45])
    shade = np.abs(n @ light) / np.linalg.norm(light) * 0.75 + 0.2  # two-sided: face winding varies
    order = np.argsort(-tri[:, :, 1].mean(axis=1))  # far (large y) first; the camera looks along +Y
    polys = tri[order][:, :, [0, 2]]
    colors = np.clip(np.array([0.85, 0.72, 0.62])[None] * shade[order, None], 0, 1)
    ax.add_collection(PolyCollection(polys, facecolors=colors, edgecolors=colors, linewidths=0.2))
    ax.set_xlim(v[:, 0].min() - 0.05, v[:, 0].max() + 0.05)
    ax.set_ylim(v[:, 2].min() - 0.05, v[:, 2].max() + 0.05)
    ax.set_aspect("equal")
    ax.axis("off")


def plot_gallery(space: BodySpace, vertices: np.ndarray, path: Path, n: int = 12) -> None:
    """Rows of bodies with their framed frontal and lateral masks (the foundation's gallery)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from shapemask_studio.core.masks import MaskRenderer

    renderer = MaskRenderer(space.faces, space.parts)
    cols = 6
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows * 3, cols, figsize=(cols * 1.9, rows * 3 * 2.2))
    for i in range(rows * cols):
        r, c = divmod(i, cols)
        ax_body, ax_f, ax_l = axes[3 * r, c], axes[3 * r + 1, c], axes[3 * r + 2, c]
        for ax in (ax_body, ax_f, ax_l):
            ax.axis("off")
        if i >= n:
            continue
        shaded_view(ax_body, vertices[i], space.faces)
        front, lateral = renderer.masks(vertices[i])
        ax_f.imshow(front, cmap="gray", vmin=0, vmax=1)
        ax_l.imshow(lateral, cmap="gray", vmin=0, vmax=1)
        if c == 0:
            ax_f.set_title("front mask", fontsize=7, loc="left")
            ax_l.set_title("lateral mask", fontsize=7, loc="left")
    fig.suptitle("Base bodies (held-out real-world subset, exact anny meshes) and their 128x128 masks", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


if __name__ == "__main__":  # python -m training.space: redraw the gallery from population.npz
    _pop = np.load(REPO / "data/space/population.npz")
    (REPO / "docs/figures").mkdir(parents=True, exist_ok=True)
    plot_gallery(BodySpace.load(), _pop["realworld_vertices"][:12], REPO / "docs/figures/base_gallery.png")
