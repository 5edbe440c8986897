import functools
import itertools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from jaxvh import gpdm


def noisy_circle(N=100, D=30, seed=0):
    """Two loops of a noisy 2-D circle pushed through a random smooth map into D dims."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 4 * np.pi, N)
    Z = np.stack([np.cos(t), np.sin(t)], 1) + 0.02 * rng.normal(size=(N, 2))
    A, B = rng.normal(size=(2, D)), rng.normal(size=(2, D))
    return np.tanh(Z @ A) + 0.5 * np.sin(Z @ B) + 0.01 * rng.normal(size=(N, D))


def _np_dynamics_gram(kx, A):
    """K_X (linear + RBF + white) of the inputs A (M, q) in dense numpy, no jitter."""
    lin, rbf, white = (np.exp(float(k.log_variance)) for k in (kx.k1.k1, kx.k1.k2, kx.k2))
    ils = np.exp(np.asarray(kx.k1.k2.log_inv_lengthscale, np.float64))
    return (lin * A @ A.T + rbf * np.exp(-0.5 * (((A[:, None] - A[None]) * ils) ** 2).sum(-1))
            + white * np.eye(len(A)))


def _np_objective(p, V_seqs, balanced, order=1):
    """Wang et al.'s negative log posterior from dense numpy matrices (dynamics on the
    last `order` points, stacked newest first)."""
    V = np.concatenate(V_seqs)
    V = V - V.mean(0)
    X = np.asarray(p.X)
    N, D = V.shape
    d = X.shape[1]

    def rbf(A, B, var, ils):
        return var * np.exp(-0.5 * ((((A[:, None] - B[None]) * ils) ** 2).sum(-1)))

    kv, kx = p.kernel_v, p.kernel_x
    Kv = (rbf(X, X, np.exp(kv.k1.log_variance), np.exp(kv.k1.log_inv_lengthscale))
          + (np.exp(kv.k2.log_variance) + 1e-6) * np.eye(N))
    w = np.exp(np.asarray(p.log_w))
    nl_v = (0.5 * D * np.linalg.slogdet(Kv)[1]
            + 0.5 * np.trace(np.linalg.solve(Kv, (V * w) @ (V * w).T)) - N * np.log(w).sum()
            + 0.5 * N * D * np.log(2 * np.pi))
    starts = np.cumsum([0] + [len(s) for s in V_seqs])
    pairs = [(np.concatenate([X[t - k] for k in range(1, order + 1)]), X[t])
             for a, b in itertools.pairwise(starts) for t in range(a + order, b)]
    Xi, Xo = np.array([i for i, _ in pairs]), np.array([o for _, o in pairs])
    first = np.concatenate([np.arange(a, a + order) for a in starts[:-1]])
    lin, rx, wx = kx.k1.k1, kx.k1.k2, kx.k2
    Kx = _np_dynamics_gram(kx, Xi) + 1e-6 * np.eye(len(Xi))
    nl_x = (0.5 * d * np.linalg.slogdet(Kx)[1] + 0.5 * np.trace(np.linalg.solve(Kx, Xo @ Xo.T))
            + 0.5 * len(Xi) * d * np.log(2 * np.pi) + 0.5 * (X[first] ** 2).sum())
    beta = [np.exp(2 * kv.k1.log_inv_lengthscale), 1 / np.exp(kv.k2.log_variance)]
    alpha = [np.exp(rx.log_variance), np.exp(2 * rx.log_inv_lengthscale), np.exp(lin.log_variance),
             1 / np.exp(wx.log_variance)]
    prior = np.log(beta).sum() + np.log(alpha).sum() + (w**2).sum() / (2 * gpdm.W_PRIOR_SCALE**2)
    lam = D / d if balanced else 1.0
    return nl_v + lam * nl_x + prior


def _two_sequences():
    V = noisy_circle(N=16, D=5)
    return [V[:9], V[9:]]


@pytest.mark.parametrize("balanced, order", [(False, 1), (True, 1), (False, 2), (True, 2)])
def test_gpdm_objective_matches_dense_numpy(x64, balanced, order):
    seqs = _two_sequences()
    data = gpdm.prepare(seqs, order)
    p = gpdm.init_params(data, 2)
    p = jax.tree.map(lambda a: a + 0.1, p)  # off the initial values
    got = gpdm.objective(p, data, balanced)
    np.testing.assert_allclose(got, _np_objective(p, seqs, balanced, order), rtol=1e-10)


@pytest.mark.parametrize("order", [1, 2])
def test_gpdm_grad_matches_finite_differences(x64, order):
    data = gpdm.prepare(_two_sequences(), order)
    p = gpdm.init_params(data, 2)
    check_grads(lambda q: gpdm.objective(q, data, True), (p,), order=1, modes=["rev"], eps=1e-5)


@pytest.fixture(scope="module")
def fitted():
    V = noisy_circle()
    model, info = gpdm.fit(V, d=2, max_steps=150, progress=False)
    return V, model, info


def test_gpdm_fit_decreases_objective(fitted):
    _, model, info = fitted
    assert info.objective < info.initial_objective - 1000
    assert info.steps <= 150 and info.accepted_steps > 50 and np.isfinite(info.grad_norm)
    assert model.X.dtype == jnp.float32  # returned in the caller's default dtype


def test_gpdm_mu_V_reconstructs_training_descriptors(fitted):
    V, model, _ = fitted
    Vr = jax.jit(jax.vmap(lambda x: gpdm.mu_V(model, x)))(model.X)
    assert np.linalg.norm(Vr - V) / np.linalg.norm(V - V.mean(0)) < 0.05


def test_gpdm_sigma2_V_small_on_training_large_far(fitted):
    _, model, _ = fitted
    s2 = jax.vmap(lambda x: gpdm.sigma2_V(model, x))
    assert float(s2(model.X).max()) < 0.01
    far = model.X[:5] + 20.0 * jnp.abs(model.X).max()
    assert float(s2(far).min()) > 0.9


def test_gpdm_mu_X_steps_to_next_point(fitted):
    _, model, _ = fitted
    nxt = jax.vmap(lambda x: gpdm.mu_X(model, x))(model.X[:-1])
    err = jnp.linalg.norm(nxt - model.X[1:], axis=1).mean()
    step = jnp.linalg.norm(model.X[1:] - model.X[:-1], axis=1).mean()
    assert float(err) < 0.5 * float(step)


def test_second_order_dynamics_tell_the_direction_of_a_path_played_back_and_forth():
    """An arc played forwards, then backwards, and so on (as the studio plays a clip
    that does not wrap), with the latent points on the arc itself, passes every point
    in both directions: first-order dynamics can only predict the average of the two
    next points there (zero motion), second-order ones read the direction from the
    point before. One-step errors at the training points, in units of the step."""
    s = np.abs(((np.arange(81) * 0.1) % 2.0) - 1.0)            # 0 -> 1 -> 0 -> ...
    X = np.stack([np.cos(2.5 * s), np.sin(2.5 * s)], 1)
    V = np.tanh(X @ np.random.default_rng(1).normal(size=(2, 12)))
    errors = {}
    for order in (1, 2):
        data = gpdm.prepare(V, order)
        params = eqx.tree_at(lambda p: p.X, gpdm.init_params(data, 2), jnp.asarray(X))
        model = gpdm.posterior(params, data)
        hist = np.stack([X[order - 1 - k:len(X) - 1 - k] for k in range(order)], 1)
        nxt = np.asarray(jax.vmap(functools.partial(gpdm.mu_X, model))(jnp.asarray(hist)))
        step = np.linalg.norm(X[1:] - X[:-1], axis=1).mean()
        errors[order] = np.linalg.norm(nxt - X[order:], axis=1).mean() / step
        assert model.order == order
        # mu_X is the closed-form GP mean k(h, H) K^-1 X_next on the stacked inputs H
        inputs = hist.reshape(len(hist), -1)
        K = _np_dynamics_gram(params.kernel_x, inputs)
        cross = K - np.exp(float(params.kernel_x.k2.log_variance)) * np.eye(len(inputs))
        np.testing.assert_allclose(nxt, cross @ np.linalg.solve(K + 1e-6 * np.eye(len(K)),
                                                                X[order:]), atol=2e-4)
    assert errors[1] > 0.5, errors              # about one step off, half the time
    assert errors[2] < 0.25 * errors[1], errors   # off only at the turns, 1 frame in 10


def test_mu_X_refuses_a_history_of_the_wrong_length(fitted):
    _, model, _ = fitted
    with pytest.raises(ValueError, match="order 1 takes 1 latent points"):
        gpdm.mu_X(model, model.X[:2])


@pytest.mark.parametrize("order, match", [(3, "order must be 1 or 2"),
                                          (2, "at least 3 frames")])
def test_gpdm_prepare_rejects_an_order(order, match):
    with pytest.raises(ValueError, match=match):
        gpdm.prepare([noisy_circle(N=10, D=3), noisy_circle(N=2, D=3)], order)


@pytest.mark.parametrize("bad, match", [
    (np.zeros(10), "shape"),
    ([np.zeros((5, 3)), np.zeros((5, 4))], "D = 4"),
    (np.full((5, 3), np.nan), "non-finite"),
])
def test_gpdm_fit_rejects_bad_input(bad, match):
    with pytest.raises(ValueError, match=match):
        gpdm.fit(bad, d=2, progress=False)


def test_gpdm_fit_rejects_latent_dimension():
    with pytest.raises(ValueError, match="latent dimension"):
        gpdm.fit(noisy_circle(N=10, D=3), d=5, progress=False)


def test_gpdm_fit_raises_when_objective_does_not_decrease():
    with pytest.raises(gpdm.GPDMFitError, match="did not decrease"):
        gpdm.fit(noisy_circle(N=20, D=4), d=2, max_steps=0, progress=False)


def _np_mu_V(model, x):
    """mu_V from the posterior's arrays in numpy: offset + k(x, X) alpha, k the RBF."""
    rbf = model.obs.kernel.k1
    s = np.exp(np.asarray(rbf.log_inv_lengthscale, np.float64))
    X = np.asarray(model.X, np.float64)
    k = np.exp(np.asarray(rbf.log_variance, np.float64)) * np.exp(
        -0.5 * (((x[None] - X) * s) ** 2).sum(-1))
    return np.asarray(model.obs.offset, np.float64) + k @ np.asarray(model.obs.alpha, np.float64)


