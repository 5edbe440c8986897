"""Figures (matplotlib, saved as PNG) shared by the demo and the experiments."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from jaxvh.carve import Grid


def silhouettes(sil, path, title: str = "silhouettes") -> None:
    """Save (C, H, W) bool silhouettes as a grid of images."""
    n = len(sil)
    cols = min(n, 4)
    rows = -(-n // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3 * cols, 2.4 * rows), squeeze=False)
    for k, ax in enumerate(axes.ravel()):
        ax.axis("off")
        if k < n:
            ax.imshow(sil[k], cmap="gray", interpolation="nearest")
            ax.set_title(f"camera {k}", fontsize=9)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def hull_vs_refined(grid: Grid, refined, hull, path, axis_xy=None) -> None:
    """Save vertical slices through the body axis: refined voxels (blue), phantom
    voxels of the visual hull (red), refined voxels the hull lost (yellow)."""
    lo = np.asarray(grid.origin)
    hi = lo + np.asarray(grid.shape) * grid.voxel_size
    if axis_xy is None:
        axis_xy = np.median(grid.centres()[refined][:, :2], axis=0) if refined.any() else lo[:2]
    index = np.clip(((np.asarray(axis_xy) - lo[:2]) / grid.voxel_size).astype(int), 0,
                    np.asarray(grid.shape[:2]) - 1)
    colours = np.array([[0, 0, 0], [0.2, 0.4, 1.0], [1.0, 0.15, 0.1], [1.0, 0.9, 0.1]])
    label = (refined & hull) * 1 + (hull & ~refined) * 2 + (refined & ~hull) * 3
    fig, axes = plt.subplots(1, 2, figsize=(9, 4.8))
    slices = ((label[:, index[1], :], "x-z slice through the axis", (lo[0], hi[0])),
              (label[index[0], :, :], "y-z slice through the axis", (lo[1], hi[1])))
    for ax, (sl, name, (a, b)) in zip(axes, slices):
        ax.imshow(colours[sl.T], origin="lower", extent=(a, b, lo[2], hi[2]),
                  interpolation="nearest")
        ax.set_title(name)
        ax.set_xlabel("m")
    axes[0].set_ylabel("height (m)")
    ratio = hull.sum() / max(refined.sum(), 1)
    fig.suptitle("refined (blue), phantom voxels of the hull (red), refined voxels the "
                 f"hull misses (yellow); hull / refined volume = {ratio:.2f}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
