"""Gaussian process dynamical model (Wang, Fleet, Hertzmann, PAMI 2008), paper Sec. 5.

Observation map  v = f(x) + noise,    K_V = RBF (unit variance) + white noise,
                 with per-dimension output scales W = diag(w);
dynamics         x_t = g(x_{t-1}) + noise,  K_X = linear + RBF + white noise,
                 or, of order 2 (Wang et al.'s second-order model, `fit(order=2)`),
                 x_t = g(x_{t-1}, x_{t-2}) + noise, K_X on the stacked [x_{t-1}, x_{t-2}].

The objective is the negative log posterior of Wang et al.:

    L = D/2 ln|K_V| + 1/2 tr(K_V^-1 V W^2 V^T) - N ln|W| + tr(W^2) / (2 kappa^2)
        + lam * [ d/2 ln|K_X| + 1/2 tr(K_X^-1 X_out X_out^T) + sum_k |x_1^k|^2 / 2 ]
        + sum_i ln beta_i + sum_j ln alpha_j

(plus the Gaussians' 2 pi constants; exponent d, not D, in the dynamics term;
lam = 1, or D/d for the balanced GPDM). beta = (inverse squared width, inverse
noise variance) of K_V and alpha = (RBF variance, inverse squared width, linear
variance, inverse noise variance) of K_X carry the 1/theta priors, applied to
theta itself (the MAP objective of Wang et al.; with the log parametrisation used
for optimisation the priors are a penalty, not a density). Several training sequences
are fitted at once: dynamics pairs (x_{t-1}, x_t) (of order 2, triples) stay within a
sequence and each sequence's first point (first two) gets an N(0, I) prior. V is
centred by its mean mu_v; the dynamics have zero prior mean (mu_x = 0; K_X's linear
term carries the drift).

Fitting runs in float64 inside `jax.enable_x64` (the global flag is left alone); the
fitted `GPDM` is returned in the caller's default float dtype (float32 unless x64
is on), so that the tracker's maps `mu_V`, `sigma2_V`, `mu_X` run at full speed.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from tqdm.auto import tqdm

from jaxvh import gp, pca

__all__ = [
    "GPDM",
    "FitInfo",
    "GPDMData",
    "GPDMFitError",
    "GPDMParams",
    "dynamics_noise",
    "fit",
    "init_params",
    "invert",
    "mu_V",
    "mu_X",
    "objective",
    "posterior",
    "prepare",
    "sigma2_V",
]

W_PRIOR_SCALE = 1e3  # kappa of the broad half-normal prior on W (Wang et al.)


class GPDMFitError(RuntimeError):
    """The optimiser returned a non-finite or non-improving solution."""


class GPDMData(NamedTuple):
    """Training data. V (N, D) descriptors, centred; mean (D,) their mean mu_v;
    t_prev (M, order) int row indices of the dynamics inputs, newest first
    (x_{t-1}, ..., x_{t-order}), and t_next (M,) of their targets x_t, within
    sequences, M = N - S order; starts (S order,) int rows of each sequence's first
    `order` frames (no dynamics input: the N(0, I) prior)."""

    V: jax.Array
    mean: jax.Array
    t_prev: jax.Array
    t_next: jax.Array
    starts: jax.Array


class GPDMParams(eqx.Module):
    """What the optimiser moves. X (N, d) latent points; kernel_v = RBF + White;
    kernel_x = Linear + RBF + White; log_w (D,) log output scales."""

    X: jax.Array
    kernel_v: gp.Sum
    kernel_x: gp.Sum
    log_w: jax.Array


class GPDM(eqx.Module):
    """A fitted GPDM. X (N, d) latent training points; obs: V's posterior on X
    (offset mu_v); dyn: the dynamics posterior on [x_{t-1}, ..., x_{t-order}] -> x_t;
    log_w (D,)."""

    X: jax.Array
    obs: gp.GPPosterior
    dyn: gp.GPPosterior
    log_w: jax.Array

    @property
    def order(self) -> int:
        """The dynamics' order: how many past latent points predict the next one."""
        return self.dyn.X.shape[1] // self.X.shape[1]

    def astype(self, dtype) -> GPDM:
        """The same model with every float leaf cast to `dtype`."""
        return jax.tree.map(lambda a: a.astype(dtype) if eqx.is_inexact_array(a) else a, self)


