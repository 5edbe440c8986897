"""Figures (matplotlib, saved as PNG) shared by the demo and the experiments."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from jaxvh.carve import Grid  # noqa: E402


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


def hull_vs_refined(grid: Grid, refined, hull, path) -> None:
    """Save front (x-z) and side (y-z) projections: refined volume vs phantom voxels."""
    phantom = hull & ~refined
    lo = np.asarray(grid.origin)
    hi = lo + np.asarray(grid.shape) * grid.voxel_size
    fig, axes = plt.subplots(1, 2, figsize=(9, 4.8))
    for ax, axis, name, ext in ((axes[0], 1, "front (x-z)", (lo[0], hi[0], lo[2], hi[2])),
                                (axes[1], 0, "side (y-z)", (lo[1], hi[1], lo[2], hi[2]))):
        img = np.zeros(refined.sum(axis).shape + (3,))
        img[..., 0] = phantom.any(axis)
        img[..., 2] = refined.any(axis)
        img[..., 1] = 0.3 * img[..., 2]
        ax.imshow(np.swapaxes(img, 0, 1), origin="lower", extent=ext)
        ax.set_title(name)
        ax.set_xlabel("m")
    axes[0].set_ylabel("height (m)")
    ratio = hull.sum() / max(refined.sum(), 1)
    fig.suptitle(f"refined volume (blue) and phantom voxels of the visual hull (red); "
                 f"hull / refined = {ratio:.2f}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def descriptor_bars(desc, path, n_height: int = 5, n_azimuth: int = 16) -> None:
    """Save the two halves of a descriptor as (height x azimuth) images."""
    half = n_height * n_azimuth
    fig, axes = plt.subplots(1, 2, figsize=(9, 3))
    for ax, data, name in ((axes[0], desc[:half], "surface voxel fraction"),
                           (axes[1], desc[half:], "mean radius / H")):
        im = ax.imshow(data.reshape(n_height, n_azimuth), origin="lower", aspect="auto")
        ax.set_xlabel("azimuth bin")
        ax.set_ylabel("height bin")
        ax.set_title(name)
        fig.colorbar(im, ax=ax)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
