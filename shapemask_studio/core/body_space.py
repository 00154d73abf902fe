"""The PCA body space: coefficients <-> vertices of the normalized body.

A body is ``B = mean + sum_i coeffs[i] * basis[i]`` (paper, Eq. 1) in the
*normalized* frame of DESIGN.md: canonical axes (Z up, facing -Y, +X the body's
left), translated by ``(mean_x, mean_y, (zmin+zmax)/2)`` and scaled so that z
spans [-1, 1].

File keys of ``resources/body_space.npz``:

========================  ==================  =======================================
key                       shape / dtype       meaning
========================  ==================  =======================================
mean                      (N, 3) float32      mean normalized body
basis                     (k, N, 3) float32   principal directions, orthonormal as (k, 3N)
sigma                     (k,) float32        std of each coefficient over the population
faces                     (F, 3) int32        anny's default topology
parts                     (N,) int8           index into ``part_names``
part_names                (6,) str            head, torso, arm_l, arm_r, leg_l, leg_r
joint_names               (J,) str            skeleton joints (see ``core.skeleton``)
joint_parents             (J,) int16          parent joint index, -1 for the root
joint_coeff_map           (J, 3, k) float32   joints = joint_mean + joint_coeff_map @ coeffs
joint_mean                (J, 3) float32      joints of the mean body (normalized frame)
stature_mean_m            () float32          mean stature of the population, metres
========================  ==================  =======================================
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from shapemask_studio.core.errors import ShapeMaskError

PART_NAMES = ("head", "torso", "arm_l", "arm_r", "leg_l", "leg_r")
#: Millimetres per normalized unit for a body scaled to 1.70 m (z spans 2 units).
MM_PER_UNIT = 1700.0 / 2.0


def normalize_vertices(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Normalize bodies as DESIGN.md says.

    Parameters
    ----------
    vertices : (N, 3) or (B, N, 3) float
        Bodies in the canonical frame, any units.

    Returns
    -------
    normalized : same shape, float32
    offset : (3,) or (B, 3)
        What was subtracted: ``(mean_x, mean_y, (zmin + zmax) / 2)``.
    scale : float or (B,)
        What the result was multiplied by: ``2 / (zmax - zmin)``.
    """
    v = np.asarray(vertices, dtype=np.float64)
    single = v.ndim == 2
    if single:
        v = v[None]
    z = v[..., 2]
    zmin, zmax = z.min(axis=1), z.max(axis=1)
    offset = np.stack([v[..., 0].mean(axis=1), v[..., 1].mean(axis=1), (zmin + zmax) / 2], axis=1)
    span = zmax - zmin
    if np.any(~np.isfinite(span)) or np.any(span <= 0):
        raise ShapeMaskError("body has no height (degenerate or non-finite vertices)")
    scale = 2.0 / span
    out = ((v - offset[:, None, :]) * scale[:, None, None]).astype(np.float32)
    if single:
        return out[0], offset[0], float(scale[0])
    return out, offset, scale


