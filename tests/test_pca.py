import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxvh import pca


def _low_rank(n=200, D=12, rank=3, noise=0.01, seed=0):
    rng = np.random.default_rng(seed)
    basis = np.linalg.qr(rng.normal(size=(D, rank)))[0].T
    Z = rng.normal(size=(n, rank)) * np.array([5.0, 2.0, 1.0])[:rank]
    return Z @ basis + noise * rng.normal(size=(n, D)) + rng.normal(size=D)


def test_pca_matches_covariance_eigendecomposition():
    X = _low_rank()
    p = pca.fit(X, n_components=3)
    eig, vec = np.linalg.eigh(np.cov(X.T))
    np.testing.assert_allclose(p.variances, eig[::-1][:3], rtol=1e-6)
    overlap = np.abs(np.asarray(p.components) @ vec[:, ::-1][:, :3])
    np.testing.assert_allclose(overlap, np.eye(3), atol=1e-6)


def test_pca_cumulative_picks_known_rank():
    # variances 25 : 4 : 1 of 30 in all -> shares 0.83, 0.97, 1.0
    assert pca.fit(_low_rank(), cumulative=0.99).components.shape == (3, 12)
    assert pca.fit(_low_rank(), cumulative=0.95).components.shape == (2, 12)
    assert pca.fit(_low_rank(), cumulative=0.5).components.shape == (1, 12)


def test_pca_reconstruction_error_equals_discarded_eigenvalues():
    X = _low_rank(noise=0.3)
    p = pca.fit(X, n_components=2)
    R = jax.vmap(lambda x: pca.inverse(p, pca.transform(p, x)))(jnp.asarray(X))
    err = np.sum((X - np.asarray(R)) ** 2) / (len(X) - 1)
    np.testing.assert_allclose(err, float(p.total_variance - p.variances.sum()), rtol=1e-4)


def test_pca_inverse_of_transform_is_identity_on_full_rank():
    X = _low_rank(D=5, noise=0.2)
    p = pca.fit(X, n_components=5)
    z = jax.jit(jax.vmap(lambda x: pca.transform(p, x)))(jnp.asarray(X))
    np.testing.assert_allclose(jax.vmap(lambda v: pca.inverse(p, v))(z), X, atol=1e-4)


def test_pca_rejects_bad_input():
    with pytest.raises(ValueError, match="shape"):
        pca.fit(np.zeros(5))
    with pytest.raises(ValueError, match="non-finite"):
        pca.fit(np.full((4, 2), np.nan))
    with pytest.raises(ValueError, match="n_components"):
        pca.fit(_low_rank(), n_components=40)