class FitInfo(NamedTuple):
    """Summary of a fit: objective before and after, optimiser steps taken (function
    evaluations), accepted steps, max-norm of the final gradient, solver message."""

    initial_objective: float
    objective: float
    steps: int
    accepted_steps: int
    grad_norm: float
    message: str


def _as_sequences(V) -> list[np.ndarray]:
    seqs = [V] if isinstance(V, np.ndarray | jax.Array) else list(V)
    if not seqs:
        raise ValueError("GPDM needs at least one training sequence")
    out = []
    for k, s in enumerate(seqs):
        s = np.asarray(s, dtype=np.float64)
        if s.ndim != 2 or s.shape[0] < 2:
            raise ValueError(f"training sequence {k} must have shape (N_k >= 2, D), got {s.shape}")
        if s.shape[1] != np.asarray(seqs[0]).shape[-1]:
            raise ValueError(f"training sequence {k} has D = {s.shape[1]}, sequence 0 has "
                             f"D = {np.asarray(seqs[0]).shape[-1]}")
        if not np.all(np.isfinite(s)):
            raise ValueError(f"training sequence {k} contains non-finite values")
        out.append(s)
    return out


def prepare(V, order: int = 1) -> GPDMData:
    """Validate and stack training sequences: an (N, D) array or a list of (N_k, D),
    each longer than the dynamics' `order` (1 or 2)."""
    if order not in (1, 2):
        raise ValueError(f"dynamics order must be 1 or 2, got {order!r}")
    seqs = _as_sequences(V)
    lengths = np.array([len(s) for s in seqs])
    if lengths.min() <= order:
        raise ValueError(f"dynamics of order {order} need sequences of at least {order + 1} "
                         f"frames, got {lengths.min()}")
    first = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    t_next = np.concatenate([b + np.arange(order, n) for b, n in zip(first, lengths)])
    t_prev = t_next[:, None] - np.arange(1, order + 1)
    starts = (first[:, None] + np.arange(order)).reshape(-1)
    Vcat = np.concatenate(seqs)
    mean = Vcat.mean(0)
    return GPDMData(jnp.asarray(Vcat - mean), jnp.asarray(mean), jnp.asarray(t_prev),
                    jnp.asarray(t_next), jnp.asarray(starts))


def _dynamics_inputs(X: jax.Array, t_prev: jax.Array) -> jax.Array:
    """The stacked inputs (M, order d) [x_{t-1}, ..., x_{t-order}] of rows t_prev (M, order)."""
    return X[t_prev].reshape(t_prev.shape[0], -1)


def init_params(data: GPDMData, d: int) -> GPDMParams:
    """PCA initialisation of X (scaled to unit std on the leading axis), unit widths,
    noise variance 0.01, w_j = 1 / std(V_j)."""
    V = np.asarray(data.V)
    if not 1 <= d <= min(V.shape):
        raise ValueError(f"latent dimension d must lie in [1, {min(V.shape)}], got {d}")
    p = pca.fit(V, n_components=d)
    X = np.asarray(V @ np.asarray(p.components).T)
    X = X / X[:, 0].std()
    std = np.maximum(V.std(0), 1e-6 * max(V.std(0).max(), 1e-12))
    return GPDMParams(
        X=jnp.asarray(X),
        kernel_v=gp.RBF(1.0, 1.0) + gp.White(1e-2),
        kernel_x=gp.Linear(1.0) + gp.RBF(1.0, 1.0) + gp.White(1e-2),
        log_w=jnp.asarray(-np.log(std)),
    )


