import constraint_one_step  # experiments/, on the tests' path (pyproject.toml)
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.special import softmax

from jaxvh import gpdm, rvm, tracker


def test_m4_estimate_is_the_pose_of_the_softmax_weighted_mean(trained):
    # M4's weights by hand: softmax of -|f^-1(v) - x_i|^2 / nu + log c(x_i), c with
    # the particles' w = 1; the estimate is the pose of the weighted mean latent.
    _, m, _ = trained
    rng = np.random.default_rng(1)
    particles = np.asarray(m.train_latent)[20] + 0.1 * rng.standard_normal((16, m.latent_dim))
    particles = jnp.asarray(particles, jnp.float32)
    v = jnp.asarray(m.train_descriptors[24])
    nu = jnp.float32(0.02)
    x_rvm, _ = rvm.predict(m.inverse_map, v)
    x_in = tracker.inverse(m, v)
    angles, loglik = constraint_one_step.weighted_estimates(m, tracker.default_params(), v, x_rvm,
                                                            x_in, nu, particles)
    assert angles.shape == (len(constraint_one_step.VARIANTS), m.pose_pca.mean.shape[0])
    x_in = np.asarray(x_in)
    c = np.exp(-np.asarray(jax.vmap(lambda x: gpdm.sigma2_V(m.gpdm, x))(particles)))
    w = softmax(-np.sum((x_in - np.asarray(particles)) ** 2, 1) / 0.02 + np.log(c))
    expected = tracker.pose_from_latent(m, jnp.asarray(w @ np.asarray(particles), jnp.float32))
    np.testing.assert_allclose(angles[0], expected, rtol=1e-4, atol=1e-3)
    # M5's variants weight the same particles otherwise: the constraint acts.
    assert not np.allclose(loglik[0], loglik[2])


def test_bad_arguments_are_usage_errors():
    for argv in (["--every", "0"], ["--particles", "1"], ["--clips", "dance"],
                 ["--subjects", "six"], ["--subjects", "0"], ["--cameras", "0"]):
        with pytest.raises(SystemExit):
            constraint_one_step.parse_args(argv)


def test_truth_latent_recovers_a_pose_the_model_can_reach(trained):
    # The target is the pose of a known latent point; started from a neighbouring
    # training latent, the least squares lands on a point of that same pose.
    _, m, _ = trained
    X = np.asarray(m.train_latent)
    target = tracker.pose_from_latent(m, jnp.asarray(X[30] + 0.05, jnp.float32))
    x = constraint_one_step.truth_latent(m, target, jnp.asarray(X[32], jnp.float32))
    start = np.abs(np.asarray(tracker.pose_from_latent(m, jnp.asarray(X[32]))) - target).max()
    error = np.abs(np.asarray(tracker.pose_from_latent(m, x)) - np.asarray(target)).max()
    assert start > 1.0 and error < 0.01          # degrees
