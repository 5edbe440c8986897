import dynamics_order_heldout as heldout  # experiments/, on the tests' path (pyproject.toml)
import jax
import jax.numpy as jnp
import numpy as np

from jaxvh import gp


def test_the_leave_one_out_means_are_those_of_the_gp_refitted_without_the_point(rng):
    """The closed forms against conditioning anew on the other N - 1 points."""
    with jax.enable_x64(True):
        X = jnp.asarray(rng.normal(size=(12, 2)))
        Y = jnp.asarray(rng.normal(size=(12, 3)))
        offset = jnp.asarray([0.5, -1.0, 2.0])
        kernel = gp.RBF(1.3, 0.8) + gp.White(0.05)
        post = gp.condition(kernel, X, Y, offset=offset)
        x_new = jnp.asarray([0.3, -0.2])
        loo = heldout.loo_means(post, Y)
        for i in (0, 5, 11):
            keep = np.arange(12) != i
            refit = gp.condition(kernel, X[keep], Y[keep], offset=offset)
            np.testing.assert_allclose(loo[i], refit.mean(X[i]), rtol=1e-8, atol=1e-10)
            np.testing.assert_allclose(heldout.mean_without(post, x_new, i),
                                       refit.mean(x_new), rtol=1e-8, atol=1e-10)
