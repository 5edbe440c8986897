"""Does the visual hull constraint improve one frame's estimate? M4's likelihood against
M5's, with and without the carving, on the same particles.

Per clip and camera count, on every `--every`-th frame of `--subjects` subjects (by
default validation subjects 6-7, never table1's test subjects): the hull's descriptor v
at the TRUE heading (so that orientation errors do not enter), f^-1(v) and the adaptive
likelihood width nu_t as the tracker computes them, and `--particles` particles drawn
from N(x*, seed_spread^2 I) around the truth's latent x*: the latent point whose pose
(pose RVM and PCA) is closest to the true joint angles (optimistix's
Levenberg-Marquardt from the training latent of closest pose). Each method weights
the same particles by `tracker.log_likelihood`; the estimate is the weighted mean's
pose, as in the tracker. Reported: the RMS joint-angle error (degrees) of M4, of M5
(w_input 0.1, the carving (9) and penalty (8)) and of M5 with the penalty alone
(w_input 1e6), over the frames, and Spearman's rank correlation, averaged over
frames, between each likelihood and the particles' own pose errors (negated: higher
is better).

    python experiments/constraint_one_step.py --clips dance=dance_b,dance=dance_a --json

Models are trained or read from OUT/models/ as `jaxvh table1` does, so a table1 run's
OUT serves.
"""

from __future__ import annotations

import argparse
import json
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import table1
from scipy.stats import spearmanr
from tqdm.auto import tqdm

from jaxvh import evaluate, model, rvm, tracker

VARIANTS = {"M4": ("M4", 0.1), "M5": ("M5", 0.1), "M5 penalty alone": ("M5", 1e6)}


def parse_args(argv):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clips", default="dance=dance_a,exercise=jump,walking=walk")
    ap.add_argument("--subjects", default="6,7")
    ap.add_argument("--every", type=int, default=5)
    ap.add_argument("--cameras", default="8,4")
    ap.add_argument("--particles", type=int, default=256)
    table1.add_model_folder_options(ap)
    args = ap.parse_args(argv)
    args.clip_pairs = table1.clip_pairs(ap, args.clips)
    table1.subjects_and_cameras(ap, args)
    if args.every < 1 or args.particles < 2:
        ap.error("--every must be >= 1 and --particles >= 2")
    return args


def weighted_estimates(m: model.Model, params, v, x_rvm, x_in, nu, particles):
    """Per variant (VARIANTS order), for the hull's descriptor v (D,), the RVM's f^-1
    of it x_rvm (d,), f^-1 of it x_in (d,), width nu () and particles (P, d): the
    weighted mean's joint angles (V, J) and the particles' log-likelihoods (V, P)."""
    out_angles, out_loglik = [], []
    for method, w_input in VARIANTS.values():
        p = params._replace(w_input=jnp.float32(w_input))
        loglik = tracker.log_likelihood(m, p, method, v, x_rvm, x_in, nu, particles)
        w = jax.nn.softmax(loglik)
        out_angles.append(tracker.pose_from_latent(m, w @ particles))
        out_loglik.append(loglik)
    return jnp.stack(out_angles), jnp.stack(out_loglik)


def truth_latent(m: model.Model, angles, x0):
    """The latent point (d,) whose pose is closest (least squares, radians) to the
    joint angles (J,) degrees, from x0 (d,)."""
    target = jnp.deg2rad(angles)
    residual = lambda x, _: jnp.deg2rad(tracker.pose_from_latent(m, x)) - target
    sol = optx.least_squares(residual, optx.LevenbergMarquardt(rtol=1e-6, atol=1e-6), x0,
                             max_steps=100, throw=False)
    return sol.value


