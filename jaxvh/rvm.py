"""Multivariate relevance vector regression (Thayananthan et al., ECCV 2006).

Basis: an RBF exp(-|x - c_i|^2 / (2 l^2)) on every training input c_i plus a bias,
Phi (N, B = N + 1). Weights W (B, M) with a Gaussian prior of precision alpha_i on
row i, SHARED by all M outputs, so that the relevance vectors are shared. Outputs are
standardised (mean 0, std 1 each) and share one noise precision beta there, so the
noise variance of output m is std_m^2 / beta; this keeps the per-basis marginal
likelihood in closed form (the multivariate version of Tipping & Faul's s_i, q_i:
optimum alpha_i = s_i^2 / (mean_m q_im^2 - s_i)).

Fitted by Tipping & Faul's fast marginal-likelihood method (AISTATS 2003): each
iteration adds, re-estimates or deletes the one basis function that raises the
marginal likelihood most. The posterior is carried as a square root R of its
covariance (R^T R = Sigma), updated in O(C^2) per action together with S and Q in
O(C B), as square-root filters do (Tipping & Faul's rank-one updates of Sigma itself
drift within a few steps on these ill-conditioned H); every `noise_every` iterations
(more seldom while it settles) beta is re-estimated and R, S, Q are computed afresh
from a Cholesky factor. Pruning is a mask over the B basis functions and the posterior
lives in a fixed number of slots (`capacity`), so every shape is static and the whole
fit is one `lax.while_loop`. It stops when the best of all candidate actions (add,
re-estimate or delete any basis function) would raise the log marginal likelihood by
less than `tol` nats and the last noise update moved log beta by less than `beta_tol`:
the fit is then at a local optimum to within `tol`. On noise-free targets the noise
shrinks until H = A + beta Phi^T Phi is singular in float64: once a noise update's
fresh posterior is no longer finite the fit ends, with the posterior of the last one
that was (FitInfo `singular`).
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxvh import gp

__all__ = ["RVM", "FitInfo", "design_matrix", "fit", "predict"]


class RVM(eqx.Module):
    """A fitted RVM, compacted to its K relevance vectors.

    centres (K, D) relevance vectors; weights (K + 1, M) posterior mean (last row:
    bias, 0 if pruned); cov (K + 1, K + 1) posterior covariance of a weight column
    (standardised units); alpha (K + 1,) prior precisions of those weights (inf for
    a pruned bias); noise () noise variance 1 / beta (standardised);
    lengthscale () RBF width; y_mean, y_scale (M,) output standardisation.
    """

    centres: jax.Array
    weights: jax.Array
    cov: jax.Array
    alpha: jax.Array
    noise: jax.Array
    lengthscale: jax.Array
    y_mean: jax.Array
    y_scale: jax.Array

    @property
    def n_relevance(self) -> int:
        return self.centres.shape[0]


class FitInfo(NamedTuple):
    """iterations run; converged flag; log marginal likelihood gain of the last
    candidate action (nats); relevance vectors kept (bias not counted); bias kept;
    full: every slot was occupied at the end (raise `capacity` if so); singular: the
    fit stopped because a noise update's posterior was not finite (the noise had
    shrunk until H was singular), keeping the last finite one."""

    iterations: int
    converged: bool
    last_gain: float
    relevance_vectors: int
    bias: bool
    full: bool
    singular: bool


def _features(x, centres, lengthscale):
    """[RBF to each centre, 1]; (D,), (K, D) -> (K + 1,)."""
    r2 = jnp.sum((x - centres) ** 2, axis=-1)
    return jnp.append(jnp.exp(-0.5 * r2 / lengthscale**2), 1.0).astype(x.dtype)


def design_matrix(X, centres, lengthscale):
    """Phi with rows [RBF to each centre, 1]; (N, D), (K, D) -> (N, K + 1)."""
    return _rbf_and_bias(gp.squared_distances(X, centres), lengthscale)


def _rbf_and_bias(D2, lengthscale):
    """[exp(-D2 / (2 l^2)), 1] from squared distances D2 (N, K); -> (N, K + 1)."""
    rbf = jnp.exp(-0.5 * D2 / lengthscale**2)
    return jnp.concatenate([rbf, jnp.ones((D2.shape[0], 1), rbf.dtype)], axis=1)


class _State(NamedTuple):
    active: jax.Array     # (B,) bool
    alpha: jax.Array      # (B,), meaningful where active
    slots: jax.Array      # (C,) int: basis index held by each slot, B when free
    n_active: jax.Array   # () int: occupied slots (= sum(active), carried so that
                          # choosing an action need not count the mask)
    beta: jax.Array       # ()
    R: jax.Array          # (C, C) square root of the posterior covariance: R^T R = Sigma
    rows: jax.Array       # (C, B + 1) Phi_a^T Phi = Gp[slots], kept so an action updates
                          # one row in place instead of gathering (C, B) each time
    S: jax.Array          # (B,) Tipping & Faul's S_i
    Q: jax.Array          # (B, M) Q_im
    it: jax.Array         # () iterations
    best: jax.Array       # () int: the basis function of the best candidate action
    best_alpha: jax.Array  # () its new alpha (inf: delete it)
    gain: jax.Array       # () log-ML gain of that action (nats)
    dlogbeta: jax.Array   # () |change of log beta| at the last noise update
    singular: jax.Array   # () bool: a noise update's posterior was not finite; the fit ends


class _Problem(NamedTuple):
    """Gp (B + 1, B + 1) Phi^T Phi padded with a zero row and column (the index of a
    free slot, B, gathers zeros); PTp (B + 1, M) Phi^T T padded; TT () sum T^2; N ()."""

    Gp: jax.Array
    PTp: jax.Array
    TT: jax.Array
    N: jax.Array


def _refresh(pb, st):
    """A fresh square root R = L^-1 of Sigma = H^-1, H = A + beta Phi_a^T Phi_a on the
    slots (L its Cholesky factor; rows and columns of free slots zero), and S, Q from it:
    S = beta phi^T phi - beta^2 |R Phi_a^T phi|^2. L^-1 (never H^-1) is formed blockwise
    (`gp.triangular_inverse`) and applied as matrix products: with one BLAS thread a
    triangular solve against the (C, B) right-hand side took 0.35 ms."""
    B = pb.Gp.shape[0] - 1
    free, rows = st.slots == B, st.rows
    H = (jnp.diag(jnp.where(free, 1.0, jnp.append(st.alpha, 1.0)[st.slots]))
         + st.beta * rows[:, st.slots])
    R = jnp.where(free[:, None] | free[None, :], 0.0, gp.triangular_inverse(gp.cholesky(H)))
    V, b = R @ rows[:, :B], R @ pb.PTp[st.slots]
    S = st.beta * jnp.diagonal(pb.Gp)[:B] - st.beta**2 * jnp.sum(V * V, axis=0)
    Q = st.beta * pb.PTp[:B] - st.beta**2 * (V.T @ b)
    return st._replace(R=R, S=S, Q=Q)


def _mean(pb, st):
    """Posterior mean of the weights on the slots, beta Sigma Phi_a^T T; (C, M)."""
    return st.beta * (st.R.T @ (st.R @ pb.PTp[st.slots]))


def _covariance(st):
    """Posterior covariance of a weight column on the slots, zero on free ones; (C, C)."""
    return st.R.T @ st.R


def _noise_update(pb, st, alpha_max):
    """beta^-1 = sum_m |t_m - Phi mu_m|^2 / (M (N - sum gamma)); then a fresh root.

    gamma_i = 1 - alpha_i Sigma_ii = S_i / alpha_i on the active set (Sigma_ii =
    1 / (alpha_i + s_i)), so the current S gives it without another factorisation."""
    mu, M = _mean(pb, st), st.Q.shape[1]
    resid = (pb.TT - 2 * jnp.sum(mu * pb.PTp[st.slots])
             + jnp.sum(mu * (st.rows[:, st.slots] @ mu)))
    gamma = jnp.where(st.active, st.S / jnp.where(st.active, st.alpha, 1.0), 0.0)
    beta = M * jnp.maximum(pb.N - jnp.sum(gamma), 1.0) / jnp.maximum(resid, 1e-12 * pb.TT)
    return _choose(_refresh(pb, st._replace(beta=beta, it=st.it + 1,
                                            dlogbeta=jnp.abs(jnp.log(beta / st.beta)))),
                   alpha_max)


def _choose(st, alpha_max):
    """The add, re-estimate or delete action with the largest log-ML gain, from S and Q
    (Tipping & Faul eqs. 27-32, summed over outputs; halved: L has 1/2 in front)."""
    M = st.Q.shape[1]
    act, alpha, S, Q = st.active, st.alpha, st.S, st.Q
    denom = jnp.where(act, alpha - S, 1.0)
    s = jnp.where(act, alpha * S / denom, S)
    q = jnp.where(act[:, None], (alpha / denom)[:, None] * Q, Q)
    q2 = jnp.sum(q**2, axis=1)
    theta = q2 / M - s
    relevant = theta > 0
    new_alpha = jnp.where(relevant, s**2 / jnp.where(relevant, theta, 1.0), jnp.inf)
    Q2 = jnp.sum(Q**2, axis=1)
    # each gain is (a - M log1p(b)) / 2, with one log per basis function
    delta = 1.0 / jnp.where(relevant, new_alpha, 1.0) - 1.0 / jnp.where(act, alpha, 1.0)
    safe_alpha = jnp.where(act, alpha, 1.0)
    ratio = Q2 / (M * S)
    a = jnp.where(act, jnp.where(relevant, delta * Q2 / (delta * S + 1.0), -q2 / (s + safe_alpha)),
                  M * (ratio - 1.0))
    b = jnp.where(act, jnp.where(relevant, S * delta, -s / (s + safe_alpha)),
                  jnp.where(relevant, ratio - 1.0, 0.0))
    gain = 0.5 * (a - M * jnp.log1p(b))
    can_add = relevant & (new_alpha < alpha_max) & (st.n_active < st.slots.shape[0])
    gain = jnp.where(act, jnp.where(relevant | (st.n_active > 1), gain, -jnp.inf),
                     jnp.where(can_add, gain, -jnp.inf))
    # a basis function (nearly) in the span of the active ones has S ~ 0: no candidate
    gain = jnp.where(jnp.isfinite(gain) & (S > 1e-10 * jnp.max(S)), gain, -jnp.inf)
    j = jnp.argmax(gain)
    return st._replace(best=j, best_alpha=new_alpha[j], gain=gain[j])


def _basis_update(pb, st, alpha_max):
    """Take the chosen action (add, re-estimate or delete `st.best`), then choose the next.

    The square root R of Sigma is updated in O(C^2) and S, Q in O(C B), the way square-
    root filters do, instead of Tipping & Faul's rank-one updates of Sigma itself (those
    drift within a few steps on these ill-conditioned H). With y = Sigma e_k:
    re-estimating alpha_k by delta: Sigma' = Sigma - c y y^T, c = delta / (1 + delta
      Sigma_kk), so R' = (I - a r r^T) R, r = R e_k, (I - a r r^T)^2 = I - c r r^T;
    deleting slot k: Sigma' = Sigma - y y^T / Sigma_kk: a Householder reflection turns r
      into a multiple of e_k, then row k of R is dropped;
    adding basis j in free slot k: Sigma' = Sigma + y y^T with y = sqrt(sigma) (e_k -
      beta Sigma Phi_a^T phi_j), sigma = 1 / (alpha_j + S_j): row k of R' is y^T (free
      rows of R are zero).
    Then S_i -/+= beta^2 (y^T Phi_a^T phi_i)^2 times c, 1 / Sigma_kk or 1, likewise Q.
    R is read in two passes (R g and w^T R, with w = beta R g or r), as r^T R serves
    the re-estimation and the reflection too. Every `noise_every` iterations R, S and
    Q are computed afresh."""
    B = st.S.shape[0]
    act, alpha, S, Q = st.active, st.alpha, st.S, st.Q
    j, new_alpha_j = st.best, st.best_alpha
    add, delete = ~act[j], act[j] & ~jnp.isfinite(new_alpha_j)
    k = jnp.argmax(st.slots == jnp.where(add, B, j))
    with_j = st.slots.at[k].set(j)           # the slots with j in k, before a deletion
    r = st.R[:, k]
    sigma_kk = jnp.where(add, 1.0, jnp.sum(r * r))      # Sigma_kk (r = 0 for a free slot)
    e_k = (jnp.arange(with_j.shape[0]) == k).astype(r.dtype)
    # y and the factor kappa of Sigma' - Sigma = kappa y y^T, per action
    v = jnp.where(add, st.beta * (st.R @ pb.Gp[j][st.slots]), r) @ st.R
    y = jnp.where(add, (e_k - v) * jax.lax.rsqrt(jnp.where(add, new_alpha_j + S[j], 1.0)), v)
    d_alpha = jnp.where(add | delete, 0.0, new_alpha_j - alpha[j])
    kappa = jnp.where(add, 1.0, jnp.where(delete, -1.0 / sigma_kk,
                                          -d_alpha / (1.0 + d_alpha * sigma_kk)))
    # y^T Phi_a^T Phi (B,) and y^T Phi_a^T T (M,), j in slot k; read from the updated
    # rows (so that they are updated in place), in which a deleted j's row is zero
    rows = st.rows.at[k].set(jnp.where(add, pb.Gp[j], jnp.where(delete, 0.0, st.rows[k])))
    u = (y @ rows + jnp.where(delete, y[k], 0.0) * pb.Gp[j])[:B]
    f = y @ pb.PTp[with_j]
    S = S - st.beta**2 * kappa * u * u
    Q = Q - st.beta**2 * kappa * jnp.outer(u, f)
    # R: re-estimation (I - a r r^T) R = R - a r v^T; deletion: the reflection I - c z
    # z^T, z = r + s e_k, z^T R = v + s R_k, then row k dropped; addition: row k = y
    s_k = jnp.where(r[k] < 0, -1.0, 1.0) * jnp.sqrt(sigma_kk)
    z = jnp.where(delete, r + s_k * e_k, r)
    zR = jnp.where(delete, v + s_k * st.R[k], v)
    c = jnp.where(add, 0.0, jnp.where(delete, 2.0 / jnp.sum(z * z),
                                      (1.0 - jax.lax.rsqrt(1.0 + d_alpha * sigma_kk)) / sigma_kk))
    row_k = jnp.where(add, y, jnp.where(delete, 0.0, st.R[k] - c * z[k] * zR))
    R = jnp.where(e_k[:, None] > 0, row_k[None, :], st.R - c * jnp.outer(z, zR))
    alpha = alpha.at[j].set(jnp.where(delete, alpha[j], new_alpha_j))
    return _choose(st._replace(active=act.at[j].set(~delete), alpha=alpha,
                               slots=with_j.at[k].set(jnp.where(delete, B, j)),
                               n_active=st.n_active + jnp.where(add, 1, jnp.where(delete, -1, 0)),
                               R=R, rows=rows, S=S, Q=Q, it=st.it + 1), alpha_max)


def _problem(D2, T, lengthscale):
    """The Gram products of the RBF + bias design matrix on the training inputs, from
    their squared distances D2 (N, N)."""
    Phi = _rbf_and_bias(D2, lengthscale)
    return _Problem(jnp.pad(Phi.T @ Phi, ((0, 1), (0, 1))), jnp.pad(Phi.T @ T, ((0, 1), (0, 0))),
                    jnp.sum(T * T), jnp.asarray(T.shape[0], T.dtype))


def _start(pb, capacity, alpha_max):
    """One active basis function, the one best aligned with the targets (Tipping & Faul),
    and noise std 0.1 of the (unit) output std."""
    B, M = pb.Gp.shape[0] - 1, pb.PTp.shape[1]
    norms, PT = jnp.diagonal(pb.Gp)[:B], pb.PTp[:B]
    j0 = jnp.argmax(jnp.sum(PT**2, axis=1) / norms)
    beta = 1.0 / (0.1**2 * pb.TT / (pb.N * M))
    proj = jnp.sum(PT[j0] ** 2) / norms[j0]
    alpha = jnp.ones(B, norms.dtype).at[j0].set(
        M * norms[j0] / jnp.maximum(proj - M / beta, 1e-3 * proj))
    inf = jnp.asarray(jnp.inf, norms.dtype)
    slots = jnp.full(capacity, B).at[0].set(j0)
    # the posterior of one weight in closed form: Sigma = 1 / (alpha + beta |phi|^2)
    sigma = 1.0 / (alpha[j0] + beta * norms[j0])
    g = pb.Gp[j0, :B]
    R = jnp.zeros((capacity, capacity), norms.dtype).at[0, 0].set(jnp.sqrt(sigma))
    S = beta * norms - beta**2 * sigma * g**2
    Q = beta * PT - beta**2 * sigma * jnp.outer(g, PT[j0])
    st = _State(jnp.zeros(B, bool).at[j0].set(True), alpha, slots, jnp.asarray(1), beta, R,
                pb.Gp[slots], S, Q, jnp.asarray(0), j0, inf, inf, inf, jnp.asarray(False))
    return _choose(st, alpha_max)


@eqx.filter_jit
def _solve(D2, T, lengthscale, capacity, max_iter, noise_every, tol, beta_tol, alpha_max):
    pb = _problem(D2, T, lengthscale)
    state = _start(pb, capacity, alpha_max)

    def converged(st):
        return (st.gain < tol) & (st.dlogbeta < beta_tol)

    def cond(st):
        return (st.it < max_iter) & ~converged(st) & ~st.singular

    def body(carry):
        # up to `every` - 1 basis actions, while the best one gains tol; then beta. The
        # interval doubles (to 8 noise_every at most) while beta moves by < 3 % per update.
        # `fresh` is the state after the last noise update whose posterior (a fresh
        # factorisation) was finite: basis actions that go non-finite stop on a NaN
        # gain, and the next factorisation shows it, so only that is checked
        st, every, fresh = carry
        start = st.it
        st = jax.lax.while_loop(
            lambda s: (s.it - start < every - 1) & (s.gain >= tol) & (s.it < max_iter),
            lambda s: _basis_update(pb, s, alpha_max), st)
        st = _noise_update(pb, st, alpha_max)
        finite = (jnp.isfinite(st.beta) & jnp.all(jnp.isfinite(st.R))
                  & jnp.all(jnp.isfinite(st.S)) & jnp.all(jnp.isfinite(st.Q)))
        st, fresh = st._replace(singular=~finite), jax.tree.map(
            lambda a, b: jnp.where(finite, a, b), st, fresh)
        return st, jnp.where(st.dlogbeta < 0.03, jnp.minimum(2 * every, 8 * noise_every),
                             noise_every), fresh

    state, _, fresh = jax.lax.while_loop(lambda c: cond(c[0]), body,
                                         (state, jnp.asarray(noise_every), state))
    # the loop ends on a noise update: unless it was singular, fresh is that state
    return (fresh.slots, fresh.alpha, fresh.beta, state.it, fresh.gain, converged(state),
            state.singular, _mean(pb, fresh), _covariance(fresh))


_squared_distances = jax.jit(lambda X: gp.squared_distances(X, X))


def fit(X, Y, lengthscale: float | None = None, *, capacity: int = 128, max_iter: int = 2000,
        noise_every: int = 30, tol: float = 1e-3, beta_tol: float = 1e-4,
        alpha_max: float = 1e12) -> tuple[RVM, FitInfo]:
    """Fit a multivariate RVM, X (N, D) -> Y (N, M) or (N,), in float64.

    `lengthscale` of the RBF basis (input units); default: the median pairwise distance of X over
    sqrt(2). At most `capacity` basis functions are active at once (the posterior
    lives in that many slots; FitInfo.full says when the cap was hit). Every
    `noise_every` iterations the noise is re-estimated (sooner once no basis action
    gains `tol`; the interval doubles, up to 8 noise_every, while an update moves beta by
    less than 3 %); the fit stops after `max_iter` iterations at the latest (plus the
    noise update of the last round). Returns the model (compacted to its relevance
    vectors, in the caller's default float dtype) and a FitInfo.
    """
    X = np.asarray(X, dtype=np.float64)
    Y = np.asarray(Y, dtype=np.float64)
    if Y.ndim == 1:
        Y = Y[:, None]
    if X.ndim != 2 or X.shape[0] < 2:
        raise ValueError(f"RVM inputs X must have shape (N >= 2, D), got {X.shape}")
    if Y.ndim != 2 or Y.shape[0] != X.shape[0]:
        raise ValueError(f"RVM targets Y must have shape ({X.shape[0]}, M), got {Y.shape}")
    for name, a in (("X", X), ("Y", Y)):
        if not np.all(np.isfinite(a)):
            raise ValueError(f"RVM {name} contains non-finite values")
    with jax.enable_x64(True):
        D2 = _squared_distances(jnp.asarray(X))
    if lengthscale is None:
        lengthscale = float(np.sqrt(np.median(np.asarray(D2)[np.triu_indices(len(X), 1)]) / 2))
    if not (np.isfinite(lengthscale) and lengthscale > 0):
        raise ValueError(f"RVM lengthscale must be finite and > 0, got {lengthscale}")
    B = X.shape[0] + 1
    capacity = min(int(capacity), B)
    y_mean = Y.mean(0)
    y_scale = np.where(Y.std(0) > 0, Y.std(0), 1.0)
    with jax.enable_x64(True), gp.one_blas_thread():
        out = _solve(D2, jnp.asarray((Y - y_mean) / y_scale), jnp.asarray(lengthscale),
                     capacity, max_iter, noise_every, tol, beta_tol, alpha_max)
        slots, alpha, beta, iterations, gain, converged, singular, mu, Sigma = jax.device_get(out)
    order = np.argsort(slots)
    order = order[slots[order] < B]                 # occupied slots by basis index
    basis = slots[order]
    mu, cov, alpha = mu[order], Sigma[np.ix_(order, order)], alpha[basis]
    has_bias = bool(basis.size and basis[-1] == B - 1)
    if not has_bias:                                # keep a (zero) bias row
        mu = np.vstack([mu, np.zeros((1, mu.shape[1]))])
        cov = np.pad(cov, ((0, 1), (0, 1)))
        alpha = np.append(alpha, np.inf)
    idx = basis[:-1] if has_bias else basis
    dtype = jnp.zeros(()).dtype                     # the caller's default float dtype
    model = RVM(*jax.device_put([np.asarray(a, dtype) for a in (
        X[idx], mu, cov, alpha, 1.0 / beta, lengthscale, y_mean, y_scale)]))
    info = FitInfo(int(iterations), bool(converged), float(gain), len(idx), has_bias,
                   len(basis) == capacity, bool(singular))
    return model, info


def predict(model: RVM, x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Predictive mean and variance at one input; (D,) -> ((M,), (M,))."""
    phi = _features(x, model.centres, model.lengthscale)
    mean = model.y_mean + model.y_scale * (phi @ model.weights)
    var = model.y_scale**2 * (model.noise + phi @ model.cov @ phi)
    return mean, var
