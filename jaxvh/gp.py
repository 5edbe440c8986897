"""Gaussian-process kernels and posteriors.

A kernel is a small `equinox.Module` that writes `evaluate(x1, x2)` for ONE pair of
points; the base class double-vmaps it into a matrix (the tinygp way). RBF and Linear
also write their matrix directly, through matrix products: XLA's CPU is slow at the
double-vmapped small-axis reductions and at their autodiff. Positive
hyperparameters are stored as logs, so any real pytree leaf is a valid kernel and an
unconstrained optimiser can move them.

Observation noise (`White`) belongs to the training set, not to the function: it
adds to the diagonal of `gram(X)` and never to a cross-covariance `k(X1, X2)`, so a
query that coincides with a training input gets the noise-free covariance.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np
import scipy.linalg.cython_lapack  # noqa: F401  (loaded now: see one_blas_thread)
import threadpoolctl

__all__ = [
    "RBF",
    "Bias",
    "GPPosterior",
    "Kernel",
    "Linear",
    "Sum",
    "White",
    "cholesky",
    "condition",
    "inverse_and_logdet",
    "log_marginal_likelihood",
    "squared_distances",
    "triangular_inverse",
]

DEFAULT_JITTER = 1e-6


def _log(value) -> jax.Array:
    value = np.asarray(value, dtype=np.float64)
    if not np.all(np.isfinite(value)) or np.any(value <= 0):
        raise ValueError(f"kernel hyperparameters must be finite and > 0, got {value}")
    return jnp.asarray(np.log(value))


class Kernel(eqx.Module):
    """Base class: subclasses implement `evaluate(x1, x2)`; (d,), (d,) -> ()."""

    def evaluate(self, x1: jax.Array, x2: jax.Array) -> jax.Array:
        raise NotImplementedError

    def noise(self) -> jax.Array:
        """Observation-noise variance this kernel adds to `gram`'s diagonal; ()."""
        return jnp.zeros(())

    def __call__(self, X1: jax.Array, X2: jax.Array) -> jax.Array:
        """Cross-covariance, noise-free; (n, d), (m, d) -> (n, m)."""
        return jax.vmap(lambda a: jax.vmap(lambda b: self.evaluate(a, b))(X2))(X1)

    def cross(self, x: jax.Array, X: jax.Array) -> jax.Array:
        """Covariances of one point with a set; (d,), (n, d) -> (n,)."""
        return jax.vmap(lambda b: self.evaluate(x, b))(X)

    def gram(self, X: jax.Array, jitter: float = DEFAULT_JITTER) -> jax.Array:
        """Training covariance k(X, X) + (noise + jitter) I; (n, d) -> (n, n)."""
        K = self(X, X)
        return K + (self.noise() + jitter) * jnp.eye(X.shape[0], dtype=K.dtype)

    def __add__(self, other: Kernel) -> Sum:
        return Sum(self, other)


def squared_distances(A: jax.Array, B: jax.Array) -> jax.Array:
    """|a - b|^2 = |a|^2 + |b|^2 - 2 a.b, clipped at 0 (rounding); (n, d), (m, d) -> (n, m)."""
    r2 = jnp.sum(A * A, axis=1)[:, None] + jnp.sum(B * B, axis=1)[None, :] - 2 * (A @ B.T)
    return jnp.maximum(r2, 0.0)


class RBF(Kernel):
    """variance * exp(-|(x1 - x2) / lengthscale|^2 / 2); `lengthscale` () or (d,) (ARD)."""

    log_variance: jax.Array
    log_inv_lengthscale: jax.Array

    def __init__(self, variance=1.0, lengthscale=1.0):
        self.log_variance = _log(variance)
        self.log_inv_lengthscale = -_log(lengthscale)

    def evaluate(self, x1, x2):
        r2 = jnp.sum(((x1 - x2) * jnp.exp(self.log_inv_lengthscale)) ** 2)
        return jnp.exp(self.log_variance) * jnp.exp(-0.5 * r2)

    def __call__(self, X1, X2):
        s = jnp.exp(self.log_inv_lengthscale)
        return jnp.exp(self.log_variance) * jnp.exp(-0.5 * squared_distances(X1 * s, X2 * s))


class Linear(Kernel):
    """variance * x1 . x2."""

    log_variance: jax.Array

    def __init__(self, variance=1.0):
        self.log_variance = _log(variance)

    def evaluate(self, x1, x2):
        return jnp.exp(self.log_variance) * jnp.dot(x1, x2)

    def __call__(self, X1, X2):
        return jnp.exp(self.log_variance) * (X1 @ X2.T)