def _neg_log_hyperprior(p: GPDMParams) -> jax.Array:
    rbf_v, white_v = p.kernel_v.k1, p.kernel_v.k2
    (lin_x, rbf_x), white_x = (p.kernel_x.k1.k1, p.kernel_x.k1.k2), p.kernel_x.k2
    log_beta = 2 * jnp.sum(rbf_v.log_inv_lengthscale) - white_v.log_variance
    log_alpha = (rbf_x.log_variance + 2 * jnp.sum(rbf_x.log_inv_lengthscale)
                 + lin_x.log_variance - white_x.log_variance)
    return log_beta + log_alpha + jnp.sum(jnp.exp(2 * p.log_w)) / (2 * W_PRIOR_SCALE**2)


def objective(params: GPDMParams, data: GPDMData, balanced: bool = False,
              jitter: float = gp.DEFAULT_JITTER) -> jax.Array:
    """Negative log posterior L (module docstring) with the Gaussians' 2 pi terms; ()."""
    X = params.X
    D = data.V.shape[1]
    d = X.shape[1]
    nl_v = -gp.log_marginal_likelihood(params.kernel_v, X, data.V, params.log_w, jitter)
    nl_x = -gp.log_marginal_likelihood(params.kernel_x, _dynamics_inputs(X, data.t_prev),
                                       X[data.t_next], None, jitter)
    nl_x = nl_x + 0.5 * jnp.sum(X[data.starts] ** 2)
    lam = D / d if balanced else 1.0
    return nl_v + lam * nl_x + _neg_log_hyperprior(params)


def _trainable(params: GPDMParams) -> GPDMParams:
    """Filter spec: everything but K_V's RBF variance (fixed at 1: W carries the scale)."""
    spec = jax.tree.map(lambda _: True, params)
    return eqx.tree_at(lambda p: p.kernel_v.k1.log_variance, spec, False)


def posterior(params: GPDMParams, data: GPDMData, jitter: float = gp.DEFAULT_JITTER) -> GPDM:
    """The fitted model of `params`: factors of K_V and K_X, ready for prediction."""
    X = params.X
    obs = gp.condition(params.kernel_v, X, data.V + data.mean, offset=data.mean, jitter=jitter)
    dyn = gp.condition(params.kernel_x, _dynamics_inputs(X, data.t_prev), X[data.t_next],
                       jitter=jitter)
    return GPDM(X, obs, dyn, params.log_w)


def mu_V(model: GPDM, x: jax.Array) -> jax.Array:
    """Descriptor mean at one latent point, eq. (5); (d,) -> (D,)."""
    return model.obs.mean(x)


def sigma2_V(model: GPDM, x: jax.Array) -> jax.Array:
    """Variance of the (W-scaled) observation map at one latent point, eq. (6), noise
    excluded: ~0 on the training points, -> 1 far from them; (d,) -> ()."""
    return model.obs.variance(x)


def weighted_residual(model: GPDM, x: jax.Array, v: jax.Array) -> jax.Array:
    """W (v - mu_V(x)), the residual that `invert` minimises; (d,), (D,) -> (D,)."""
    return jnp.exp(model.log_w) * (v - mu_V(model, x))


def invert(model: GPDM, v: jax.Array, x0: jax.Array, max_steps: int = 50) -> jax.Array:
    """The latent point most likely to have produced v under the observation model,
    argmin_x |W (v - mu_V(x))|^2 (its noise has variance sigma^2 / w_k^2 in dimension
    k): optimistix's Levenberg-Marquardt from x0 (its last iterate when max_steps run
    out; x0 should it not be finite); (D,), (d,) -> (d,)."""
    solver = optx.LevenbergMarquardt(rtol=1e-6, atol=1e-6)
    sol = optx.least_squares(lambda x, target: weighted_residual(model, x, target), solver,
                             x0, args=v, max_steps=max_steps, throw=False)
    return jnp.where(jnp.all(jnp.isfinite(sol.value)), sol.value, x0)


