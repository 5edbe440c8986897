"""How well f^-1 of the hull and the GPDM's dynamics are calibrated, measured against
the latent point of the true pose, and what the dynamics could add to detection.

    python experiments/latent_calibration.py [--clips dance=dance_a,exercise=jump,...]
        [--first-subject 6] [--subjects 2] [--frames 150] [--cameras 8,4] [--seed 0]
        [--out DIR] [--json]

`--clips` is a list of motion=clip pairs (a motion may repeat; exercise is tight
clothing, the others loose, as in `jaxvh table1`); each clip's model is the one
`jaxvh table1 --out DIR` trains or has cached in DIR/models/. For every frame of the
test subjects, at the TRUE heading (orientation errors stay out):

- x_in = f^-1(v) of the hull's descriptor (the refined inverse) and its least-squares
  variance s^2 tr((J^T J)^-1) / d (`gpdm.invert_variance`, what the adaptive
  likelihood width scales by nu_scale), and the same variance with the residuals of
  neighbouring bins allowed to correlate (a sandwich estimator with Bartlett weights,
  lag `--lag` bins in height and azimuth): how much of nu_scale the bins' correlation
  explains;
- x* = argmin_x |pose(x) - true angles|^2 (optimistix's Levenberg-Marquardt from x_in
  and from mu_X(x*) of the last frame, the better of the two), the latent point of the
  true pose through the pose RVM and PCA: detection's error |x_in - x*|^2 / d against
  its least-squares variance (the ratio is the nu_scale that would calibrate it), and
  the dynamics' one-step error |mu_X(x*_{t-1}) - x*_t|^2 / d (of order 2,
  |mu_X(x*_{t-1}, x*_{t-2}) - x*_t|^2 / d; `--dynamics-order`) against the variance
  the tracker's prior assumes (the GPDM's sigma_n^2 + process_noise^2);
- whether those errors are the white noise the tracker assumes: the lag-1
  autocorrelation of the dynamics' error (a persistent error is motion the dynamics
  miss) and its correlation with detection's error (which moves the best weight of
  the two);
- the RMS joint-angle error (degrees) of x* (the floor of the latent chain), of x_in
  (detection, M3 at the true heading) and of k x_in + (1 - k) mu_X(x*_{t-1}), detection
  and the dynamics combined with the last frame known exactly: with the tracker's
  weight per frame, k = prior / (prior + nu_t / 2), and with the best fixed k per
  sequence (on a grid). A filter knows the last frame less well than that, so where
  the best k is 1 the dynamics cannot help a filter's mean beat detection;
- the subject's playback speed over the training subject's (the studio's tempo).

Writes OUT/latent_calibration.json and OUT/latent_calibration.png, prints a table.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import equinox as eqx
import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
import optimistix as optx
import table1
from tqdm.auto import tqdm

from jaxvh import evaluate, gpdm, model, synth, tracker

WEIGHTS = np.linspace(0.0, 1.0, 41)   # the grid of k for the best combination


def parse_args(argv):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clips", default="dance=dance_a,exercise=jump,walking=walk",
                    help="motion=clip pairs (a motion may repeat)")
    ap.add_argument("--first-subject", type=int, default=6,
                    help="subjects FIRST..FIRST+S-1 (default the validation subjects 6-7)")
    ap.add_argument("--subjects", type=int, default=2)
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--train-frames", type=int, default=300)
    ap.add_argument("--cameras", default="8,4")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--lag", type=int, default=1,
                    help="bins in height and azimuth over which residuals may correlate")
    ap.add_argument("--dynamics-order", default="auto", type=model.dynamics_order,
                    help="the GPDM's dynamics on the last 1 (the paper's) or 2 latent points, "
                         "or auto (default): the better fit of the two")
    ap.add_argument("--out", type=Path, default=Path("latent_calibration"))
    ap.add_argument("--json", action="store_true", help="print the result as JSON last")
    a = ap.parse_args(argv)
    a.clips = table1.clip_pairs(ap, a.clips)
    a.cameras = [int(c) for c in a.cameras.split(",") if c]
    if (not a.cameras or any(c < 1 for c in a.cameras) or a.subjects < 1
            or a.first_subject < 1 or a.frames < 2 or a.lag < 0):
        ap.error("--cameras >= 1, --subjects, --first-subject "
                 ">= 1, --frames >= 2, --lag >= 0")
    return a


def bartlett_weights(config, lag: int) -> np.ndarray:
    """(D, D) weights of a residual pair in the sandwich estimator: the product of
    Bartlett weights 1 - |delta| / (lag + 1) in height and in cyclic azimuth, within
    each half of the descriptor (counts, radii); lag 0 gives the identity."""
    nh, na = config.n_height, config.n_azimuth
    h, a = np.divmod(np.arange(nh * na), na)
    dh = np.abs(h[:, None] - h[None])
    da = np.abs(a[:, None] - a[None])
    da = np.minimum(da, na - da)
    k = np.maximum(0, 1 - dh / (lag + 1)) * np.maximum(0, 1 - da / (lag + 1))
    return np.kron(np.eye(2), k)


def sandwich_variance(J, r, weights):
    """Per-dimension variance () of a least-squares estimate with Jacobian J (D, d) of
    the residual r (D,) at it, whose residuals correlate with the given weights (D, D):
    tr(B G^T weights G B) / d with B = (J^T J)^-1 and G = J * r[:, None], times D / (D -
    d). With identity weights and equal |r_i| it is the classical s^2 tr(B) / d."""
    D, d = J.shape
    B = gpdm.normal_inverse(J)
    G = J * r[:, None]
    return D / (D - d) * jnp.trace(B @ G.T @ weights @ G @ B) / d


def oracle_latent(m: model.Model, angles, starts):
    """x* (d,): argmin_x |pose(x) - angles|^2 from each of the starts (S, d), the best."""
    solver = optx.LevenbergMarquardt(rtol=1e-7, atol=1e-7)

    def solve(x0):
        sol = optx.least_squares(lambda x, a: tracker.pose_from_latent(m, x) - a, solver, x0,
                                 args=angles, max_steps=100, throw=False)
        return sol.value, jnp.sum((tracker.pose_from_latent(m, sol.value) - angles) ** 2)

    xs, costs = jax.vmap(solve)(starts)
    return xs[jnp.argmin(jnp.where(jnp.isfinite(costs), costs, jnp.inf))]


def lag1_autocorrelation(errors) -> float:
    """sum_t e_t . e_{t-1} / sum_t |e_t|^2 of a series of error vectors (T, d), about
    zero (not centred: a persistent offset counts as correlated)."""
    e = np.asarray(errors, np.float64)
    return float(np.sum(e[1:] * e[:-1]) / np.sum(e**2))


def error_correlation(a, b) -> float:
    """sum a . b / sqrt(sum |a|^2 sum |b|^2) of two error series (T, d), about zero."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.sum(a * b) / np.sqrt(np.sum(a**2) * np.sum(b**2)))


