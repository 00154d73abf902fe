"""Augmentation by interpolation and by sampling (paper, "Interpolating and random sampling").

Two schemes over body-space coefficients, both functions of a seeded
``numpy.random.Generator`` that return arrays (the pipeline does the I/O):

- :func:`interpolate_centroids`: k-means over the base bodies' coefficients,
  then bodies on segments between *cluster centroids* (not between random
  bodies, as the paper insists: centroids stay close to the data, so these
  bodies raise the share of near-original shapes);
- :func:`sample_gaussian`: draws from the Gaussian the PCA represents,
  ``N(0, sigma_i^2)`` independently per coefficient.

Coefficients are the raw body-space ones (not whitened). Because the basis is
orthonormal, Euclidean distance between coefficient vectors is the RMS vertex
distance between the bodies (times sqrt(N)), so k-means runs on them directly.
"""

from __future__ import annotations

import numpy as np


def kmeans(x: np.ndarray, n_clusters: int, rng: np.random.Generator, n_iter: int = 100,
           tol: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """Lloyd's k-means with k-means++ seeding.

    Written here rather than taken from scikit-learn so the stage has no extra
    dependency and its result depends only on ``rng``.

    Parameters
    ----------
    x : (B, k) float
        Points (body coefficients).
    n_clusters : int
        Number of clusters, ``<= B``.
    rng : numpy.random.Generator
    n_iter : int
        Maximum Lloyd iterations.
    tol : float
        Stop when no centroid moves more than ``tol`` (same units as ``x``).

    Returns
    -------
    centroids : (n_clusters, k) float64
    labels : (B,) int64
        Cluster of each point.
    """
    x = np.asarray(x, np.float64)
    b = x.shape[0]
    if not 1 <= n_clusters <= b:
        raise ValueError(f"n_clusters={n_clusters} must lie in [1, {b}]")
    sq = np.einsum("ij,ij->i", x, x)

    def sq_dist(c: np.ndarray) -> np.ndarray:  # (B, C) squared distances, without (B, C, k)
        return np.maximum(sq[:, None] - 2 * x @ c.T + np.einsum("ij,ij->i", c, c)[None], 0.0)

    # k-means++: each new seed drawn with probability proportional to D^2.
    centroids = np.empty((n_clusters, x.shape[1]))
    centroids[0] = x[rng.integers(b)]
    d2 = sq_dist(centroids[:1])[:, 0]
    for i in range(1, n_clusters):
        total = d2.sum()
        pick = rng.choice(b, p=d2 / total) if total > 0 else rng.integers(b)
        centroids[i] = x[pick]
        d2 = np.minimum(d2, sq_dist(centroids[i:i + 1])[:, 0])

    labels = np.zeros(b, np.int64)
    for _ in range(n_iter):
        labels = sq_dist(centroids).argmin(axis=1)
        counts = np.bincount(labels, minlength=n_clusters)
        sums = np.zeros_like(centroids)
        np.add.at(sums, labels, x)
        new = centroids.copy()
        filled = counts > 0
        new[filled] = sums[filled] / counts[filled, None]
        # An empty cluster restarts on the point farthest from its centroid, so
        # that the result always has n_clusters distinct centroids.
        for j in np.flatnonzero(~filled):
            far = sq_dist(new).min(axis=1).argmax()
            new[j] = x[far]
        shift = np.abs(new - centroids).max()
        centroids = new
        if shift <= tol:
            break
    labels = sq_dist(centroids).argmin(axis=1)
    return centroids, labels


def interpolate_centroids(centroids: np.ndarray, n: int, rng: np.random.Generator) -> tuple[np.ndarray, dict]:
    """Bodies on segments between pairs of distinct cluster centroids.

    Parameters
    ----------
    centroids : (C, k) float, C >= 2
        Cluster centroids in coefficient space.
    n : int
        Number of bodies.
    rng : numpy.random.Generator

    Returns
    -------
    coeffs : (n, k) float32
        ``c_i + t (c_j - c_i)`` with ``i != j`` uniform and ``t ~ U(0, 1)``.
    info : dict
        ``pairs (n, 2) int64`` and ``t (n,) float64``.
    """
    c = np.asarray(centroids, np.float64)
    if c.shape[0] < 2:
        raise ValueError("need at least two centroids to interpolate")
    i = rng.integers(c.shape[0], size=n)
    # Draw j from the other C-1 centroids so that i != j without rejection.
    j = (i + rng.integers(1, c.shape[0], size=n)) % c.shape[0]
    # Open interval (0, 1): t = 0 or 1 would copy a centroid.
    t = rng.uniform(np.nextafter(0.0, 1.0), 1.0, size=n)
    coeffs = c[i] + t[:, None] * (c[j] - c[i])
    return coeffs.astype(np.float32), {"pairs": np.stack([i, j], axis=1), "t": t}


def sample_gaussian(sigma: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Coefficients drawn from ``N(0, sigma_i^2)`` independently per component.

    Parameters
    ----------
    sigma : (k,) float
        Std of each body-space coefficient over the population.
    n : int
    rng : numpy.random.Generator

    Returns
    -------
    (n, k) float32
    """
    sigma = np.asarray(sigma, np.float64)
    return (rng.standard_normal((n, sigma.shape[0])) * sigma).astype(np.float32)