class Bias(Kernel):
    """Constant covariance `variance` between every pair."""

    log_variance: jax.Array

    def __init__(self, variance=1.0):
        self.log_variance = _log(variance)

    def evaluate(self, x1, x2):
        return jnp.exp(self.log_variance).astype(jnp.result_type(x1, x2))


class White(Kernel):
    """Independent observation noise of `variance` (diagonal of `gram` only)."""

    log_variance: jax.Array

    def __init__(self, variance=1.0):
        self.log_variance = _log(variance)

    def evaluate(self, x1, x2):
        return jnp.zeros((), jnp.result_type(x1, x2))

    def noise(self):
        return jnp.exp(self.log_variance)


class Sum(Kernel):
    """k1 + k2 (noise adds too)."""

    k1: Kernel
    k2: Kernel

    def evaluate(self, x1, x2):
        return self.k1.evaluate(x1, x2) + self.k2.evaluate(x1, x2)

    def __call__(self, X1, X2):
        return self.k1(X1, X2) + self.k2(X1, X2)

    def noise(self):
        return self.k1.noise() + self.k2.noise()


def one_blas_thread():
    """A context that limits every BLAS library to one thread (threadpoolctl), the
    OpenBLAS behind jaxlib's CPU LAPACK kernels included: jaxlib loads that one
    (scipy's `cython_lapack`) at its first factorisation, and a limit only covers the
    libraries loaded when it is entered, so this module loads it on import. Before,
    the first fit of a process factorised with every core and later ones with one; the
    results differed by ~1e-10, which 200 L-BFGS steps of a GPDM grow into another
    model. Fits run in it: the factorisations are small, and threads contend with XLA's."""
    return threadpoolctl.threadpool_limits(limits=1, user_api="blas")


def cholesky(K: jax.Array) -> jax.Array:
    """Lower Cholesky factor of a (jittered) covariance, from its lower triangle (K is
    symmetric by construction: no symmetrising pass); NaN if K is not positive
    definite; (n, n) -> (n, n)."""
    return jax.lax.linalg.cholesky(K, symmetrize_input=False)


def triangular_inverse(L: jax.Array, block: int = 48) -> jax.Array:
    """Inverse of a lower-triangular L by halves, [[A, 0], [B, C]]^-1 =
    [[A^-1, 0], [-C^-1 B A^-1, C^-1]], with triangular solves only on blocks of at most
    `block` rows: matrix products are ~4x faster per flop on XLA's CPU than a
    triangular solve against I, which also does 3x the flops; (n, n) -> (n, n)."""
    n = L.shape[0]
    if n <= block:
        return jax.lax.linalg.triangular_solve(L, jnp.eye(n, dtype=L.dtype), left_side=True,
                                               lower=True)
    h = n // 2
    A_inv = triangular_inverse(L[:h, :h], block)
    C_inv = triangular_inverse(L[h:, h:], block)
    return jnp.block([[A_inv, jnp.zeros((h, n - h), L.dtype)],
                      [-(C_inv @ (L[h:, :h] @ A_inv)), C_inv]])


def inverse_and_logdet(K: jax.Array) -> tuple[jax.Array, jax.Array]:
    """K^-1 and log|K| of a symmetric positive-definite K through its Cholesky factor,
    K^-1 = L^-T L^-1 (LAPACK's potri, which JAX does not expose); NaN if K is not
    positive definite; (n, n) -> ((n, n), ())."""
    L = cholesky(K)
    U = triangular_inverse(L).T
    return U @ U.T, 2 * jnp.sum(jnp.log(jnp.diagonal(L)))


def _is_concrete(a) -> bool:
    return not isinstance(a, jax.core.Tracer)


def _check_xy(X, Y) -> None:
    if X.ndim != 2:
        raise ValueError(f"inputs X must have shape (N, d), got {X.shape}")
    if Y.ndim != 2 or Y.shape[0] != X.shape[0]:
        raise ValueError(f"targets Y must have shape (N, D) with N = {X.shape[0]}, got {Y.shape}")
    for name, a in (("X", X), ("Y", Y)):
        if _is_concrete(a) and not bool(jnp.all(jnp.isfinite(a))):
            raise ValueError(f"{name} contains non-finite values")


