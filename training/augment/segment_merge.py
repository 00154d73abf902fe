"""Augmentation by segment-and-merge (paper, "Segmented principal component analysis").

A body is cut into the torso, the legs, the arms and the head (the parts of
``BodySpace.parts``). The torso, the legs and the arms each get their own PCA
model over the base bodies; the head is taken as it is and scaled to the neck
seam. A new body takes its torso from one base individual, its legs, arms and
head from three others, scales the legs and the arms so that the legs/torso
and arms/torso length ratios hit chosen values of the measured ratio
distribution (``mu + {-3, -1.5, 0, 1.5, 3} s``; the arms' level is taken on the
arms/torso distribution given the legs' target, since the two ratios
correlate), scales the regions around the
seams so that the parts meet, smooths a band over each seam, renormalizes
(z spans [-1, 1]) and projects the result into the body space with k = 50 and
into the subspaces k = 30, 15, 5 for extra individuals.

Everything is batched: the seam geometry (which vertices form a seam, how a
seam's displacement spreads into its part, which vertices are smoothed) is
fixed by the topology and precomputed once on the mean body.

Lengths (normalized units, the same on every body because they are centroids
of fixed vertex sets):

- a *seam centroid*: the centroid of a part's vertices that share an edge with
  the torso (its seam ring);
- leg length: seam centroid to the centroid of the leg's lowest vertices (sole);
- arm length: seam centroid to the centroid of the arm's vertices farthest from
  it on the mean body (finger tips);
- torso length: neck seam centroid to the midpoint of the two hip seam centroids;
- legs/torso ratio: mean leg length over torso length; arms/torso likewise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from shapemask_studio.core.body_space import BodySpace, normalize_vertices

#: Parts that are cut off the torso and attached again, in this order.
LIMBS = ("head", "arm_l", "arm_r", "leg_l", "leg_r")
#: Ratio levels of the paper, in units of the ratio distribution's std.
PAPER_LEVELS = (-3.0, -1.5, 0.0, 1.5, 3.0)
#: Body-space subspaces the merged bodies are projected into (paper: 50 and 5, 15, 30).
PAPER_SUBSPACES = (50, 30, 15, 5)


# ------------------------------------------------------------------ topology
@dataclass(frozen=True)
class Landmarks:
    """Fixed vertex sets of the topology (indices into the N vertices).

    Attributes
    ----------
    part_idx : dict name -> (n,) int64
        Vertices of each part.
    ring : dict limb -> (r,) int64
        The limb's vertices that share an edge with a torso vertex (its seam).
    tip : dict limb -> (t,) int64
        Legs: the lowest vertices (sole); arms: the farthest from the seam
        (finger tips); chosen on the mean body. Not defined for the head.
    hip_idx : (h,) int64
        Torso and leg vertices within a slab around the hip seams, for the hip width.
    """

    part_idx: dict
    ring: dict
    tip: dict
    hip_idx: np.ndarray

    #: Order of the centroids returned by :meth:`centroid_weights`.
    CENTROIDS = ("ring_head", "ring_arm_l", "ring_arm_r", "ring_leg_l", "ring_leg_r",
                 "tip_arm_l", "tip_arm_r", "tip_leg_l", "tip_leg_r")

    @classmethod
    def from_space(cls, space: BodySpace, n_tip: int = 20, hip_slab: float = 0.03) -> "Landmarks":
        """Find the seams and tips of ``space``'s topology on its mean body.

        Parameters
        ----------
        space : BodySpace
        n_tip : int
            Vertices averaged into a limb's tip.
        hip_slab : float
            Half height (normalized units) of the slab around the hip seams.
        """
        parts, mean = space.parts, space.mean
        names = space.part_names
        part_idx = {n: np.flatnonzero(parts == i) for i, n in enumerate(names)}
        torso = names.index("torso")
        f = space.faces
        edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
        edges = np.concatenate([edges, edges[:, ::-1]])
        ring, tip = {}, {}
        for limb in LIMBS:
            li = names.index(limb)
            hit = edges[(parts[edges[:, 0]] == li) & (parts[edges[:, 1]] == torso), 0]
            ring[limb] = np.unique(hit)
            if len(ring[limb]) < 3:
                raise ValueError(f"part {limb} touches the torso at {len(ring[limb])} vertices; need a seam")
            idx = part_idx[limb]
            if limb.startswith("leg"):
                tip[limb] = idx[np.argsort(mean[idx, 2])[:n_tip]]
            elif limb.startswith("arm"):
                d = np.linalg.norm(mean[idx] - mean[ring[limb]].mean(0), axis=1)
                tip[limb] = idx[np.argsort(d)[-n_tip:]]
        z_hip = 0.5 * (mean[ring["leg_l"], 2].mean() + mean[ring["leg_r"], 2].mean())
        trunk = np.concatenate([part_idx["torso"], part_idx["leg_l"], part_idx["leg_r"]])
        hip_idx = np.sort(trunk[np.abs(mean[trunk, 2] - z_hip) < hip_slab])
        return cls(part_idx=part_idx, ring=ring, tip=tip, hip_idx=hip_idx)

    def centroid_weights(self, n_vertices: int) -> sp.csr_matrix:
        """(9, N) sparse averaging matrix of the centroids in :attr:`CENTROIDS` order."""
        sets = [self.ring[l] for l in LIMBS] + [self.tip[l] for l in ("arm_l", "arm_r", "leg_l", "leg_r")]
        rows = np.concatenate([np.full(len(s), i) for i, s in enumerate(sets)])
        vals = np.concatenate([np.full(len(s), 1.0 / len(s)) for s in sets])
        return sp.csr_matrix((vals, (rows, np.concatenate(sets))), shape=(len(sets), n_vertices))


def ratios_from_centroids(c: np.ndarray) -> np.ndarray:
    """Legs/torso and arms/torso length ratios from landmark centroids.

    Parameters
    ----------
    c : (B, 9, 3) float
        Centroids in :attr:`Landmarks.CENTROIDS` order.

    Returns
    -------
    (B, 2) float64
        Columns: legs/torso, arms/torso.
    """
    c = np.asarray(c, np.float64)
    neck, arm_l, arm_r, leg_l, leg_r = (c[:, i] for i in range(5))
    tip_arm_l, tip_arm_r, tip_leg_l, tip_leg_r = (c[:, i] for i in range(5, 9))
    torso = np.linalg.norm(neck - 0.5 * (leg_l + leg_r), axis=1)
    legs = 0.5 * (np.linalg.norm(tip_leg_l - leg_l, axis=1) + np.linalg.norm(tip_leg_r - leg_r, axis=1))
    arms = 0.5 * (np.linalg.norm(tip_arm_l - arm_l, axis=1) + np.linalg.norm(tip_arm_r - arm_r, axis=1))
    return np.stack([legs / torso, arms / torso], axis=1)


def ratios_from_vertices(vertices: np.ndarray, landmarks: Landmarks) -> np.ndarray:
    """(B, N, 3) bodies -> (B, 2) legs/torso and arms/torso ratios (scale-free)."""
    v = np.asarray(vertices)
    w = landmarks.centroid_weights(v.shape[1])
    c = np.stack([w @ vi for vi in v.astype(np.float64)])
    return ratios_from_centroids(c)


def body_measures(space: BodySpace, coeffs: np.ndarray, landmarks: Landmarks,
                  batch: int = 4096) -> dict[str, np.ndarray]:
    """Part ratios and hip width of bodies given by coefficients, without whole meshes.

    The landmarks are centroids of fixed vertex sets, so they are linear in the
    coefficients; only the hip slab's vertices are ever reconstructed.

    Parameters
    ----------
    space : BodySpace
    coeffs : (B, k') float, k' <= k
    landmarks : Landmarks
    batch : int
        Bodies per step of the hip-width reconstruction.

    Returns
    -------
    dict with ``legs_torso (B,)``, ``arms_torso (B,)`` and ``hip_width (B,)``: the
    x extent of the hip slab as a fraction of the body height (z spans 2 units
    in the normalized frame, hence the half).
    """
    c = np.asarray(coeffs, np.float64)
    k = c.shape[1]
    w = landmarks.centroid_weights(space.n_vertices)
    mean_c = w @ space.mean.astype(np.float64)  # (9, 3)
    basis_c = np.stack([w @ space.basis[i].astype(np.float64) for i in range(k)])  # (k, 9, 3)
    r = ratios_from_centroids(mean_c + np.einsum("bk,kjd->bjd", c, basis_c))
    hip = landmarks.hip_idx
    hx_mean = space.mean[hip, 0].astype(np.float64)
    hx_basis = space.basis[:k, hip, 0].astype(np.float64)  # (k, h)
    width = np.empty(len(c))
    for s in range(0, len(c), batch):
        x = hx_mean + c[s:s + batch] @ hx_basis
        width[s:s + batch] = (x.max(axis=1) - x.min(axis=1)) / 2.0
    return {"legs_torso": r[:, 0], "arms_torso": r[:, 1], "hip_width": width}


# --------------------------------------------------------------- part models
@dataclass(frozen=True)
class PartModel:
    """PCA of one part over the base bodies, in the part's local frame.

    Attributes
    ----------
    name : str
        ``torso``, ``legs`` or ``arms``.
    idx : (n,) int64
        Vertices of the model (into the body's N vertices).
    mean : (n, 3) float32
        Mean part, local frame.
    basis : (m, n, 3) float32
        Orthonormal principal directions (as (m, 3n)), by decreasing variance.
    sigma : (m,) float32
        Std of each part coefficient over the base bodies.
    base_coeffs : (B, m) float32
        Part coefficients of each base body.
    """

    name: str
    idx: np.ndarray
    mean: np.ndarray
    basis: np.ndarray
    sigma: np.ndarray
    base_coeffs: np.ndarray

    def reconstruct(self, coeffs: np.ndarray) -> np.ndarray:
        """(B, m') part coefficients, m' <= m -> (B, n, 3) float32 local-frame vertices."""
        m = coeffs.shape[1]
        flat = self.basis[:m].reshape(m, -1)
        return (np.asarray(coeffs, np.float32) @ flat).reshape(len(coeffs), -1, 3) + self.mean

    def variance_kept(self, m: int) -> float:
        """Fraction of the part's variance in its first ``m`` components."""
        v = self.sigma.astype(np.float64) ** 2
        return float(v[:m].sum() / v.sum())


def _local_linear(space: BodySpace, idx: np.ndarray, anchors: list[np.ndarray],
                  anchor_of: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Local-frame part vertices as a linear function of the body coefficients.

    Vertex ``idx[i]`` is taken relative to the centroid of ``anchors[anchor_of[i]]``.

    Returns
    -------
    offset : (n, 3) float64
        The part of the mean body.
    linear : (k, n, 3) float64
        So that ``local(c) = offset + einsum("k,knd->nd", c, linear)``.
    """
    def local(x: np.ndarray) -> np.ndarray:  # x: (..., N, 3)
        cents = np.stack([x[..., a, :].mean(axis=-2) for a in anchors], axis=-2)
        return x[..., idx, :] - cents[..., anchor_of, :]

    return local(space.mean.astype(np.float64)), local(space.basis.astype(np.float64))


def build_part_model(space: BodySpace, base_coeffs: np.ndarray, name: str, idx: np.ndarray,
                     anchors: list[np.ndarray], anchor_of: np.ndarray) -> PartModel:
    """PCA of a part's local-frame vertices over the base bodies.

    The part's vertices are linear in the body coefficients (``local(c) =
    offset + c @ linear``), so the centred data matrix of the B base bodies is
    ``(C - mean(C)) @ linear`` with rank <= k. Its PCA is therefore taken from
    the SVD of a (k, 3n) matrix instead of the (B, 3n) one: exactly the PCA of
    the reconstructed base bodies' part vertices, at a fraction of the cost.

    Parameters
    ----------
    space : BodySpace
    base_coeffs : (B, k) float
        Body coefficients of the base bodies.
    name : str
    idx : (n,) int
        The part's vertices.
    anchors, anchor_of
        Local frame: vertex ``idx[i]`` relative to the centroid of
        ``anchors[anchor_of[i]]`` (e.g. each leg relative to its hip seam).
    """
    offset, linear = _local_linear(space, idx, anchors, anchor_of)
    k = linear.shape[0]
    lin = linear.reshape(k, -1)
    c = np.asarray(base_coeffs, np.float64)
    c_mean = c.mean(axis=0)
    u, s, wt = np.linalg.svd(c - c_mean, full_matrices=False)  # (B,k) (k,) (k,k)
    u2, s2, vt = np.linalg.svd((s[:, None] * wt) @ lin, full_matrices=False)  # (k,k) (k,) (k,3n)
    keep = s2 > s2[0] * 1e-6  # translation-free frames can lose a few directions
    basis = vt[keep]
    sigma = s2[keep] / np.sqrt(max(len(c) - 1, 1))
    coeffs = (u @ u2[:, keep]) * s2[keep]
    mean = offset + (c_mean @ lin).reshape(-1, 3)
    return PartModel(name=name, idx=np.asarray(idx), mean=mean.astype(np.float32),
                     basis=basis.reshape(-1, len(idx), 3).astype(np.float32),
                     sigma=sigma.astype(np.float32), base_coeffs=coeffs.astype(np.float32))


def _smoothstep_falloff(d: np.ndarray, band: float) -> np.ndarray:
    """1 at d = 0, 0 from d >= band, C1 in between."""
    t = np.clip(d / band, 0.0, 1.0)
    return 1.0 - t * t * (3.0 - 2.0 * t)


class SegmentMerger:
    """Cuts and recombines base bodies; all seam geometry precomputed.

    Parameters
    ----------
    space : BodySpace
    base_coeffs : (B, k) float
        Body coefficients of the base (training) bodies: the donors.
    part_components : int
        Part-model components kept when a donor's part is rebuilt from its part
        model (the "representative components"); more keeps more of the donor.
    seam_band : float
        Distance (normalized units, on the mean body) from a seam over which a
        limb's cross-section is scaled to the seam and the seam's remaining
        mismatch fades out.
    smooth_band : float
        Vertices within this distance of a seam, on both sides, are smoothed.
    smooth_iters : int
        Laplacian iterations over the smoothing band.
    """

    def __init__(self, space: BodySpace, base_coeffs: np.ndarray, part_components: int = 30,
                 seam_band: float = 0.12, smooth_band: float = 0.04, smooth_iters: int = 10):
        self.space = space
        self.base_coeffs = np.asarray(base_coeffs, np.float32)
        self.part_components = int(part_components)
        self.smooth_iters = int(smooth_iters)
        lm = self.landmarks = Landmarks.from_space(space)
        pi, ring = lm.part_idx, lm.ring
        mean = space.mean.astype(np.float64)

        # Torso model: the torso plus every limb's seam ring, so that one
        # reconstruction gives both the torso and where each limb must attach.
        torso_idx = np.concatenate([pi["torso"]] + [ring[l] for l in LIMBS])
        bounds = np.cumsum([len(pi["torso"])] + [len(ring[l]) for l in LIMBS])
        self.torso_rings = {l: np.arange(bounds[i], bounds[i + 1]) for i, l in enumerate(LIMBS)}
        self.torso = build_part_model(space, base_coeffs, "torso", torso_idx, [pi["torso"]],
                                      np.zeros(len(torso_idx), np.int64))
        self._torso_pos = (mean[pi["torso"]].mean(0), space.basis[:, pi["torso"]].astype(np.float64).mean(1))
        self.legs = self._limb_model("legs", ("leg_l", "leg_r"))
        self.arms = self._limb_model("arms", ("arm_l", "arm_r"))
        self.slot = {}  # where each limb's vertices sit in its part model
        for model, pair in ((self.legs, ("leg_l", "leg_r")), (self.arms, ("arm_l", "arm_r"))):
            n0 = len(pi[pair[0]])
            self.slot[pair[0]], self.slot[pair[1]] = np.arange(n0), np.arange(n0, len(model.idx))
        self.ring_in = {l: np.searchsorted(pi[l], ring[l]) for l in LIMBS}
        self.tip_in = {l: np.searchsorted(pi[l], lm.tip[l]) for l in lm.tip}

        self._head_basis = space.basis[:, pi["head"]].reshape(len(space.basis), -1)  # (k, 3 n_head)

        # Near a seam: falloff (1 on the ring, 0 from seam_band on) and the
        # inverse-distance weights of the 4 nearest ring vertices, through which
        # the ring's remaining mismatch spreads into the limb.
        self.falloff, self.spread = {}, {}
        for l in LIMBS:
            pts, rpts = mean[pi[l]], mean[ring[l]]
            d, j = cKDTree(rpts).query(pts, k=min(4, len(rpts)))
            w = 1.0 / np.maximum(d, 1e-9) ** 2
            w[d[:, 0] < 1e-9] = np.eye(w.shape[1])[0]  # ring vertices take their own mismatch exactly
            w /= w.sum(axis=1, keepdims=True)
            fall = _smoothstep_falloff(d[:, 0], seam_band)
            dense = np.zeros((len(pts), len(rpts)), np.float32)
            np.add.at(dense, (np.arange(len(pts))[:, None], j), w * fall[:, None])
            self.spread[l], self.falloff[l] = dense, fall.astype(np.float32)[None, :, None]

        # A donor head is scaled by (neck-ring ratio) ** head_exponent, the slope of
        # log head size on log neck-ring size over the base bodies: the head size the
        # new neck predicts. Scaling it by the full ring ratio would give heads
        # outside the population: necks vary more than heads, and only partly with them.
        size_h, size_r = [], []
        head = pi["head"]
        for s in range(0, len(self.base_coeffs), 512):
            c = self.base_coeffs[s:s + 512]
            hv = space.mean[head] + (c @ self._head_basis).reshape(len(c), -1, 3)
            rc = hv[:, self.ring_in["head"]]
            size_h.append(_rms(hv - rc.mean(1, keepdims=True)))
            size_r.append(_rms(rc - rc.mean(1, keepdims=True)))
        lh, lr = np.log(np.concatenate(size_h)), np.log(np.concatenate(size_r))
        slope = np.cov(lh, lr)[0, 1] / max(np.var(lr, ddof=1), 1e-12) if len(lh) > 2 else 1.0
        self.head_exponent = float(np.clip(slope, 0.0, 1.0))

        # Smoothing band and its uniform-Laplacian rows (mean of the neighbours).
        all_rings = np.concatenate([ring[l] for l in LIMBS])
        self.band = np.flatnonzero(cKDTree(mean[all_rings]).query(mean, k=1)[0] < smooth_band)
        f = space.faces
        e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
        e = np.concatenate([e, e[:, ::-1]])
        n = space.n_vertices
        adj = sp.csr_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
        adj.data[:] = 1.0  # an edge shared by two faces counts once
        deg = np.asarray(adj.sum(axis=1)).ravel()
        self.band_avg = (sp.diags(1.0 / deg) @ adj).tocsr()[self.band].astype(np.float32)

    def _limb_model(self, name: str, pair: tuple[str, str]) -> PartModel:
        lm = self.landmarks
        idx = np.concatenate([lm.part_idx[l] for l in pair])
        anchor_of = np.concatenate([np.full(len(lm.part_idx[l]), i) for i, l in enumerate(pair)])
        return build_part_model(self.space, self.base_coeffs, name, idx, [lm.ring[l] for l in pair], anchor_of)

    # ------------------------------------------------------------ statistics
    def base_ratios(self) -> np.ndarray:
        """(B, 2) legs/torso and arms/torso ratios of the base bodies."""
        m = body_measures(self.space, self.base_coeffs, self.landmarks)
        return np.stack([m["legs_torso"], m["arms_torso"]], axis=1)

    # --------------------------------------------------------------- merging
    def _part(self, model: PartModel, donors: np.ndarray) -> np.ndarray:
        return model.reconstruct(model.base_coeffs[donors, : self.part_components])

    def merge(self, torso: np.ndarray, legs: np.ndarray, arms: np.ndarray, head: np.ndarray,
              legs_torso: np.ndarray, arms_torso: np.ndarray) -> np.ndarray:
        """Merge parts of base bodies into new bodies.

        Parameters
        ----------
        torso, legs, arms, head : (B,) int
            Donor of each part (indices into ``base_coeffs``).
        legs_torso, arms_torso : (B,) float
            Target length ratios; the legs and the arms are scaled along their
            axes to reach them.

        Returns
        -------
        (B, N, 3) float32
            Merged bodies, renormalized (z spans [-1, 1]), not projected.
        """
        space, pi = self.space, self.landmarks.part_idx
        c_torso = self.base_coeffs[torso]
        t_pos = self._torso_pos[0] + c_torso.astype(np.float64) @ self._torso_pos[1]
        t_abs = self._part(self.torso, torso) + t_pos[:, None, :].astype(np.float32)
        out = np.empty((len(torso), space.n_vertices, 3), np.float32)
        out[:, pi["torso"]] = t_abs[:, : len(pi["torso"])]

        target = {l: t_abs[:, self.torso_rings[l]] for l in LIMBS}  # (B, r, 3): where each ring goes
        centre = {l: target[l].mean(axis=1) for l in LIMBS}
        torso_len = np.linalg.norm(centre["head"] - 0.5 * (centre["leg_l"] + centre["leg_r"]), axis=1)

        # Each limb from its donor, relative to its own seam centroid.
        leg_v, arm_v = self._part(self.legs, legs), self._part(self.arms, arms)
        donor = {"leg_l": leg_v[:, self.slot["leg_l"]], "leg_r": leg_v[:, self.slot["leg_r"]],
                 "arm_l": arm_v[:, self.slot["arm_l"]], "arm_r": arm_v[:, self.slot["arm_r"]],
                 "head": space.mean[pi["head"]] + (self.base_coeffs[head] @ self._head_basis).reshape(
                     len(head), -1, 3)}
        donor = {l: v - v[:, self.ring_in[l]].mean(axis=1, keepdims=True) for l, v in donor.items()}

        # Length scale along each limb's axis: a pair shares one, set by the ratio.
        axis, s_len = {}, {}
        for pair, ratio in ((("leg_l", "leg_r"), legs_torso), (("arm_l", "arm_r"), arms_torso)):
            lengths = []
            for l in pair:
                q = donor[l][:, self.tip_in[l]].mean(axis=1)  # the ring centroid is at 0
                lengths.append(np.linalg.norm(q, axis=1))
                axis[l] = (q / lengths[-1][:, None])[:, None, :]
            s = np.asarray(ratio, np.float32) * torso_len / (0.5 * (lengths[0] + lengths[1]))
            s_len[pair[0]] = s_len[pair[1]] = s[:, None, None]

        for l in LIMBS:
            q = donor[l]
            s_ring = (_rms(target[l] - centre[l][:, None]) / _rms(q[:, self.ring_in[l]]))[:, None, None]
            if l == "head":
                q = q * s_ring ** self.head_exponent
            else:
                # Across the limb, the cross-section is scaled to the seam ring near
                # the seam and keeps the donor's girth away from it; along the
                # limb, the whole limb takes the length scale.
                along = (q * axis[l]).sum(-1, keepdims=True) * axis[l]
                q = (1.0 + (s_ring - 1.0) * self.falloff[l]) * (q - along) + s_len[l] * along
            p = centre[l][:, None, :] + q
            mismatch = target[l] - p[:, self.ring_in[l]]
            out[:, pi[l]] = p + np.einsum("nr,brd->bnd", self.spread[l], mismatch)

        # Smooth the change from the torso donor's own body rather than the merged
        # body itself, so the smoothing irons out seam kinks but leaves the
        # donor's anatomy (creases at the armpits and the crotch) as it was.
        ref = space.to_vertices(c_torso)
        out -= ref
        self._smooth(out)
        out += ref
        return normalize_vertices(out)[0]

    def _smooth(self, v: np.ndarray, step: float = 0.5) -> None:
        """Laplacian smoothing of the seam band of v (B, N, 3), in place."""
        b, n, _ = v.shape
        flat = np.ascontiguousarray(v.transpose(1, 0, 2).reshape(n, b * 3))
        for _ in range(self.smooth_iters):
            flat[self.band] += step * (self.band_avg @ flat - flat[self.band])
        v[:] = flat.reshape(n, b, 3).transpose(1, 0, 2)

    def generate(self, n_merges: int, rng: np.random.Generator, ratio_mean: np.ndarray,
                 ratio_cov: np.ndarray, levels=PAPER_LEVELS, subspaces=PAPER_SUBSPACES,
                 arms_given_legs: bool = True, batch: int = 256) -> dict[str, np.ndarray]:
        """Merge random part donors at the ratio levels and project into the body space.

        Parameters
        ----------
        n_merges : int
            Merged bodies; each gives ``len(subspaces)`` individuals.
        rng : numpy.random.Generator
        ratio_mean : (2,) float
            Mean of the legs/torso and arms/torso ratios over the base bodies.
        ratio_cov : (2, 2) float
            Their covariance.
        levels : sequence of float
            The legs/torso target is ``mean + level * std``; each level is used
            equally often, and the arms draw their level independently.
        subspaces : sequence of int
            Numbers of body-space components the merged body is projected onto.
        arms_given_legs : bool
            Apply the arms' level to the arms/torso distribution *given* the
            legs' target (Gaussian conditional), instead of its marginal. The two
            ratios correlate (limbs grow together), so independent extreme levels
            ask for bodies many sigmas outside the population (short legs with
            long arms), most of which the +-4 sigma check would then drop.
        batch : int
            Merged bodies per batch (memory ~ 5 copies of batch * N * 12 bytes).

        Returns
        -------
        dict with
            ``coeffs (n_merges, S, k) float32``: projections, zero beyond each
            subspace's k (S = len(subspaces));
            ``donors (n_merges, 4) int64``: torso, legs, arms and head donors;
            ``level (n_merges, 2) float64``: legs and arms levels (units of std);
            ``target (n_merges, 2)``: target ratios;
            ``merged_ratio (n_merges, 2)``: ratios measured on the merged mesh;
            ``projected_ratio (n_merges, S, 2)``: ratios of each projection.
        """
        levels = np.asarray(levels, np.float64)
        mu, cov = np.asarray(ratio_mean, np.float64), np.asarray(ratio_cov, np.float64)
        std = np.sqrt(np.diag(cov))
        k = self.space.n_components
        donors = rng.integers(len(self.base_coeffs), size=(n_merges, 4))
        level = levels[np.stack([rng.permutation(np.arange(n_merges) % len(levels)) for _ in range(2)], axis=1)]
        legs = mu[0] + level[:, 0] * std[0]
        if arms_given_legs:
            rho = cov[0, 1] / (std[0] * std[1])
            arms = mu[1] + rho * std[1] * level[:, 0] + level[:, 1] * std[1] * np.sqrt(max(1 - rho ** 2, 0.0))
        else:
            arms = mu[1] + level[:, 1] * std[1]
        target = np.stack([legs, arms], axis=1)
        coeffs = np.zeros((n_merges, len(subspaces), k), np.float32)
        merged_ratio = np.empty((n_merges, 2))
        for s in range(0, n_merges, batch):
            e = min(s + batch, n_merges)
            d = donors[s:e]
            v = self.merge(d[:, 0], d[:, 1], d[:, 2], d[:, 3], target[s:e, 0], target[s:e, 1])
            merged_ratio[s:e] = ratios_from_vertices(v, self.landmarks)
            full = self.space.project(v)
            # The basis is orthonormal: projecting onto the first k' components
            # is the full projection truncated.
            for j, kk in enumerate(subspaces):
                coeffs[s:e, j, :kk] = full[:, :kk]
        m = body_measures(self.space, coeffs.reshape(-1, k), self.landmarks)
        projected = np.stack([m["legs_torso"], m["arms_torso"]], axis=1).reshape(n_merges, len(subspaces), 2)
        return {"coeffs": coeffs, "donors": donors, "level": level, "target": target,
                "merged_ratio": merged_ratio, "projected_ratio": projected}


def _rms(q: np.ndarray) -> np.ndarray:
    """(B, n, 3) offsets -> (B,) root-mean-square length."""
    return np.sqrt((q.astype(np.float64) ** 2).sum(-1).mean(-1))
