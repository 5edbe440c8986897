"""Analytic scenes: unions of spheres and boxes with exact silhouettes.

A pixel is in the silhouette iff the ray through its centre hits a primitive
(no lens distortion). Used by the tests as ground truth, by the benchmarks and
by the front-end demo as a body-sized scene.
"""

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
    """(C, H, W) bool silhouettes of a union of ("sphere", c, r) / ("box", lo, hi).

    Each primitive only tests the rays in a conservative window around its image.
    """
    origin, dirs = pixel_rays(rig)
    dirs = dirs.reshape(rig.n_cameras, rig.height, rig.width, 3)
    hit = np.zeros(dirs.shape[:3], bool)
    K, R, t = (np.asarray(a, np.float64) for a in (rig.K, rig.R, rig.t))
    for kind, a, b in shapes:
        pts = (np.array([a]) if kind == "sphere" else
               np.array([[(a, b)[i][0], (a, b)[j][1], (a, b)[k][2]]
                         for i in (0, 1) for j in (0, 1) for k in (0, 1)]))
        pad = b if kind == "sphere" else 0.0
        for c in range(rig.n_cameras):
            cam = pts @ R[c].T + t[c]
            if np.any(cam[:, 2] <= pad + 1e-6):      # too close: test every ray
                u0, u1, v0, v1 = 0, rig.width, 0, rig.height
            else:
                uv = cam[:, :2] / cam[:, 2:] * K[c, [0, 1], [0, 1]] + K[c, :2, 2]
                rad = 1.5 * K[c, 0, 0] * pad / (cam[:, 2].min() - pad) + 2
                u0, v0 = np.maximum(np.floor(uv.min(0) - rad).astype(int), 0)
                u1 = int(min(np.ceil(uv[:, 0].max() + rad) + 1, rig.width))
                v1 = int(min(np.ceil(uv[:, 1].max() + rad) + 1, rig.height))
            if u0 >= u1 or v0 >= v1:
                continue
            d = dirs[c, v0:v1, u0:u1]
            o = origin[c]
            hit[c, v0:v1, u0:u1] |= (sphere_hits(o, d, a, b) if kind == "sphere"
                                     else box_hits(o, d, a, b))
    return hit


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


def chain(a, b, r_a, r_b, n: int = 10):
    """A limb (a tapered capsule from a to b, metres) as n overlapping spheres."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    return [("sphere", tuple(a + (b - a) * s), r_a + (r_b - r_a) * s)
            for s in np.linspace(0, 1, n)]


def body_scene(skirt: bool = True, height: float = 1.7):
    """A standing person of `height` metres, arms half raised, optionally in a skirt."""
    k = height / 1.7
    p = lambda *xyz: tuple(np.asarray(xyz) * k)
    parts = [("sphere", p(0, 0, 1.58), 0.11 * k)]
    parts += chain(p(0, 0, 0.95), p(0, 0, 1.42), 0.15 * k, 0.16 * k, 8)     # torso
    for s in (-1, 1):
        parts += chain(p(0.2 * s, 0, 1.4), p(0.45 * s, 0.1, 1.1), 0.05 * k, 0.04 * k, 8)
        parts += chain(p(0.45 * s, 0.1, 1.1), p(0.55 * s, 0.25, 0.9), 0.04 * k, 0.035 * k, 6)
        parts += chain(p(0.1 * s, 0, 0.9), p(0.12 * s, 0.05, 0.48), 0.08 * k, 0.06 * k, 8)
        parts += chain(p(0.12 * s, 0.05, 0.48), p(0.13 * s, -0.05, 0.06), 0.055 * k, 0.045 * k, 8)
    if skirt:  # a flared skirt from the waist to below the knees
        parts += chain(p(0, 0, 0.95), p(0, 0.03, 0.42), 0.17 * k, 0.30 * k, 12)
    return parts


SPHERE = [("sphere", (0.05, -0.03, 0.9), 0.35)]
BOX = [("box", (-0.25, -0.15, 0.4), (0.2, 0.3, 1.3))]
TWO_SPHERES = [("sphere", (-0.3, 0.0, 0.8), 0.22), ("sphere", (0.25, 0.1, 1.1), 0.2)]
