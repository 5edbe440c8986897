import importlib.util

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxvh import rvm


def sinc_data(n=200, noise=0.1, seed=0):
    rng = np.random.default_rng(seed)
    X = rng.uniform(-10, 10, size=(n, 1))
    Xt = np.linspace(-10, 10, 400)[:, None]
    f = lambda x: np.sinc(x[:, 0] / np.pi)
    return X, f(X) + noise * rng.normal(size=n), Xt, f(Xt)


def _rmse(model, Xt, yt):
    mean, _ = jax.vmap(lambda x: rvm.predict(model, x))(jnp.asarray(Xt, jnp.float32))
    return float(np.sqrt(np.mean((np.asarray(mean)[:, 0] - yt) ** 2)))


def test_rvm_recovers_known_sparse_weights():
    rng = np.random.default_rng(1)
    X = np.sort(rng.uniform(0, 20, size=(120, 1)), axis=0)
    true = [10, 40, 75, 110]                        # shared support of all three outputs
    W = rng.normal(size=(4, 3)) * 2 + np.sign(rng.normal(size=(4, 3)))
    Phi = np.asarray(rvm.design_matrix(jnp.asarray(X), jnp.asarray(X[true]), 1.0))[:, :-1]
    Y = Phi @ W + 0.01 * rng.normal(size=(120, 3))
    model, info = rvm.fit(X, Y, lengthscale=1.0)
    assert info.converged and info.relevance_vectors <= 12
    centres = np.asarray(model.centres)[:, 0]
    found = np.abs(centres[None, :] - X[true]).argmin(axis=1)
    assert np.abs(centres[found] - X[true, 0]).max() < 1e-5   # the true centres were chosen
    weights = np.asarray(model.weights)[:-1] * np.asarray(model.y_scale)
    np.testing.assert_allclose(weights[found], W, atol=0.05)
    assert np.abs(np.delete(weights, found, axis=0)).max() < 0.05    # the extras fit the noise
    mean, _ = jax.vmap(lambda x: rvm.predict(model, x))(jnp.asarray(X, jnp.float32))
    assert np.sqrt(np.mean((np.asarray(mean) - Phi @ W) ** 2)) < 0.02


