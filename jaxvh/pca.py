"""Principal component analysis: the pose eigenspace, and the descriptor PCA of M2."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["PCA", "fit", "inverse", "transform"]


class PCA(NamedTuple):
    """mean (D,); components (k, D) orthonormal rows, by decreasing variance;
    variances (k,) their sample variances (eigenvalues of the covariance, 1/(N-1));
    total_variance () the trace of the covariance."""

    mean: jax.Array
    components: jax.Array
    variances: jax.Array
    total_variance: jax.Array


def fit(X, cumulative: float = 0.95, n_components: int | None = None) -> PCA:
    """PCA of X (N, D). Keeps `n_components` if given, else the fewest components
    whose cumulative share of the variance is >= `cumulative`."""
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2 or X.shape[0] < 2:
        raise ValueError(f"PCA needs data of shape (N >= 2, D), got {X.shape}")
    if not np.all(np.isfinite(X)):
        raise ValueError("PCA data contains non-finite values")
    mean = X.mean(0)
    _, s, Vt = np.linalg.svd(X - mean, full_matrices=False)
    eig = s**2 / (X.shape[0] - 1)
    if n_components is None:
        if not 0.0 < cumulative <= 1.0:
            raise ValueError(f"cumulative must lie in (0, 1], got {cumulative}")
        share = np.cumsum(eig) / eig.sum()
        n_components = int(np.searchsorted(share, cumulative - 1e-12) + 1)
    elif not 1 <= n_components <= len(eig):
        raise ValueError(f"n_components must lie in [1, {len(eig)}], got {n_components}")
    k = n_components
    return PCA(jnp.asarray(mean), jnp.asarray(Vt[:k]), jnp.asarray(eig[:k]), jnp.asarray(eig.sum()))


def transform(pca: PCA, x: jax.Array) -> jax.Array:
    """Coordinates of one point in the eigenspace; (D,) -> (k,)."""
    return pca.components @ (x - pca.mean)


def inverse(pca: PCA, z: jax.Array) -> jax.Array:
    """Point of the data space from eigenspace coordinates; (k,) -> (D,)."""
    return pca.mean + z @ pca.components
