import jax
import jax.numpy as jnp
import latent_calibration  # experiments/, on the tests' path (pyproject.toml)
import numpy as np

from jaxvh import descriptor, tracker


def test_bartlett_weights_are_a_positive_semidefinite_correlation_within_each_half():
    config = descriptor.DescriptorConfig()
    n = config.n_bins
    assert np.array_equal(latent_calibration.bartlett_weights(config, 0), np.eye(2 * n))
    for lag in (1, 2, 4):
        K = latent_calibration.bartlett_weights(config, lag)
        assert np.allclose(K, K.T) and np.allclose(np.diag(K), 1)
        assert np.all(K[:n, n:] == 0)                    # counts never pair with radii
        assert np.linalg.eigvalsh(K).min() > -1e-9
        # bin (h=0, a=0) pairs with azimuth 15 (cyclic) as with azimuth 1
        assert K[0, config.n_azimuth - 1] == K[0, 1] == 1 - 1 / (lag + 1)


def test_the_sandwich_variance_with_equal_residuals_is_the_classical_one(rng):
    J = jnp.asarray(rng.normal(size=(160, 6)), jnp.float32)
    r = jnp.asarray(0.3 * rng.choice([-1.0, 1.0], size=160), jnp.float32)
    B = np.linalg.inv(np.asarray(J.T @ J, np.float64))
    classical = float(np.sum(np.asarray(r, np.float64) ** 2) / (160 - 6)) * np.trace(B) / 6
    got = latent_calibration.sandwich_variance(J, r, jnp.eye(160))
    np.testing.assert_allclose(float(got), classical, rtol=1e-4)


def test_the_sandwich_variance_estimates_a_heteroskedastic_least_squares_spread(rng):
    """Linear least squares y = J x + e with independent e_i of unequal variances: the
    mean over draws of the estimate (identity weights) against the closed form tr(B J^T
    diag(sigma^2) J B) / d, B = (J^T J)^-1."""
    D, d, draws = 160, 6, 4000
    J = rng.normal(size=(D, d))
    sigma = np.exp(rng.normal(size=D))
    B = np.linalg.inv(J.T @ J)
    truth = np.trace(B @ J.T @ np.diag(sigma**2) @ J @ B) / d
    E = sigma * rng.normal(size=(draws, D))
    R = E - (J @ (B @ J.T @ E.T)).T          # the residuals at each draw's estimate
    est = jax.vmap(lambda r: latent_calibration.sandwich_variance(
        jnp.asarray(J, jnp.float32), r, jnp.eye(D)))(jnp.asarray(R, jnp.float32))
    np.testing.assert_allclose(float(jnp.mean(est)), truth, rtol=0.05)
    classical = np.mean(np.sum(R**2, 1)) / (D - d) * np.trace(B) / d
    assert abs(classical / truth - 1) > 0.1   # the classical variance misses it here


def test_the_oracle_latent_reproduces_a_pose_from_a_wrong_start(trained):
    _, m, _ = trained
    x0 = jnp.asarray(m.train_latent[17])
    angles = tracker.pose_from_latent(m, x0)
    far = jnp.asarray(m.train_latent[45])
    x_star = latent_calibration.oracle_latent(m, angles, jnp.stack([far, x0 + 0.05]))
    err = np.abs(np.asarray(tracker.pose_from_latent(m, x_star) - angles)).max()
    assert err < 1e-3


def test_the_lag1_autocorrelation_of_an_ar1_series_is_its_coefficient(rng):
    """e_t = rho e_{t-1} + w_t (stationary, independent dimensions): the estimate against
    rho within 0.03, about five times its sampling spread 1 / sqrt(T d) = 0.006; white
    noise gives 0 within the same."""
    T, d, rho = 4000, 6, 0.6
    w = rng.normal(size=(T, d))
    e = np.zeros((T, d))
    e[0] = w[0] / np.sqrt(1 - rho**2)
    for t in range(1, T):
        e[t] = rho * e[t - 1] + w[t]
    assert abs(latent_calibration.lag1_autocorrelation(e) - rho) < 0.03
    assert abs(latent_calibration.lag1_autocorrelation(w)) < 0.03


def test_the_error_correlation_of_mixed_series_is_the_mixing_cosine(rng):
    """b = c a + sqrt(1 - c^2) n with a, n independent, equal variance: correlation c."""
    a, n = rng.normal(size=(2, 4000, 6))
    for c in (-0.5, 0.0, 0.3, 0.9):
        b = c * a + np.sqrt(1 - c**2) * n
        assert abs(latent_calibration.error_correlation(a, b) - c) < 0.03