def test_gpdm_invert_matches_scipy_least_squares(fitted):
    from scipy.optimize import least_squares
    V, model, _ = fitted
    w = np.exp(np.asarray(model.log_w, np.float64))
    rng = np.random.default_rng(1)
    for i in (10, 45, 80):
        v = V[i] + 0.05 * rng.normal(size=V.shape[1])           # off the training set
        x0 = np.asarray(model.X[i], np.float64) + 0.2 * rng.normal(size=2)
        want = least_squares(lambda x, v=v: w * (v - _np_mu_V(model, x)), x0, method="lm",
                             xtol=1e-12, ftol=1e-12).x
        got = gpdm.invert(model, jnp.asarray(v, jnp.float32), jnp.asarray(x0, jnp.float32))
        np.testing.assert_allclose(got, want, atol=2e-3)
        assert np.linalg.norm(got - x0) > 0.05                 # it moved


def test_gpdm_invert_keeps_the_start_for_a_non_finite_descriptor(fitted):
    V, model, _ = fitted
    x0 = model.X[5]
    v = jnp.asarray(V[5], jnp.float32).at[0].set(jnp.nan)
    np.testing.assert_array_equal(gpdm.invert(model, v, x0), x0)


def test_invert_variance_is_the_spread_of_f_inverse_under_observation_noise(trained):
    """Oracle: Monte Carlo. Descriptors v = mu_V(x0) + noise of std sigma / w_k in bin k
    (the GPDM's observation model), each inverted by the refined f^-1: the spread of
    those inverses per latent dimension is what `gpdm.invert_variance` estimates from one
    v (the least-squares covariance s^2 (J^T J)^-1, its mean diagonal)."""
    _, m, _ = trained
    x0 = m.train_latent[20]
    w = jnp.exp(m.gpdm.log_w)
    sigma = 0.02
    noise = jax.random.normal(jax.random.key(0), (400, w.shape[0])) * sigma / w
    V = gpdm.mu_V(m.gpdm, x0) + noise
    X = jax.vmap(lambda v: gpdm.invert(m.gpdm, v, x0))(V)
    estimates = jax.vmap(lambda v, x: gpdm.invert_variance(m.gpdm, v, x))(V, X)
    empirical = float(jnp.mean(jnp.var(X, axis=0)))
    assert float(jnp.median(estimates)) == pytest.approx(empirical, rel=0.2)
    # Noise doubled: variance four times.
    X2 = jax.vmap(lambda v: gpdm.invert(m.gpdm, v, x0))(gpdm.mu_V(m.gpdm, x0) + 2 * noise)
    assert float(jnp.mean(jnp.var(X2, axis=0))) == pytest.approx(4 * empirical, rel=0.2)


_FIT_TWICE = """
import numpy as np, jax
from jaxvh import gpdm
t = np.linspace(0, 6 * np.pi, 300)
rng = np.random.default_rng(0)
V = np.sin(np.outer(t, rng.uniform(0.5, 2, 40)) + rng.uniform(0, 6, 40))
with jax.enable_x64(True):
    first, second = (np.asarray(gpdm.fit(V, 3, max_steps=20, progress=False)[0].X)
                     for _ in range(2))
print(np.abs(first - second).max())
"""


def test_gpdm_fit_is_the_same_first_in_a_process_and_after_another():
    """A fresh process (nothing loaded yet) fits the same data twice: bit for bit the
    same latent points. The first fit used to factorise with every core (the LAPACK
    that jaxlib loads on first use escaped the one-thread limit) and the second with
    one, so a model depended on whether another had been trained before it."""
    import subprocess
    import sys
    out = subprocess.run([sys.executable, "-c", _FIT_TWICE], capture_output=True, text=True,
                         check=True)
    assert float(out.stdout.split()[-1]) == 0.0