def residual_jacobian(model: GPDM, v: jax.Array, x: jax.Array):
    """The weighted residual r = W (v - mu_V(x)) (D,) of the descriptor v (D,) at the
    latent point x (d,), and its Jacobian J (D, d) in x, from one forward pass: (J, r)."""
    def residual(x):  # (residual, residual as aux): one pass gives both J and it
        r = weighted_residual(model, x, v)
        return r, r

    return jax.jacfwd(residual, has_aux=True)(x)


def normal_inverse(J: jax.Array) -> jax.Array:
    """(J^T J + 1e-6 I)^-1 (d, d) of a residual's Jacobian J (D, d): the unscaled
    covariance of a least-squares estimate, regularised where J loses rank."""
    d = J.shape[1]
    return jnp.linalg.inv(J.T @ J + 1e-6 * jnp.eye(d, dtype=J.dtype))


def least_squares_variance(J: jax.Array, r: jax.Array) -> jax.Array:
    """s^2 tr((J^T J)^-1) / d (), s^2 = |r|^2 / (D - d): the classical variance per
    dimension of a least-squares estimate whose residual r (D,) has Jacobian J (D, d)."""
    D, d = J.shape
    s2 = jnp.sum(r ** 2) / (D - d)
    return s2 * jnp.trace(normal_inverse(J)) / d


def invert_variance(model: GPDM, v: jax.Array, x: jax.Array) -> jax.Array:
    """The least-squares variance () per latent dimension, latent units^2, of x (d,) =
    `invert`(v) for the descriptor v (D,): `least_squares_variance` of the weighted
    residual W (v - mu_V(x)) and its Jacobian (the classical covariance of a nonlinear
    least-squares estimate). A descriptor the GPDM explains badly or a pose the
    descriptor barely moves with gives a large one."""
    return least_squares_variance(*residual_jacobian(model, v, x))


def mu_X(model: GPDM, history: jax.Array) -> jax.Array:
    """Dynamics mean, eq. (7): the last `model.order` latent points, newest first,
    (order, d) [x_{t-1}, x_{t-2}] (or (d,) x_{t-1} for order 1) -> x_t (d,)."""
    d = model.X.shape[1]
    if history.size != model.order * d:
        raise ValueError(f"mu_X of order {model.order} takes {model.order} latent points of "
                         f"dimension {d}, got shape {history.shape}")
    return model.dyn.mean(history.reshape(-1))


def dynamics_noise(model: GPDM) -> jax.Array:
    """The learned noise variance of the dynamics (latent units^2, per dimension); ()."""
    return model.dyn.kernel.noise()


_BAR: list = []  # the tqdm bar of the fit in progress, ticked from inside the solver


def _tick(loss):
    if _BAR:
        _BAR[-1].update(1)
        _BAR[-1].set_postfix(objective=f"{float(loss):.6g}", refresh=False)


def _verbose(**kw):
    jax.debug.callback(_tick, kw["loss_last_accepted_step"][1])


def _solver(name: str, rtol: float, atol: float, progress: bool):
    # the tick is a host callback (~0.5 ms a step): compiled in only for a visible bar
    verbose = _verbose if progress else False
    if name == "lbfgs":
        return optx.LBFGS(rtol=rtol, atol=atol, verbose=verbose)
    if name == "bfgs":
        return optx.BFGS(rtol=rtol, atol=atol, verbose=verbose)
    raise ValueError(f"solver must be 'lbfgs' or 'bfgs', got {name!r}")