@eqx.filter_jit
def _frame(m: model.Model, weights, v, angles, history, first):
    """x_in = f^-1(v) (d,), its least-squares variance (), its sandwich variance () and
    x* (d,), solved from x_in and from mu_X(history), where the dynamics carry the last
    frames' x* (order, d), newest first (from mu_X of x_in at rest at the first frame,
    first () bool)."""
    x_in = tracker.inverse(m, v, "refined")
    J, r = gpdm.residual_jacobian(m.gpdm, v, x_in)
    carried = gpdm.mu_X(m.gpdm, jnp.where(first, jnp.broadcast_to(x_in, history.shape),
                                          history))
    x_star = oracle_latent(m, angles, jnp.stack([x_in, carried]))
    return (x_in, gpdm.least_squares_variance(J, r), sandwich_variance(J, r, weights),
            x_star)


_poses = eqx.filter_jit(lambda m, X: jax.vmap(lambda x: tracker.pose_from_latent(m, x))(X))
_predict = eqx.filter_jit(lambda m, H: jax.vmap(lambda h: gpdm.mu_X(m.gpdm, h))(H))


def paths(XS, order: int, t: int | None = None) -> np.ndarray:
    """The dynamics' inputs from latent points XS (T, d): for frame t, (order, d) the
    points before it, newest first (the first one repeated before the start); for every
    frame 1..T-1 with t None, (T - 1, order, d)."""
    XS = np.asarray(XS)
    frames = np.arange(1, len(XS)) if t is None else np.array([t])
    rows = np.maximum(frames[:, None] - 1 - np.arange(order), 0)
    out = XS[rows]
    return out if t is None else out[0]


