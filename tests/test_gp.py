import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from jax.test_util import check_grads

from jaxvh import gp


def _data(n=7, d=2, D=3, seed=0):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, d))
    Y = np.sin(X @ rng.normal(size=(d, D))) + 0.1 * rng.normal(size=(n, D))
    return X, Y


def _np_rbf(A, B, var, ls):
    r2 = (((A[:, None, :] - B[None, :, :]) / ls) ** 2).sum(-1)
    return var * np.exp(-0.5 * r2)


def _kernel():
    return gp.RBF(1.3, np.array([0.7, 1.9])) + gp.Linear(0.4) + gp.Bias(0.2) + gp.White(0.05)


def _np_cov(A, B):
    return _np_rbf(A, B, 1.3, np.array([0.7, 1.9])) + 0.4 * A @ B.T + 0.2


def test_kernel_matrix_matches_numpy(x64):
    X, _ = _data()
    Z = np.random.default_rng(1).normal(size=(4, 2))
    np.testing.assert_allclose(_kernel()(jnp.asarray(X), jnp.asarray(Z)), _np_cov(X, Z), rtol=1e-12)
    gram = _kernel().gram(jnp.asarray(X), jitter=0.0)
    np.testing.assert_allclose(gram, _np_cov(X, X) + 0.05 * np.eye(len(X)), rtol=1e-12)


def test_kernel_matrix_form_matches_pairwise_evaluate(x64):
    X, _ = _data()
    Z = jnp.asarray(np.random.default_rng(3).normal(size=(4, 2)))
    k = _kernel()
    pairwise = jax.vmap(lambda x: k.cross(x, Z))(jnp.asarray(X))
    np.testing.assert_allclose(k(jnp.asarray(X), Z), pairwise, rtol=1e-12)


def test_gp_mean_and_variance_match_closed_form(x64):
    X, Y = _data()
    Z = np.random.default_rng(2).normal(size=(5, 2))
    offset = Y.mean(0)
    post = gp.condition(_kernel(), X, Y, offset=offset, jitter=0.0)
    K = _np_cov(X, X) + 0.05 * np.eye(len(X))
    Ks = _np_cov(Z, X)
    mean = offset + Ks @ np.linalg.solve(K, Y - offset)
    var = np.diag(_np_cov(Z, Z)) - np.einsum("ij,ji->i", Ks, np.linalg.solve(K, Ks.T))
    np.testing.assert_allclose(jax.vmap(post.mean)(jnp.asarray(Z)), mean, rtol=1e-9)
    np.testing.assert_allclose(jax.jit(jax.vmap(post.variance))(jnp.asarray(Z)), var, rtol=1e-8)
    np.testing.assert_allclose(jax.vmap(lambda z: post.variance(z, noisy=True))(jnp.asarray(Z)),
                               var + 0.05, rtol=1e-8)


def test_gp_log_marginal_likelihood_matches_closed_form(x64):
    X, Y = _data()
    log_w = np.array([0.3, -0.2, 0.1])
    K = _np_cov(X, X) + 0.05 * np.eye(len(X))
    N, D = Y.shape
    Yw = Y * np.exp(log_w)
    expected = (N * log_w.sum() - 0.5 * N * D * np.log(2 * np.pi)
                - 0.5 * D * np.linalg.slogdet(K)[1] - 0.5 * np.trace(np.linalg.solve(K, Yw @ Yw.T)))
    got = gp.log_marginal_likelihood(_kernel(), jnp.asarray(X), jnp.asarray(Y), jnp.asarray(log_w),
                                     jitter=0.0)
    np.testing.assert_allclose(got, expected, rtol=1e-10)


def test_gp_log_marginal_likelihood_grad_matches_finite_differences(x64):
    X, Y = _data()

    def f(kernel, X, log_w):
        return gp.log_marginal_likelihood(kernel, X, jnp.asarray(Y), log_w)

    check_grads(f, (_kernel(), jnp.asarray(X), jnp.asarray([0.3, -0.2, 0.1])), order=2,
                modes=["rev"], eps=1e-4)


@pytest.mark.parametrize("n", [1, 48, 49, 128, 301])
def test_triangular_inverse_matches_numpy(x64, n):
    rng = np.random.default_rng(n)
    L = np.tril(rng.normal(size=(n, n))) + 3 * np.eye(n)
    got = jax.jit(gp.triangular_inverse)(jnp.asarray(L))
    expected = scipy.linalg.solve_triangular(L, np.eye(n), lower=True)     # LAPACK substitution
    np.testing.assert_allclose(got, expected, rtol=1e-10, atol=1e-12 * np.abs(expected).max())
    assert np.all(np.triu(np.asarray(got), 1) == 0)


@pytest.mark.parametrize("n", [1, 30, 48, 49, 97, 299])
def test_inverse_and_logdet_match_numpy(x64, n):
    # n > 48 takes the blocked triangular inverse, odd n splits unevenly
    rng = np.random.default_rng(n)
    A = rng.normal(size=(n, n + 3))
    K = A @ A.T / n + 1e-3 * np.eye(n)
    K_inv, logdet = jax.jit(gp.inverse_and_logdet)(jnp.asarray(K))
    np.testing.assert_allclose(K_inv, np.linalg.inv(K), rtol=1e-9, atol=1e-9 * np.abs(K_inv).max())
    np.testing.assert_allclose(logdet, np.linalg.slogdet(K)[1], rtol=1e-11, atol=1e-10)


def test_inverse_and_logdet_nan_when_not_positive_definite(x64):
    K = np.eye(60)
    K[30, 30] = -1.0
    K_inv, logdet = gp.inverse_and_logdet(jnp.asarray(K))
    assert not np.isfinite(logdet) and np.isnan(np.asarray(K_inv)).any()


def test_posterior_casts_to_float32_for_tracking(x64):
    X, Y = _data()
    post = gp.condition(_kernel(), X, Y).astype(jnp.float32)
    out = jax.jit(jax.vmap(post.mean))(jnp.zeros((3, 2), jnp.float32))
    assert out.dtype == jnp.float32 and out.shape == (3, 3)


@pytest.mark.parametrize("bad", ["shape", "nan"])
def test_condition_rejects_bad_input(bad):
    X, Y = _data()
    if bad == "shape":
        Y = Y[:-1]
    else:
        X = X.copy()
        X[0, 0] = np.nan
    with pytest.raises(ValueError, match="Y must have shape|non-finite"):
        gp.condition(_kernel(), X, Y)


def test_kernel_rejects_nonpositive_hyperparameter():
    with pytest.raises(ValueError, match="> 0"):
        gp.RBF(variance=-1.0)