def fit(V, d: int = 6, *, order: int = 1, balanced: bool = False, max_steps: int = 200,
        solver: str = "lbfgs", rtol: float = 1e-8, atol: float = 1e-8,
        jitter: float = gp.DEFAULT_JITTER, progress: bool = True) -> tuple[GPDM, FitInfo]:
    """Fit a GPDM to V, an (N, D) array or a list of (N_k, D) sequences; latent dim d,
    dynamics of `order` 1 (the paper's (7)) or 2 (on the last two points).

    Optimises X and the hyperparameters jointly in float64 for at most `max_steps`
    optimiser steps (function + gradient evaluations; a tqdm bar ticks per step).
    `solver`: "lbfgs" (default) or "bfgs". Measured on the 300 x 160 -> 6 benchmark,
    optimistix's BFGS (backtracking Armijo from a unit step on an unscaled Hessian
    guess) accepted 12 of 200 steps, L-BFGS (scaled by its history) 186 with a far
    lower objective. The model is returned in the caller's default float dtype.
    Raises GPDMFitError if the result is not finite or does not improve on the PCA
    initialisation.
    """
    if not (isinstance(max_steps, int) and max_steps >= 0):
        raise ValueError(f"max_steps must be an int >= 0, got {max_steps!r}")
    out_dtype = jnp.zeros(()).dtype
    # one BLAS thread: OpenBLAS's pool (the Cholesky factors, the small triangular
    # solves, the initial PCA) and XLA's threads otherwise contend for the cores
    # (on the 2-core benchmark machine this alone took the fit from 1.9 to 1.5 s)
    with jax.enable_x64(True), gp.one_blas_thread():
        data = prepare(V, order)
        params = init_params(data, d)
        dyn0, static = eqx.partition(params, _trainable(params))
        bar = tqdm(total=max_steps, desc="GPDM fit", disable=not progress, leave=False)
        _BAR.append(bar)
        try:
            y, f0, f, grad, steps, accepted, result = jax.block_until_ready(_minimise(
                _solver(solver, rtol, atol, progress), dyn0, static, data, balanced, jitter,
                max_steps))
            f0, f = float(f0), float(f)
        finally:
            _BAR.remove(bar)
            bar.close()
        gnorm = float(optx.max_norm(grad))
        message = _result_name(result)
        info = FitInfo(f0, f, int(steps), int(accepted), gnorm, message)
        if not (np.isfinite(f) and np.isfinite(gnorm)):
            raise GPDMFitError(f"GPDM fit diverged: objective {f}, gradient norm {gnorm}")
        if not f < f0:
            raise GPDMFitError(f"GPDM fit did not decrease the objective ({f0:.6g} -> {f:.6g}) "
                               f"in {int(steps)} steps ({message})")
        model = _posterior(eqx.combine(y, static), data, jitter)
        return jax.block_until_ready(model.astype(out_dtype)), info


_posterior = eqx.filter_jit(posterior)


_MESSAGES = {"successful": "converged", "nonlinear_max_steps_reached": "step budget reached",
             "nonlinear_divergence": "diverged", "nonfinite": "non-finite values",
             "breakdown": "breakdown", "stagnation": "stagnation"}


def _result_name(result) -> str:
    for name, message in _MESSAGES.items():
        if bool(result == getattr(optx.RESULTS, name)):
            return message
    return "solver error"


def _fn(flat, args):
    unravel, static, data, balanced, jitter = args
    return objective(eqx.combine(unravel(flat), static), data, balanced, jitter)


@eqx.filter_jit
def _minimise(opt, dyn0, static, data, balanced, jitter, max_steps):
    """One compiled solve over the trainable leaves raveled into one vector (fewer,
    larger operations per L-BFGS step); -> (y, f0, f, grad, steps, accepted, result)."""
    flat0, unravel = jax.flatten_util.ravel_pytree(dyn0)
    args = (unravel, static, data, balanced, jitter)
    sol = optx.minimise(_fn, opt, flat0, args, max_steps=max_steps, throw=False)
    return (unravel(sol.value), _fn(flat0, args), sol.state.f_info.f,
            unravel(sol.state.f_info.grad), sol.stats["num_steps"],
            sol.state.num_accepted_steps, sol.result)
