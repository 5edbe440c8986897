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


def _dense_posterior(Phi, T, active, alpha, beta):
    """Sigma, mu on the active basis functions and S_i = phi_i^T C^-1 phi_i, Q = Phi^T
    C^-1 T of all, by dense numpy algebra on the N x N C = beta^-1 I + Phi_a A^-1 Phi_a^T
    (Tipping & Faul's definitions; better conditioned than H)."""
    Pa = Phi[:, active]
    H = np.diag(alpha[active]) + beta * Pa.T @ Pa
    Sigma = np.linalg.solve(H, np.eye(len(H)))
    C = np.eye(len(Phi)) / beta + Pa @ np.diag(1.0 / alpha[active]) @ Pa.T
    C_inv_Phi = np.linalg.solve(C, Phi)
    return Sigma, beta * Sigma @ Pa.T @ T, np.sum(Phi * C_inv_Phi, 0), C_inv_Phi.T @ T


def _dense_log_ml(Phi, T, active, alpha, beta):
    """Log marginal likelihood of T (N, M) under C = beta^-1 I + Phi_a A^-1 Phi_a^T."""
    Pa = Phi[:, active]
    C = np.eye(len(Phi)) / beta + Pa @ np.diag(1.0 / alpha[active]) @ Pa.T
    N, M = T.shape
    return -0.5 * (M * (N * np.log(2 * np.pi) + np.linalg.slogdet(C)[1])
                   + np.sum(T * np.linalg.solve(C, T)))


