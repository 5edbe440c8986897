"""Analytic scenes for tests: exact silhouettes by casting a ray through every pixel centre."""

import numpy as np

from jaxvh.cameras import Rig


def pixel_rays(rig: Rig):
    """(C, H*W, 3) camera centres and unit ray directions in world metres (no distortion)."""
    v, u = np.mgrid[0:rig.height, 0:rig.width]
    pix = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], 0).astype(np.float64)
    K, R = np.asarray(rig.K, np.float64), np.asarray(rig.R, np.float64)
    dirs = np.einsum("cji,cjn->cni", R, np.linalg.inv(K) @ pix)
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    return rig.centres[:, None, :], dirs


def sphere_hits(origin, dirs, centre, radius):
    oc = origin - np.asarray(centre)
    b = np.sum(dirs * oc, -1)
    disc = b * b - (np.sum(oc * oc, -1) - radius ** 2)
    return (disc >= 0) & (-b + np.sqrt(np.maximum(disc, 0)) > 0)


def box_hits(origin, dirs, lo, hi):
    with np.errstate(divide="ignore", invalid="ignore"):
        t0 = (np.asarray(lo) - origin) / dirs
        t1 = (np.asarray(hi) - origin) / dirs
    tmin = np.nanmax(np.minimum(t0, t1), -1)
    tmax = np.nanmin(np.maximum(t0, t1), -1)
    return (tmax >= tmin) & (tmax > 0)


def silhouettes(rig: Rig, shapes):
    """(C, H, W) bool silhouettes of a union of ("sphere", c, r) / ("box", lo, hi)."""
    origin, dirs = pixel_rays(rig)
    hit = np.zeros(dirs.shape[:2], bool)
    for kind, a, b in shapes:
        hit |= sphere_hits(origin, dirs, a, b) if kind == "sphere" else box_hits(origin, dirs, a, b)
    return hit.reshape(rig.n_cameras, rig.height, rig.width)


def inside(points, shapes):
    """(..., 3) m -> bool: inside the union of shapes."""
    res = np.zeros(points.shape[:-1], bool)
    for kind, a, b in shapes:
        if kind == "sphere":
            res |= np.linalg.norm(points - np.asarray(a), axis=-1) < b
        else:
            res |= np.all((points > np.asarray(a)) & (points < np.asarray(b)), -1)
    return res


def distance_inside(points, shapes):
    """(..., 3) m -> signed depth inside the union (positive inside), for margins."""
    best = np.full(points.shape[:-1], -np.inf)
    for kind, a, b in shapes:
        if kind == "sphere":
            d = b - np.linalg.norm(points - np.asarray(a), axis=-1)
        else:
            d = np.min(np.minimum(points - np.asarray(a), np.asarray(b) - points), -1)
        best = np.maximum(best, d)
    return best


def dense_surface(occ):
    """Occupied voxels with an empty 6-neighbour (outside the array counts as empty)."""
    pad = np.pad(occ, 1)
    interior = np.ones_like(occ)
    for ax in range(3):
        for sh in (0, 2):
            sl = [slice(1, -1)] * 3
            sl[ax] = slice(sh, sh + occ.shape[ax])
            interior &= pad[tuple(sl)]
    return occ & ~interior


SPHERE = [("sphere", (0.05, -0.03, 0.9), 0.35)]
BOX = [("box", (-0.25, -0.15, 0.4), (0.2, 0.3, 1.3))]
TWO_SPHERES = [("sphere", (-0.3, 0.0, 0.8), 0.22), ("sphere", (0.25, 0.1, 1.1), 0.2)]