@dataclass(frozen=True)
class BodySpace:
    """A loaded PCA body space (see the module docstring for the fields)."""

    mean: np.ndarray
    basis: np.ndarray
    sigma: np.ndarray
    faces: np.ndarray
    parts: np.ndarray
    part_names: tuple[str, ...] = PART_NAMES
    joint_names: tuple[str, ...] = ()
    joint_parents: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int16))
    joint_coeff_map: np.ndarray | None = None
    joint_mean: np.ndarray | None = None
    stature_mean_m: float = 1.7
    _torch_cache: dict = field(default_factory=dict, init=False, repr=False, compare=False)
    _mirror_map: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    # ------------------------------------------------------------------ I/O
    @classmethod
    def load(cls, path: str | Path | None = None) -> "BodySpace":
        """Load ``body_space.npz`` (default: the shipped one)."""
        from shapemask_studio.core.resources import resource_path

        path = Path(path) if path is not None else resource_path("body_space.npz")
        if not path.exists():
            raise ShapeMaskError(f"body space file not found: {path}")
        try:
            with np.load(path, allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
        except Exception as exc:  # corrupt zip, truncated file, pickled content
            # Not numpy's own text: it suggests allow_pickle=True for pickled content.
            raise ShapeMaskError(f"cannot read body space {path}: the file is corrupt or not a ShapeMask body "
                                 f"space ({type(exc).__name__}); restore it from the release or rebuild it") from exc
        missing = {"mean", "basis", "sigma", "faces", "parts"} - set(data)
        if missing:
            raise ShapeMaskError(f"body space {path} lacks keys {sorted(missing)}")
        return cls.from_arrays(data)

    @classmethod
    def from_arrays(cls, data: dict) -> "BodySpace":
        """Build from a dict of arrays with the file's keys; a :class:`ShapeMaskError` that names the key
        for arrays that make no body space (of another shape or kind, out of range, not finite)."""
        def array(key, dtype, default=None):
            try:
                return np.asarray(data[key] if key in data else default, dtype)
            except (TypeError, ValueError, OverflowError) as exc:
                raise ShapeMaskError(f"body space {key!r} is not an array of numbers") from exc

        mean, basis, sigma = array("mean", np.float32), array("basis", np.float32), array("sigma", np.float32)
        if mean.ndim != 2 or mean.shape[1] != 3 or not len(mean):
            raise ShapeMaskError(f"body space mean is {mean.shape}, not (N, 3) vertices")
        if basis.ndim != 3 or basis.shape[1:] != mean.shape:
            raise ShapeMaskError(f"basis shape {basis.shape} does not match mean {mean.shape}")
        k, n = basis.shape[0], len(mean)
        if sigma.shape != (k,) or not np.all(np.isfinite(sigma)) or not np.all(sigma > 0):
            raise ShapeMaskError(f"body space sigma must be {k} positive numbers, one a component (is {sigma.shape})")
        if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(basis))):
            raise ShapeMaskError("body space mean or basis holds values that are not finite")
        faces, parts = array("faces", np.int64), array("parts", np.int64)
        if faces.ndim != 2 or faces.shape[1] != 3 or not len(faces) or faces.min() < 0 or faces.max() >= n:
            raise ShapeMaskError(f"body space faces must be (F, 3) indices of its {n} vertices")
        part_names = tuple(str(s) for s in data.get("part_names", PART_NAMES))
        if parts.shape != (n,) or parts.min() < 0 or parts.max() >= len(part_names):
            raise ShapeMaskError(f"body space parts must label each of its {n} vertices with one of "
                                 f"{len(part_names)} parts")
        joint_map = array("joint_coeff_map", np.float32) if "joint_coeff_map" in data else None
        joint_mean = array("joint_mean", np.float32) if "joint_mean" in data else None
        if joint_map is not None and (joint_mean is None or joint_map.ndim != 3 or joint_map.shape[1:] != (3, k)
                                      or joint_mean.shape != joint_map.shape[:2]):
            raise ShapeMaskError("body space joint regressor is malformed (joint_coeff_map (J, 3, k) and "
                                 "joint_mean (J, 3) go together)")
        try:
            stature = float(data.get("stature_mean_m", 1.7))
        except (TypeError, ValueError) as exc:
            raise ShapeMaskError("body space stature_mean_m is not a number") from exc
        return cls(
            mean=mean,
            basis=basis,
            sigma=sigma,
            faces=faces.astype(np.int32),
            parts=parts.astype(np.int8),
            part_names=part_names,
            joint_names=tuple(str(s) for s in data.get("joint_names", ())),
            joint_parents=array("joint_parents", np.int16, np.zeros(0)),
            joint_coeff_map=joint_map,
            joint_mean=joint_mean,
            stature_mean_m=stature,
        )

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The arrays to write with ``np.savez`` (the file's keys)."""
        out = {
            "mean": self.mean,
            "basis": self.basis,
            "sigma": self.sigma,
            "faces": self.faces,
            "parts": self.parts,
            "part_names": np.array(self.part_names),
            "joint_names": np.array(self.joint_names),
            "joint_parents": self.joint_parents,
            "stature_mean_m": np.float32(self.stature_mean_m),
        }
        if self.joint_coeff_map is not None:
            out["joint_coeff_map"] = self.joint_coeff_map
            out["joint_mean"] = self.joint_mean
        return out

    # ------------------------------------------------------------- sizes
    @property
    def n_components(self) -> int:
        return int(self.basis.shape[0])

    @property
    def n_vertices(self) -> int:
        return int(self.mean.shape[0])

    def part_mask(self, *names: str) -> np.ndarray:
        """(N,) bool: vertices that belong to any of the named parts."""
        idx = [self.part_names.index(n) for n in names]
        return np.isin(self.parts, idx)

    # ------------------------------------------------------------ mapping
    def to_vertices(self, coeffs: np.ndarray) -> np.ndarray:
        """Coefficients -> normalized vertices.

        Parameters
        ----------
        coeffs : (k,) or (B, k') float, k' <= k (missing trailing ones are zero)

        Returns
        -------
        (N, 3) or (B, N, 3) float32
        """
        c = np.asarray(coeffs, np.float32)
        single = c.ndim == 1
        c2 = c[None] if single else c
        k = c2.shape[1]
        flat = self.basis[:k].reshape(k, -1)
        v = (c2 @ flat).reshape(c2.shape[0], -1, 3) + self.mean
        return v[0] if single else v

    def to_vertices_torch(self, coeffs):
        """Differentiable torch version of :meth:`to_vertices` (same shapes)."""
        import torch

        key = (coeffs.device, coeffs.dtype)
        if key not in self._torch_cache:
            self._torch_cache[key] = (
                torch.as_tensor(self.basis.reshape(self.n_components, -1), dtype=coeffs.dtype, device=coeffs.device),
                torch.as_tensor(self.mean, dtype=coeffs.dtype, device=coeffs.device),
            )
        flat, mean = self._torch_cache[key]
        single = coeffs.ndim == 1
        c = coeffs[None] if single else coeffs
        v = (c @ flat[: c.shape[1]]).reshape(c.shape[0], -1, 3) + mean
        return v[0] if single else v

    def project(self, vertices: np.ndarray, k: int | None = None) -> np.ndarray:
        """Normalized vertices -> coefficients (orthogonal projection onto the first k).

        Parameters
        ----------
        vertices : (N, 3) or (B, N, 3), normalized frame
        k : number of components to keep (default all)
        """
        v = np.asarray(vertices, np.float32)
        single = v.ndim == 2
        v2 = v[None] if single else v
        k = self.n_components if k is None else k
        flat = self.basis[:k].reshape(k, -1)
        c = (v2 - self.mean).reshape(v2.shape[0], -1) @ flat.T
        return c[0] if single else c

    def mirror(self, coeffs: np.ndarray) -> np.ndarray:
        """Coefficients of the mirrored bodies (x -> -x: left and right swapped), projected onto the space.

        The mirror is linear in the coefficients: each vertex goes to its mirror twin, the mean body's
        vertex nearest to its own mirror image (anny's topology is symmetric; on the shipped space
        the twins are 0.4 mm apart on average). Used to read a frontal mask a second time, flipped
        (``core.nets.front_descriptors``).

        Parameters
        ----------
        coeffs : (k,) or (B, k) float

        Returns
        -------
        the same shape, float32
        """
        if not self._mirror_map:
            from scipy.spatial import cKDTree

            flip = np.array([-1.0, 1.0, 1.0], np.float32)
            _, twin = cKDTree(self.mean).query(self.mean * flip)
            basis = self.basis.reshape(self.n_components, -1)
            mirrored = (self.basis[:, twin] * flip).reshape(self.n_components, -1)
            self._mirror_map.update(matrix=mirrored @ basis.T,
                                    offset=(self.mean[twin] * flip - self.mean).reshape(-1) @ basis.T)
        matrix, offset = self._mirror_map["matrix"], self._mirror_map["offset"]
        c = np.asarray(coeffs, np.float32)
        k = c.shape[-1]
        return (c @ matrix[:k, :k] + offset[:k]).astype(np.float32)

    def sample(self, n: int, rng: np.random.Generator, scale: float = 1.0) -> np.ndarray:
        """(n, k) coefficients drawn from the Gaussian the PCA represents."""
        return (rng.standard_normal((n, self.n_components)) * self.sigma * scale).astype(np.float32)

    def joints(self, coeffs: np.ndarray) -> np.ndarray:
        """Coefficients -> (J, 3) or (B, J, 3) joint positions, normalized frame."""
        if self.joint_coeff_map is None:
            raise ShapeMaskError("this body space has no joint regressor")
        c = np.asarray(coeffs, np.float32)
        k = c.shape[-1]
        return self.joint_mean + np.einsum("jdk,...k->...jd", self.joint_coeff_map[..., :k], c)


def vertex_error_mm(pred: np.ndarray, true: np.ndarray) -> np.ndarray:
    """Per-vertex Euclidean error in mm at 1.70 m, normalized inputs (..., N, 3) -> (..., N)."""
    return np.linalg.norm(np.asarray(pred) - np.asarray(true), axis=-1) * MM_PER_UNIT