def test_rvm_posterior_with_nothing_pruned_matches_dense_bayesian_regression(x64):
    rng = np.random.default_rng(2)
    X = rng.normal(size=(30, 2))
    T = rng.normal(size=(30, 3))
    Phi = np.asarray(rvm.design_matrix(jnp.asarray(X), jnp.asarray(X), 1.3))
    B = Phi.shape[1]
    alpha, beta = rng.uniform(0.5, 2.0, size=B), 4.0
    G, PT = Phi.T @ Phi, Phi.T @ T
    pb = rvm._Problem(jnp.asarray(np.pad(G, ((0, 1), (0, 1)))),
                      jnp.asarray(np.pad(PT, ((0, 1), (0, 0)))), jnp.asarray(np.sum(T**2)),
                      jnp.asarray(30.0))
    slots = jnp.arange(B)
    mu, S, Q = rvm._statistics(pb, slots, jnp.asarray(alpha), beta)
    st = rvm._State(jnp.ones(B, bool), jnp.asarray(alpha), slots, jnp.asarray(beta), mu, S, Q,
                    0, 0.0, 0.0)
    Sigma = rvm._covariance(pb, st)
    H = np.diag(alpha) + beta * G
    np.testing.assert_allclose(Sigma, np.linalg.solve(H, np.eye(B)), rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(mu, beta * np.linalg.solve(H, PT), rtol=1e-8, atol=1e-10)
    C = beta * np.eye(30) - beta**2 * Phi @ np.linalg.solve(H, Phi.T)   # Woodbury of C^-1
    np.testing.assert_allclose(S, np.einsum("ni,nm,mi->i", Phi, C, Phi), rtol=1e-7)
    np.testing.assert_allclose(Q, Phi.T @ C @ T, rtol=1e-7, atol=1e-9)
    # noise re-estimate: gamma_i = 1 - alpha_i Sigma_ii, taken from S in the update
    gamma = 1.0 - alpha * np.diag(np.linalg.solve(H, np.eye(B)))
    resid = np.sum((T - Phi @ np.linalg.solve(H, beta * PT)) ** 2)
    new = rvm._noise_update(pb, st)
    np.testing.assert_allclose(new.beta, 3 * (30 - gamma.sum()) / resid, rtol=1e-8)


def test_rvm_fit_matches_closed_form_on_its_relevance_vectors(x64):
    X, y, _, _ = sinc_data()
    model, _info = rvm.fit(X, y, lengthscale=2.0)
    keep = np.isfinite(np.asarray(model.alpha))
    Phi = np.asarray(rvm.design_matrix(jnp.asarray(X), model.centres, model.lengthscale))[:, keep]
    t = (y - model.y_mean[0]) / model.y_scale[0]
    H = np.diag(np.asarray(model.alpha)[keep]) + Phi.T @ Phi / float(model.noise)
    np.testing.assert_allclose(np.asarray(model.weights)[keep, 0],
                               np.linalg.solve(H, Phi.T @ t) / float(model.noise), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(model.cov)[np.ix_(keep, keep)],
                               np.linalg.solve(H, np.eye(len(H))), rtol=1e-6)


def test_rvm_sinc_heldout_error_and_sparsity():
    X, y, Xt, yt = sinc_data()
    model, info = rvm.fit(X, y, lengthscale=2.0)
    assert info.converged and 3 <= info.relevance_vectors <= 15
    assert _rmse(model, Xt, yt) < 0.04
    assert 0.05 < float(np.sqrt(model.noise) * model.y_scale[0]) < 0.15   # true noise std 0.1


def test_rvm_predict_is_jittable_vmappable_float32():
    X, y, Xt, _ = sinc_data(n=50)
    model, _ = rvm.fit(X, np.stack([y, -y], 1), lengthscale=2.0)
    mean, var = jax.jit(jax.vmap(lambda x: rvm.predict(model, x)))(jnp.asarray(Xt, jnp.float32))
    assert mean.shape == var.shape == (400, 2) and mean.dtype == jnp.float32
    assert bool(jnp.all(var > 0))


@pytest.mark.parametrize("X, Y, match", [
    (np.zeros(5), np.zeros(5), "X must have shape"),
    (np.zeros((5, 1)), np.zeros((4, 2)), "Y must have shape"),
    (np.full((5, 1), np.nan), np.zeros(5), "non-finite"),
])
def test_rvm_fit_rejects_bad_input(X, Y, match):
    with pytest.raises(ValueError, match=match):
        rvm.fit(X, Y)


def _peer_rmse(est, X, y, Xt, yt):
    est.fit(X, y)
    return float(np.sqrt(np.mean((est.predict(Xt) - yt) ** 2)))


@pytest.mark.skipif(importlib.util.find_spec("fastrvm") is None,
                    reason="fastrvm not installed (bench extra)")
def test_rvm_heldout_error_comparable_to_fastrvm():
    from fastrvm import RVR

    X, y, Xt, yt = sinc_data()
    model, _ = rvm.fit(X, y, lengthscale=2.0)
    peer = _peer_rmse(RVR(kernel="rbf", gamma=1 / (2 * 2.0**2), fit_intercept=True), X, y, Xt, yt)
    assert _rmse(model, Xt, yt) < 1.3 * peer + 0.005


@pytest.mark.skipif(importlib.util.find_spec("sklearn_rvm") is None,
                    reason="sklearn-rvm not installed (bench extra)")
def test_rvm_heldout_error_comparable_to_sklearn_rvm():
    from sklearn_rvm import EMRVR

    X, y, Xt, yt = sinc_data()
    model, _ = rvm.fit(X, y, lengthscale=2.0)
    peer = _peer_rmse(EMRVR(kernel="rbf", gamma=1 / (2 * 2.0**2)), X, y, Xt, yt)
    assert _rmse(model, Xt, yt) < 1.3 * peer + 0.005
