"""A held-out criterion for the GPDM's dynamics order, against the fit's objective.

    python experiments/dynamics_order_heldout.py MODELS_DIR [--out FILE.json]

MODELS_DIR holds pairs of models of one training subject, one fitted with each order
(as `jaxvh table1 --dynamics-order 1` and `2` cache them: `...-dynamics1.npz` and
`...-dynamics2.npz`, with their `.json` summaries). For each pair and each order, every
training frame t is predicted from the frames before it with frame t left out of
both GPs (closed-form leave-one-out, Rasmussen and Williams 2006, Section 5.4.2):

- x-hat_t, the dynamics GP's leave-one-out mean of x_t given x_{t-1} (and x_{t-2});
- v-hat_t, the observation GP's mean at x-hat_t without frame t's descriptor;
- descriptor error: the mean over frames of |v-hat_t - v_t|^2 (unweighted), beside
  the error of predicting no motion, |v_{t-1} - v_t|^2; both orders model the same
  descriptors, so the two errors compare where the latent spaces do not;
- pose error: the RMS joint-angle error (degrees) of the pose RVM and PCA at x-hat_t.

The order of lower held-out error is the criterion's choice; the objective's is the
order of lower negative log posterior (what `dynamics_order="auto"` keeps). Prints a
table and writes the numbers as JSON.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax
import jax.numpy as jnp

from jaxvh import evaluate, gp, model, tracker


def loo_means(post: gp.GPPosterior, Y: jax.Array) -> jax.Array:
    """Leave-one-out predictive means of a GP conditioned on (post.X, Y (N, D)) at its
    own training inputs: (N, D), row i the mean at X_i given every point but i."""
    precision = post.chol_inv.T @ post.chol_inv
    return Y - post.alpha / jnp.diag(precision)[:, None]


def mean_without(post: gp.GPPosterior, x: jax.Array, i: jax.Array) -> jax.Array:
    """The GP's mean at x (d,) conditioned on every training point but row i: (D,)."""
    precision = post.chol_inv.T @ post.chol_inv
    k = post.kernel.cross(x, post.X)
    alpha_without = post.alpha - jnp.outer(precision[:, i], post.alpha[i]) / precision[i, i]
    return post.offset + k @ alpha_without


def heldout(m: model.Model) -> dict:
    """Held-out one-step errors of a model on its own training frames (module docstring)."""
    g = m.gpdm.astype(jnp.float64)
    n, order = g.X.shape[0], g.order
    t_next = jnp.arange(order, n)
    x_hat = loo_means(g.dyn, g.X[t_next])
    V = jnp.asarray(m.train_descriptors, jnp.float64)
    v_hat = jax.vmap(lambda x, t: mean_without(g.obs, x, t))(x_hat, t_next)
    pose = jax.vmap(lambda x: tracker.pose_from_latent(m, x))(x_hat.astype(jnp.float32))
    return {"descriptor_error": float(jnp.mean(jnp.sum((v_hat - V[t_next]) ** 2, 1))),
            "no_motion_error": float(jnp.mean(jnp.sum((V[t_next - 1] - V[t_next]) ** 2, 1))),
            "pose_rms_deg": evaluate.rms_deg(pose, m.train_joint_angles[order:])}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("models", type=Path, help="a directory of -dynamics1 / -dynamics2 pairs")
    ap.add_argument("--out", type=Path, help="write the numbers here as JSON")
    args = ap.parse_args(argv)
    pairs = sorted(p.name[:-len("-dynamics1.npz")] for p in args.models.glob("*-dynamics1.npz")
                   if (args.models / p.name.replace("-dynamics1", "-dynamics2")).is_file())
    if not pairs:
        raise SystemExit(f"{args.models}: no pair of -dynamics1.npz and -dynamics2.npz models")
    result = {}
    with jax.enable_x64(True):
        for stem in pairs:
            row = {}
            for order in (1, 2):
                path = args.models / f"{stem}-dynamics{order}.npz"
                row[str(order)] = heldout(model.load(path))
                row[str(order)]["objective"] = json.loads(
                    path.with_suffix(".json").read_text())["gpdm_objective"]
            row["choice"] = {name: min(("1", "2"), key=lambda o, k=key: row[o][k])
                             for name, key in (("objective", "objective"),
                                               ("descriptor", "descriptor_error"),
                                               ("pose", "pose_rms_deg"))}
            result[stem] = row
    print("| model | objective 2 - 1 | descriptor error 1 / 2 (no motion) | pose RMS 1 / 2 "
          "(deg) | chosen: objective, descriptor, pose |\n|---|---|---|---|---|")
    for stem, r in result.items():
        a, b = r["1"], r["2"]
        print(f"| {stem} | {b['objective'] - a['objective']:+.0f} | "
              f"{a['descriptor_error']:.5f} / {b['descriptor_error']:.5f} "
              f"({a['no_motion_error']:.5f}) | {a['pose_rms_deg']:.2f} / {b['pose_rms_deg']:.2f} "
              f"| {', '.join(r['choice'].values())} |")
    if args.out:
        args.out.write_text(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    main()
