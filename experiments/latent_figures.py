"""The learned GPDM latent space of a dance clip, like the paper's Fig. 3.

Trains a GPDM with d = 3 on the refined-volume descriptors of a skirted subject
dancing (300 frames of dance_a by default) and plots the training trajectory with
the variance sigma_V^2 (eq. 6) as colour: in 3-D (a cloud of probe points) and on
the plane of the first two latent dimensions through the trajectory's mean.

    python experiments/latent_figures.py [--clip dance_a] [--frames 300] [--out experiments/figures]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from jaxvh import gpdm, model, synth


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clip", default="dance_a")
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("experiments/figures"))
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)

    seq = synth.generate(args.clip, "loose", 8, args.frames, subject=0, seed=args.seed)
    V = model.training_descriptors(seq)
    with jax.enable_x64(True):
        g, info = gpdm.fit(V, 3)
    g = jax.tree.map(lambda a: jnp.asarray(a, jnp.float32) if hasattr(a, "dtype")
                     and jnp.issubdtype(a.dtype, jnp.floating) else a, g)
    X = np.asarray(g.X)
    var = jax.jit(jax.vmap(lambda x: gpdm.sigma2_V(g, x)))
    lo, hi = X.min(0) - 0.3 * np.ptp(X, 0), X.max(0) + 0.3 * np.ptp(X, 0)

    fig = plt.figure(figsize=(12, 5.5))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    probes = np.random.default_rng(0).uniform(lo, hi, (6000, 3)).astype(np.float32)
    pv = np.asarray(var(jnp.asarray(probes)))
    near = pv < 0.9      # the far field is uniformly ~1 and would hide the trajectory
    sc = ax.scatter(*probes[near].T, c=pv[near], cmap="jet", s=4, alpha=0.35, vmin=0, vmax=1)
    ax.plot(*X.T, "k-", lw=0.8)
    ax.scatter(*X.T, c=np.asarray(var(jnp.asarray(X))), cmap="jet", vmin=0, vmax=1,
               s=12, edgecolors="k", linewidths=0.3)
    ax.set_xlabel("x1")
    ax.set_ylabel("x2")
    ax.set_zlabel("x3")
    ax.set_title(f"GPDM latent space of {args.clip} ({args.frames} frames)")
    fig.colorbar(sc, ax=ax, shrink=0.6, label="sigma_V^2 (eq. 6)")

    ax2 = fig.add_subplot(1, 2, 2)
    gx, gy = np.meshgrid(np.linspace(lo[0], hi[0], 160), np.linspace(lo[1], hi[1], 160))
    plane = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, X[:, 2].mean())], 1)
    pv2 = np.asarray(var(jnp.asarray(plane, jnp.float32))).reshape(gx.shape)
    im = ax2.imshow(pv2, origin="lower", extent=(lo[0], hi[0], lo[1], hi[1]), cmap="jet",
                    vmin=0, vmax=1, aspect="auto")
    ax2.plot(X[:, 0], X[:, 1], "w-", lw=0.8)
    ax2.quiver(X[:-1, 0], X[:-1, 1], np.diff(X[:, 0]), np.diff(X[:, 1]), color="w",
               angles="xy", scale_units="xy", scale=1, width=0.003)
    ax2.set_xlabel("x1")
    ax2.set_ylabel("x2")
    ax2.set_title("sigma_V^2 on the plane x3 = mean, with the motion")
    fig.colorbar(im, ax=ax2, label="sigma_V^2")
    fig.tight_layout()
    path = args.out / "latent_space.png"
    fig.savefig(path, dpi=110)
    print(f"GPDM objective {info.objective:.1f} after {info.steps} steps -> {path}")


if __name__ == "__main__":
    main()