def calibrate(m: model.Model, seq, plan, weights, params, train_speed: float,
              name: str = "") -> dict:
    """The measures of the module docstring for one test sequence (Sequence, its plan)."""
    H = float(seq.subject.height)
    theta = -model.heading(seq.root_rotation)
    X, LS, SW, XS = [], [], [], []
    for t in tqdm(range(seq.n_frames), desc=name, leave=False):
        V, _, _ = table1._hull_descriptor(plan, jnp.asarray(seq.frame_silhouettes(t)),
                                          jnp.float32(H), jnp.asarray([theta[t]], jnp.float32),
                                          config=m.config.descriptor)
        history = (paths(XS, m.gpdm.order, t) if XS
                   else np.zeros((m.gpdm.order, m.latent_dim), np.float32))
        x_in, ls, sw, x_star = _frame(m, weights, V[0],
                                      jnp.asarray(seq.joint_angles[t], jnp.float32),
                                      jnp.asarray(history), jnp.bool_(t == 0))
        X.append(np.asarray(x_in)), LS.append(float(ls)), SW.append(float(sw))
        XS.append(np.asarray(x_star))
    X, LS, SW, XS = np.array(X), np.array(LS), np.array(SW), np.array(XS)
    d = X.shape[1]
    true = seq.joint_angles
    pred = np.asarray(_predict(m, jnp.asarray(paths(XS, m.gpdm.order))))
    e_detect, e_dyn = X - XS, pred - XS[1:]    # (T, d), (T - 1, d)
    detect_err = (e_detect ** 2).sum(1) / d
    dyn_err = (e_dyn ** 2).sum(1) / d
    prior_var = float(gpdm.dynamics_noise(m.gpdm) + params.process_noise ** 2)
    half_nu = np.maximum(float(params.nu_scale) * LS[1:], tracker.MIN_LIKELIHOOD_WIDTH / 2)
    k_tracker = (prior_var / (prior_var + half_nu))[:, None]

    def rms(latents, frames=slice(None)):
        return evaluate.rms_deg(np.asarray(_poses(m, jnp.asarray(latents, jnp.float32))),
                                true[frames])

    combined = [rms(k * X[1:] + (1 - k) * pred, slice(1, None)) for k in WEIGHTS]
    best = int(np.argmin(combined))
    return {
        "ls_variance_median": float(np.median(LS)),
        "sandwich_over_ls_median": float(np.median(SW / LS)),
        "detection_err2_median": float(np.median(detect_err)),
        "detection_err2_mean": float(np.mean(detect_err)),
        "calibrated_nu_scale_median": float(np.median(detect_err / LS)),
        "dynamics_err2_median": float(np.median(dyn_err)),
        "dynamics_err2_mean": float(np.mean(dyn_err)),
        "prior_variance": prior_var,
        "dynamics_err_lag1_autocorrelation": lag1_autocorrelation(e_dyn),
        "detection_dynamics_err_correlation": error_correlation(e_detect[1:], e_dyn),
        "rms_deg_oracle_latent": rms(XS),
        "rms_deg_detection": rms(X),
        "rms_deg_detection_from_frame_1": rms(X[1:], slice(1, None)),
        "rms_deg_combined_tracker_k": rms(k_tracker * X[1:] + (1 - k_tracker) * pred,
                                          slice(1, None)),
        "tracker_k_median": float(np.median(k_tracker)),
        "rms_deg_combined_best_k": combined[best],
        "best_k": float(WEIGHTS[best]),
        "speed_over_training": float(seq.subject.speed / train_speed),
    }