@jax.custom_vjp
def _gaussian_energy(K: jax.Array, Y: jax.Array) -> jax.Array:
    """D/2 log|K| + 1/2 tr(K^-1 Y Y^T) for K (N, N) SPD, Y (N, D); ()."""
    return _gaussian_energy_fwd(K, Y)[0]


def _gaussian_energy_fwd(K, Y):
    # the gradient needs K^-1 whole, and then alpha = K^-1 Y is a matrix product
    K_inv, logdet = inverse_and_logdet(K)
    alpha = K_inv @ Y
    value = 0.5 * Y.shape[1] * logdet + 0.5 * jnp.sum(Y * alpha)
    return value, (K_inv, alpha)


def _gaussian_energy_bwd(res, g):
    # d/dK = 1/2 (D K^-1 - alpha alpha^T), d/dY = alpha: no autodiff through the Cholesky
    K_inv, alpha = res
    dK = 0.5 * (alpha.shape[1] * K_inv - alpha @ alpha.T)
    return g * dK, g * alpha


_gaussian_energy.defvjp(_gaussian_energy_fwd, _gaussian_energy_bwd)


def log_marginal_likelihood(kernel: Kernel, X: jax.Array, Y: jax.Array,
                            log_scales: jax.Array | None = None,
                            jitter: float = DEFAULT_JITTER) -> jax.Array:
    """log p(Y | X) of D independent GP outputs sharing `kernel`; (N, d), (N, D) -> ().

    Output j is y_j = f_j / w_j with w = exp(`log_scales`) (D,) (GPDM's W), so
    log p = N sum log w - ND/2 log 2pi - D/2 log|K| - 1/2 tr(K^-1 Y W^2 Y^T).
    Reverse-mode gradients use the closed form through the Cholesky factor.
    """
    N, D = Y.shape
    Yw = Y if log_scales is None else Y * jnp.exp(log_scales)
    lw = 0.0 if log_scales is None else N * jnp.sum(log_scales)
    energy = _gaussian_energy(kernel.gram(X, jitter), Yw)
    return lw - 0.5 * N * D * math.log(2 * math.pi) - energy


class GPPosterior(eqx.Module):
    """A GP conditioned on training data, with the factors prediction reuses.

    kernel; X (N, d) training inputs; chol_inv (N, N) the inverse of the lower
    Cholesky factor of gram(X) (`triangular_inverse`), computed once in the training
    precision, so that the variance of one point is a matrix-vector product (a
    vmapped triangular solve per particle is ~40x slower on XLA's CPU);
    alpha (N, D) = gram(X)^-1 (Y - offset); offset (D,) the prior mean.
    """

    kernel: Kernel
    X: jax.Array
    chol_inv: jax.Array
    alpha: jax.Array
    offset: jax.Array

    def mean(self, x: jax.Array) -> jax.Array:
        """Posterior mean at one point; (d,) -> (D,)."""
        return self.offset + self.kernel.cross(x, self.X) @ self.alpha

    def variance(self, x: jax.Array, noisy: bool = False) -> jax.Array:
        """Posterior variance of f (plus the noise if `noisy`) at one point; (d,) -> ()."""
        v = self.chol_inv @ self.kernel.cross(x, self.X)
        var = self.kernel.evaluate(x, x) - jnp.dot(v, v)
        return var + self.kernel.noise() if noisy else var

    def astype(self, dtype) -> GPPosterior:
        """The same posterior with every float leaf cast (e.g. float32 for tracking)."""
        return jax.tree.map(lambda a: a.astype(dtype) if eqx.is_inexact_array(a) else a, self)


def condition(kernel: Kernel, X: jax.Array, Y: jax.Array, offset: jax.Array | None = None,
              jitter: float = DEFAULT_JITTER) -> GPPosterior:
    """Condition `kernel` on (X (N, d), Y (N, D)); `offset` (D,) prior mean, default 0."""
    X, Y = jnp.asarray(X), jnp.asarray(Y)
    _check_xy(X, Y)
    offset = jnp.zeros(Y.shape[1], Y.dtype) if offset is None else jnp.asarray(offset, Y.dtype)
    if offset.shape != (Y.shape[1],):
        raise ValueError(f"offset must have shape ({Y.shape[1]},), got {offset.shape}")
    L = cholesky(kernel.gram(X, jitter))
    alpha = jsl.cho_solve((L, True), Y - offset)
    return GPPosterior(kernel, X, triangular_inverse(L), alpha, offset)