@eqx.filter_jit
def _frame(tr: tracker.Tracker, params, v_hull, angles, train_angles, key, n_particles: int):
    """One frame: the variants' estimates (V, J), log-likelihoods (V, P), and each
    particle's joint angles (P, J), given the true joint angles (J,) degrees and the
    poses of the training latents (N, J)."""
    m = tr.model
    x0 = m.train_latent[jnp.argmin(jnp.sum((train_angles - angles) ** 2, 1))]
    x_star = truth_latent(m, angles, x0)
    particles = x_star + params.seed_spread * jax.random.normal(
        key, (n_particles,) + x_star.shape, x_star.dtype)
    x_rvm, _ = rvm.predict(m.inverse_map, v_hull)
    x_in = tracker.refine(m, v_hull, x_rvm, tr.inverse)
    nu = tracker.likelihood_width(tr, params, v_hull, x_in)
    angles, loglik = weighted_estimates(m, params, v_hull, x_rvm, x_in, nu, particles)
    particle_angles = jax.vmap(lambda x: tracker.pose_from_latent(m, x))(particles)
    return angles, loglik, particle_angles


def run_clip(args, motion: str, clip: str) -> dict:
    clothing = "tight" if motion in table1.TIGHT else "loose"
    m, _, _ = table1.trained_model(args.out, motion, clip, clothing, args.train_frames,
                                   args.seed)
    plans = table1.sized_plans(table1.studio_views(clip, clothing, args.train_frames, 0,
                                                   args.seed, args.camera_list))
    params = tracker.default_params()
    # The width reads only the model and the likelihood setting: one tracker serves
    # every camera count and subject.
    c0 = args.camera_list[0]
    tr = tracker.make_tracker(m, plans[c0].rig, plans[c0].grid)
    train_angles = jax.vmap(lambda x: tracker.pose_from_latent(m, x))(m.train_latent)
    key = jax.random.PRNGKey(args.seed)
    errors = {c: {name: [] for name in VARIANTS} for c in args.camera_list}
    rho = {c: {name: [] for name in VARIANTS} for c in args.camera_list}
    for s in args.subject_list:
        views = table1.studio_views(clip, clothing, 300, s, args.seed, args.camera_list)
        seq = next(iter(views.values()))
        H = float(seq.subject.height)
        theta = -model.heading(seq.root_rotation)
        for t in tqdm(range(0, seq.n_frames, args.every), desc=f"{clip} subject {s}"):
            truth = jnp.asarray(seq.joint_angles[t], jnp.float32)
            for c, view in views.items():
                d, _, _ = table1._hull_descriptor(
                    plans[c], jnp.asarray(view.frame_silhouettes(t)), jnp.float32(H),
                    jnp.asarray([theta[t]], jnp.float32), config=m.config.descriptor)
                key, k = jax.random.split(key)
                angles, loglik, particle_angles = _frame(
                    tr, params, d[0], truth, train_angles, k, args.particles)
                own = np.sqrt(np.mean((np.asarray(particle_angles) - seq.joint_angles[t]) ** 2, 1))
                for name, a, ll in zip(VARIANTS, np.asarray(angles), np.asarray(loglik)):
                    errors[c][name].append(evaluate.rms_deg(a[None], seq.joint_angles[t][None]))
                    rho[c][name].append(spearmanr(ll, -own)[0])
    return {str(c): {name: {"rms_deg": float(np.sqrt(np.mean(np.square(errors[c][name])))),
                            "spearman": float(np.nanmean(rho[c][name]))}
                     for name in VARIANTS} for c in args.camera_list}


def main(argv=None) -> dict:
    args = parse_args(argv)
    start = time.perf_counter()
    result = {"config": {k: getattr(args, k) for k in
                         ("clips", "subjects", "every", "cameras", "particles", "seed",
                          "train_frames")},
              "clips": {}}
    for motion, clip in args.clip_pairs:
        result["clips"][clip] = run_clip(args, motion, clip)
    result["wall_s"] = round(time.perf_counter() - start, 1)
    print("| clip | cameras | " + " | ".join(f"{n} RMS (rho)" for n in VARIANTS) + " |")
    print("|---|---|" + "---|" * len(VARIANTS))
    for clip, cells in result["clips"].items():
        for c, cell in cells.items():
            print(f"| {clip} | {c} | " + " | ".join(
                f"{cell[n]['rms_deg']:.2f} ({cell[n]['spearman']:.2f})" for n in VARIANTS) + " |")
    if args.json:
        print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