def test_rvm_posterior_with_nothing_pruned_matches_dense_bayesian_regression(x64):
    rng = np.random.default_rng(2)
    X, T = rng.normal(size=(30, 2)), rng.normal(size=(30, 3))
    Phi = np.asarray(rvm.design_matrix(jnp.asarray(X), jnp.asarray(X), 1.3))
    pb = rvm._problem(rvm._squared_distances(jnp.asarray(X)), jnp.asarray(T), 1.3)
    B = Phi.shape[1]
    alpha, beta = rng.uniform(0.5, 2.0, size=B), 4.0
    st = rvm._refresh(pb, rvm._State(jnp.ones(B, bool), jnp.asarray(alpha), jnp.arange(B), B,
                                     jnp.asarray(beta), jnp.zeros((B, B)), pb.Gp[:B],
                                     jnp.zeros(B), jnp.zeros((B, 3)), 0, 0, 1.0, 0.0, 0.0, False))
    Sigma, mu, S, Q = _dense_posterior(Phi, T, np.ones(B, bool), alpha, beta)
    np.testing.assert_allclose(rvm._covariance(st), Sigma, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(rvm._mean(pb, st), mu, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(st.S, S, rtol=1e-7)
    np.testing.assert_allclose(st.Q, Q, rtol=1e-7, atol=1e-9)
    # noise re-estimate: gamma_i = 1 - alpha_i Sigma_ii, taken from S in the update
    gamma = 1.0 - alpha * np.diag(Sigma)
    resid = np.sum((T - Phi @ mu) ** 2)
    new = rvm._noise_update(pb, st, 1e12)
    np.testing.assert_allclose(new.beta, 3 * (30 - gamma.sum()) / resid, rtol=1e-8)


def test_rvm_square_root_updates_match_dense_posterior_after_each_action(x64):
    """Additions, re-estimations and deletions update R, S, Q without refactoring: after
    every action of 60 iterations (a noise update every 10th, as in fit) they equal the
    dense posterior of the new active set, and the gain the action was chosen for equals
    the change of the dense log marginal likelihood."""
    rng = np.random.default_rng(0)
    X = rng.uniform(-10, 10, size=(40, 1))
    T = np.stack([np.sinc(X[:, 0] / np.pi), np.cos(X[:, 0] / 3)], 1) + 0.1 * rng.normal(size=(40, 2))
    T = (T - T.mean(0)) / T.std(0)
    Phi = np.asarray(rvm.design_matrix(jnp.asarray(X), jnp.asarray(X), 2.0))
    pb = rvm._problem(rvm._squared_distances(jnp.asarray(X)), jnp.asarray(T), 2.0)
    st = rvm._start(pb, 24, 1e12)
    _, _, S, Q = _dense_posterior(Phi, T, np.asarray(st.active), np.asarray(st.alpha), float(st.beta))
    np.testing.assert_allclose(st.S, S, rtol=1e-8)      # the closed-form start
    np.testing.assert_allclose(st.Q, Q, rtol=1e-8, atol=1e-12 * np.abs(Q).max())
    update = jax.jit(lambda s: rvm._basis_update(pb, s, 1e12))
    noise = jax.jit(lambda s: rvm._noise_update(pb, s, 1e12))
    kinds = set()
    for it in range(60):
        if it % 10 == 9:
            st = noise(st)
            continue
        new = update(st)
        n_old, n_new = int(st.active.sum()), int(new.active.sum())
        kinds.add("add" if n_new > n_old else "delete" if n_new < n_old else "re-estimate")
        before = _dense_log_ml(Phi, T, np.asarray(st.active), np.asarray(st.alpha), float(st.beta))
        after = _dense_log_ml(Phi, T, np.asarray(new.active), np.asarray(new.alpha), float(new.beta))
        np.testing.assert_allclose(after - before, st.gain, rtol=1e-6, atol=1e-9)
        st = new
        active, alpha = np.asarray(st.active), np.asarray(st.alpha)
        assert int(st.n_active) == active.sum() == np.sum(np.asarray(st.slots) < len(active))
        Sigma, _, S, Q = _dense_posterior(Phi, T, active, alpha, float(st.beta))
        slots = np.asarray(st.slots)
        on = slots < len(active)
        order = np.argsort(slots[on])
        Sigma_slots = np.asarray(rvm._covariance(st))[np.ix_(on, on)][np.ix_(order, order)]
        np.testing.assert_allclose(Sigma_slots, Sigma, rtol=1e-6, atol=1e-9 * np.abs(Sigma).max())
        np.testing.assert_allclose(st.S, S, rtol=1e-5)
        np.testing.assert_allclose(st.Q, Q, rtol=1e-5, atol=1e-9 * np.abs(Q).max())
    assert kinds == {"add", "delete", "re-estimate"}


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
    assert info.converged and 3 <= info.relevance_vectors <= 15 and not info.full
    assert _rmse(model, Xt, yt) < 0.04
    assert 0.05 < float(np.sqrt(model.noise) * model.y_scale[0]) < 0.15   # true noise std 0.1


def test_rvm_capacity_caps_the_active_set_and_says_so():
    X, y, Xt, yt = sinc_data()
    model, info = rvm.fit(X, y, lengthscale=2.0, capacity=4)
    assert info.full and info.relevance_vectors + info.bias == 4
    assert np.isfinite(_rmse(model, Xt, yt))


@pytest.mark.parametrize("n", [100, 200, 300])
def test_rvm_on_noise_free_targets_ends_finite_and_interpolates(n):
    """Targets with no noise drive the noise to 0 until H is singular in float64 (before
    the guard, the fit ran on to NaN weights; a mocap training set did so too): the fit
    must say so and keep a finite posterior that interpolates the true function between
    the training inputs (a closed curve in 6-D, sampled twice around; 9 outputs)."""
    def curve(t):
        return (np.stack([np.cos(k * t + k) for k in (1, 2, 3)]
                         + [np.sin(k * t) for k in (1, 2, 3)], -1),
                np.stack([np.sin(j * t + 0.3 * j) for j in range(1, 10)], -1))
    t = np.linspace(0, 4 * np.pi, n, endpoint=False)
    X, Y = curve(t)
    model, info = rvm.fit(X, Y)
    assert info.singular and not info.converged
    assert all(np.all(np.isfinite(np.asarray(a))) for a in (model.weights, model.cov, model.noise))
    Xm, Ym = curve(t + np.pi * 2 / n)                  # halfway between training inputs
    mean = jax.vmap(lambda x: rvm.predict(model, x)[0])(jnp.asarray(Xm, jnp.float32))
    assert np.abs(np.asarray(mean) - Ym).max() < 0.02  # of outputs of amplitude 1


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
