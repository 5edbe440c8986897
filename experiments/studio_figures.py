"""Pictures of the synthetic capture studio and its phantom-volume table.

    python experiments/studio_figures.py [--out experiments/figures] [--frames 300]
        [--every 30] [--json]

Writes studio_silhouettes.png (the 8 silhouettes of one frame), studio_phantoms.png (a
skirted subject's refined volume beside its 4- and 8-camera visual hulls, phantom voxels
in red), studio_skeleton.png (the skeleton over one camera view), and prints the
phantom table: volume(visual hull) / volume(refined), mean over every `--every`-th frame
of `--frames`-frame sequences of the training subject, for dance (dance_a), exercise
(jump) and walking (walk), tight and loose clothing, 4 and 8 cameras.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from jaxvh import synth
from jaxvh.cameras import FOUR_OF_EIGHT, project
from jaxvh.carve import dense_visual_hull
from jaxvh.synth import skeleton

MOTIONS = (("dance", "dance_a"), ("exercise", "jump"), ("walking", "walk"))
BONES = [(j.parent, i) for i, j in enumerate(skeleton.JOINTS) if j.parent >= 0]


def hulls(seq, t):
    """Refined volume, 8- and 4-camera visual hulls of frame t (bool grid arrays), carved
    at every voxel centre (the reference carving: no cell lists to overflow)."""
    sil = seq.frame_silhouettes(t)
    four = list(FOUR_OF_EIGHT)
    return (seq.refined_volume(t), np.asarray(dense_visual_hull(seq.rig, seq.grid, sil)),
            np.asarray(dense_visual_hull(seq.rig.subset(four), seq.grid, sil[four])))


def phantom_table(frames: int, every: int) -> list[dict]:
    rows = []
    for label, motion in MOTIONS:
        for clothing in synth.CLOTHING:
            seq = synth.generate(motion, clothing, 8, frames, 0, 0, progress=False)
            r8, r4 = [], []
            for t in range(0, frames, every):
                ref, h8, h4 = hulls(seq, t)
                r8.append(h8.sum() / ref.sum())
                r4.append(h4.sum() / ref.sum())
            rows.append({"motion": label, "clip": motion, "clothing": clothing,
                         "vh8_over_refined": float(np.mean(r8)),
                         "vh4_over_refined": float(np.mean(r4))})
    return rows


def figure_silhouettes(seq, t, path):
    fig, axes = plt.subplots(2, 4, figsize=(16, 6.4))
    for c, ax in enumerate(axes.ravel()):
        ax.imshow(seq.frame_silhouettes(t)[c], cmap="gray")
        ax.set_title(f"camera {c}")
        ax.axis("off")
    fig.suptitle(f"{seq.provenance['clip']}, {seq.provenance['clothing']} clothing, frame {t}")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def _colour(ref, hull, axis):
    """RGB projection along `axis`: grey = refined volume, red = phantom voxels only."""
    r, h = ref.any(axis), hull.any(axis)
    img = np.ones(r.shape + (3,))
    img[h & ~r] = (0.85, 0.1, 0.1)
    img[r] = (0.35, 0.35, 0.35)
    return np.transpose(img, (1, 0, 2))[::-1]        # z (or y) upwards


def figure_phantoms(seq, t, path):
    ref, h8, h4 = hulls(seq, t)
    g = seq.grid
    fig, axes = plt.subplots(2, 3, figsize=(12, 9))
    k = round((1.0 - g.origin[2]) / g.voxel_size)            # slice at z = 1.0 m
    for col, (name, vol) in enumerate((("refined volume", ref), ("8-camera hull", h8),
                                       ("4-camera hull", h4))):
        ratio = vol.sum() / ref.sum()
        axes[0, col].imshow(_colour(ref, vol, 1))
        axes[0, col].set_title(f"{name} (x {ratio:.2f}), side view")
        sl = (slice(None), slice(None), slice(k, k + 1))
        axes[1, col].imshow(_colour(ref[sl], vol[sl], 2))
        axes[1, col].set_title("slice z = 1.0 m, from above")
        for ax in axes[:, col]:
            ax.axis("off")
    fig.suptitle("skirted subject: phantom voxels of the visual hull in red")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def figure_skeleton(seq, t, path, camera=0):
    uv = np.asarray(project(seq.rig, seq.joints[t])[0])[camera]
    fig, ax = plt.subplots(figsize=(8, 6))
    ax.imshow(seq.frame_silhouettes(t)[camera], cmap="gray", alpha=0.6)
    for a, b in BONES:
        ax.plot(uv[[a, b], 0], uv[[a, b], 1], "-", color="tab:orange", lw=3)
    ax.plot(uv[:, 0], uv[:, 1], "o", color="tab:blue", ms=5)
    lo, hi = uv.min(0) - 120, uv.max(0) + 120
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(hi[1], lo[1])
    ax.set_title(f"skeleton over camera {camera}, frame {t}")
    ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="experiments/figures")
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--every", type=int, default=30)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t = 45
    loose = synth.generate("dance_a", "loose", 8, t + 1, 0, 0, progress=False)
    figure_silhouettes(loose, t, out / "studio_silhouettes.png")
    figure_phantoms(loose, t, out / "studio_phantoms.png")
    tight = synth.generate("dance_a", "tight", 8, t + 1, 0, 0, progress=False)
    figure_skeleton(tight, t, out / "studio_skeleton.png")
    rows = phantom_table(args.frames, args.every)
    if args.json:
        print(json.dumps(rows, indent=1))
        return
    print("| motion | clothing | VH/refined, 8 cameras | VH/refined, 4 cameras |")
    print("|---|---|---|---|")
    for r in rows:
        print(f"| {r['motion']} ({r['clip']}) | {r['clothing']} | "
              f"{r['vh8_over_refined']:.2f} | {r['vh4_over_refined']:.2f} |")


if __name__ == "__main__":
    main()