def run(args) -> dict:
    params = tracker.default_params()
    result = {"config": {k: (str(v) if isinstance(v, Path) else v)
                         for k, v in vars(args).items() if k != "json"}, "cells": {}}
    for motion, clip in tqdm(args.clips, desc="clips"):
        clothing = "tight" if motion in table1.TIGHT else "loose"
        m, _, _ = table1.trained_model(args.out, motion, clip, clothing, args.train_frames,
                                       args.seed, args.dynamics_order)
        weights = jnp.asarray(bartlett_weights(m.config.descriptor, args.lag), jnp.float32)
        train_speed = synth.make_subject(0, args.seed).speed
        plans = table1.sized_plans(table1.studio_views(clip, clothing, args.train_frames, 0,
                                                       args.seed, args.cameras))
        for subject in range(args.first_subject, args.first_subject + args.subjects):
            views = table1.studio_views(clip, clothing, args.frames, subject, args.seed,
                                        args.cameras)
            for c, seq in views.items():
                name = f"{clip}/{c}/s{subject}"
                result["cells"][name] = calibrate(m, seq, plans[c], weights, params,
                                                     train_speed, name)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "latent_calibration.json").write_text(json.dumps(result, indent=1))
    figure(result["cells"], args.out / "latent_calibration.png")
    return result


def figure(cells: dict, path: Path) -> None:
    """Per sequence: the nu_scale that calibrates detection, and detection's RMS error
    beside the best combination with the dynamics (the last frame known)."""
    names = list(cells)
    x = np.arange(len(names))
    fig, (a, b) = plt.subplots(2, 1, figsize=(max(6, 0.45 * len(names)), 6), sharex=True)
    a.bar(x, [cells[n]["calibrated_nu_scale_median"] for n in names], color="tab:blue")
    a.axhline(float(tracker.default_params().nu_scale), color="k", ls="--", label="nu_scale (default)")
    a.set_ylabel("median |x_in - x*|^2 / LS var")
    a.legend()
    b.bar(x - 0.2, [cells[n]["rms_deg_detection_from_frame_1"] for n in names], 0.4,
          label="detection x_in")
    b.bar(x + 0.2, [cells[n]["rms_deg_combined_best_k"] for n in names], 0.4,
          label="best k x_in + (1-k) mu_X(x*_{t-1})")
    b.set_ylabel("RMS joint-angle error (deg)")
    b.set_xticks(x, names, rotation=60, ha="right", fontsize=7)
    b.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


COLUMNS = [("LS var", "ls_variance_median", ".5f"), ("sandw/LS", "sandwich_over_ls_median", ".2f"),
           ("det err2", "detection_err2_median", ".5f"),
           ("nu_scale*", "calibrated_nu_scale_median", ".1f"),
           ("dyn err2", "dynamics_err2_median", ".5f"), ("prior var", "prior_variance", ".5f"),
           ("dyn AC1", "dynamics_err_lag1_autocorrelation", ".2f"),
           ("det~dyn", "detection_dynamics_err_correlation", ".2f"),
           ("x* deg", "rms_deg_oracle_latent", ".2f"), ("det deg", "rms_deg_detection_from_frame_1", ".2f"),
           ("k deg", "rms_deg_combined_tracker_k", ".2f"), ("best deg", "rms_deg_combined_best_k", ".2f"),
           ("best k", "best_k", ".3f"), ("speed", "speed_over_training", ".3f")]


def main(argv=None) -> dict:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    result = run(args)
    width = max(len(n) for n in result["cells"])
    print(f"{'sequence':<{width}} " + " ".join(f"{h:>9}" for h, _, _ in COLUMNS))
    for name, cell in result["cells"].items():
        print(f"{name:<{width}} " + " ".join(f"{cell[k]:>9{f}}" for _, k, f in COLUMNS))
    if args.json:
        print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
