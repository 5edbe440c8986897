"""Exact silhouettes of primitive bodies, and refined volumes.

Why rasterise contours instead of ray-casting: every primitive of `jaxvh.synth.body` is
convex, and a central projection maps a convex set (in front of the camera) to a convex
set and line segments to line segments, so a primitive's silhouette is exactly the
convex hull of the projection of its contour generator. Those contours are known in
closed form: a sphere seen from a camera centre touches its cone of rays along a circle
(centre c - r^2/D^2 (c - e), radius r sqrt(1 - r^2/D^2)); an ellipsoid {c + M u} is the
affine image of the unit sphere, and tangency is affine-invariant, so its contour is M
applied to the unit sphere's circle for the viewpoint M^-1 (e - c); a capsule is the
convex hull of its two end spheres; a frustum the hull of its two end circles, and
where the floor cuts it (`body.FLOOR_Z`) the hull of its generators clipped to the
floor, the cut solid being convex too; a box that of its 8 corners. The hull of
`N_CONTOUR` contour points per circle, projected with
`jaxvh.cameras.project_camera` (in JAX, all frames and cameras at once) and filled by
OpenCV at 1/256 px sub-pixel precision, is a polygon inscribed in the true outline,
within r (1 - cos(pi / N)) < 0.05 px of it for outlines up to 40 px of radius and
< 0.2 px at 160 px. A pixel is set iff its centre (integer coordinates) lies in the
polygon (OpenCV's fill rule, boundary included). The cost is a few thousand polygon
fills per second of footage (about 18 fills per camera and frame) instead of 10^6 rays
per image; ray casting would need one ray-primitive test per pixel and primitive,
about 300 times more work on this CPU for the same exact answer.

With lens distortion (not in the studio rig) the contour points are still projected
exactly, but the straight hull edges between them are then an approximation.
"""

from __future__ import annotations

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from jaxvh.cameras import Rig, project_camera
from jaxvh.synth.body import FLOOR_Z, KINDS, Geometry

N_CONTOUR = 64
SHIFT = 8  # OpenCV fractional bits of polygon vertices


def _circle_basis(normal):
    """Two (..., 3) unit vectors spanning the plane perpendicular to (..., 3) normals."""
    normal = normal / np.linalg.norm(normal, axis=-1, keepdims=True)
    helper = np.where(np.abs(normal[..., :1]) < 0.9, [1.0, 0.0, 0.0], [0.0, 1.0, 0.0])
    e1 = np.cross(normal, helper)
    e1 /= np.linalg.norm(e1, axis=-1, keepdims=True)
    return e1, np.cross(normal, e1)


def _circle_at(centre, radius, e1, e2, th):
    """Points (..., n, 3) at angles th (..., n) on circles centre (..., 3), radius (...,)."""
    return centre[..., None, :] + radius[..., None, None] * (
        np.cos(th)[..., None] * e1[..., None, :] + np.sin(th)[..., None] * e2[..., None, :])


def _circle(centre, normal, radius, n: int):
    """Points (..., n, 3) on circles of (..., 3) centres, (..., 3) normals, (...,) radii."""
    e1, e2 = _circle_basis(normal)
    return _circle_at(centre, radius, e1, e2, 2 * np.pi * np.arange(n) / n)


def _sphere_contour(c, r, e, n):
    """Contour points (C, ..., n, 3) of spheres c (..., 3), r (...,) seen from e (C, 3)."""
    v = c[None] - e.reshape((-1,) + (1,) * (c.ndim - 1) + (3,))
    d2 = np.sum(v * v, -1)
    if np.any(d2 <= r[None] ** 2):
        raise ValueError("a camera is inside the body; move the subject or the cameras")
    k = (r[None] ** 2 / d2)
    return _circle(c[None] - k[..., None] * v, v, r[None] * np.sqrt(1 - k), n)


def _frustum_contour(g, n: int):
    """(T, m, 2 n + 4, 3) points whose hull is each frustum (T, m, 8) cut by the floor:
    the ends of its n generators (waist circle point to hem circle point) clipped to
    z >= FLOOR_Z, and the points where its two end circles cross the floor. A
    generator wholly under the floor, or a crossing that is not there, gives the
    waist centre (inside the cut solid while the waist is above the floor)."""
    c0, c1, r0, r1 = g[..., :3], g[..., 3:6], g[..., 6], g[..., 7]
    e1, e2 = _circle_basis(c1 - c0)
    th = 2 * np.pi * np.arange(n) / n
    p0, p1 = _circle_at(c0, r0, e1, e2, th), _circle_at(c1, r1, e1, e2, th)
    z0, z1 = p0[..., 2:] - FLOOR_Z, p1[..., 2:] - FLOOR_Z
    with np.errstate(divide="ignore", invalid="ignore"):
        cross = p0 + z0 / (z0 - z1) * (p1 - p0)      # where a generator meets the floor
    waist = c0[..., None, :]
    under = (z0 < 0) & (z1 < 0)
    ends = [np.where(under, waist, np.where(z0 < 0, cross, p0)),
            np.where(under, waist, np.where(z1 < 0, cross, p1))]
    # Circle point at angle th: z = c_z + r (A cos th + B sin th), A, B = e1_z, e2_z.
    A, B = e1[..., 2], e2[..., 2]
    for c, r in ((c0, r0), (c1, r1)):
        with np.errstate(divide="ignore", invalid="ignore"):
            cos_d = (FLOOR_Z - c[..., 2]) / (r * np.hypot(A, B))
        meets = np.abs(cos_d) <= 1
        d = np.arccos(np.where(meets, cos_d, 1.0))
        mid = np.arctan2(B, A)
        pts = _circle_at(c, r, e1, e2, np.stack([mid - d, mid + d], -1))
        ends.append(np.where(meets[..., None, None], pts, waist))
    return np.concatenate(ends, -2)


def contour_points(geometry: Geometry, centres, n: int = N_CONTOUR) -> list[np.ndarray]:
    """Per kind of `KINDS`: (C, T, n_kind, points, 3) m, the contour generator of every
    primitive seen from each camera centre (C, 3) (its silhouette is their hull)."""
    e = np.asarray(centres, np.float64)
    C = e.shape[0]
    out = []
    for kind in KINDS:
        g = getattr(geometry, kind)
        T, m = g.shape[:2]
        if kind == "spheres":
            pts = _sphere_contour(g[..., :3], g[..., 3], e, n)
        elif kind == "capsules":
            pts = np.concatenate([_sphere_contour(g[..., :3], g[..., 6], e, n),
                                  _sphere_contour(g[..., 3:6], g[..., 6], e, n)], -2)
        elif kind == "ellipsoids":
            M = g[..., 3:].reshape(T, m, 3, 3)
            Minv = np.linalg.inv(M) if m else M
            eu = np.einsum("tmij,ctmj->ctmi", Minv, e[:, None, None] - g[None, ..., :3])
            d2 = np.sum(eu * eu, -1)
            k = 1.0 / d2
            u = _circle(k[..., None] * eu, eu, np.sqrt(1 - k), n)       # (C, T, m, n, 3)
            pts = g[None, :, :, None, :3] + np.einsum("tmij,ctmnj->ctmni", M, u)
        elif kind == "boxes":
            M = g[..., 3:].reshape(T, m, 3, 3)
            s = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], float)
            pts = g[:, :, None, :3] + np.einsum("tmij,nj->tmni", M, s)
            pts = np.broadcast_to(pts[None], (C,) + pts.shape)
        else:
            pts = _frustum_contour(g, n)
            pts = np.broadcast_to(pts[None], (C,) + pts.shape)
        out.append(pts)
    return out


@jax.jit
def _project_all(rig: Rig, points):
    """(C, N, 3) m, one point set per camera -> (C, N, 2) px, (C, N) depth m."""
    one = lambda K, R, t, d, p: project_camera(K, R, t, d, p, rig.distorted)
    return jax.vmap(one)(rig.K, rig.R, rig.t, rig.dist, points)


def project_contours(rig: Rig, geometry: Geometry) -> list[np.ndarray]:
    """Per kind: (C, T, n_kind, points, 2) px of the contour points in every camera."""
    pts = contour_points(geometry, rig.centres)
    C = rig.n_cameras
    flat = np.concatenate([p.reshape(C, -1, 3) for p in pts], 1)
    uv, depth = _project_all(rig, jnp.asarray(flat, rig.K.dtype))
    if np.any(np.asarray(depth) <= 1e-3):
        raise ValueError("part of the body is behind a camera; move the subject")
    uv = np.asarray(uv, np.float64)
    out, i = [], 0
    for p in pts:
        size = int(np.prod(p.shape[1:-1]))
        out.append(uv[:, i:i + size].reshape(p.shape[:-1] + (2,)))
        i += size
    return out


def rasterise(polygons, width: int, height: int) -> np.ndarray:
    """(height, width) uint8, 1 where a pixel centre lies in the hull of any point set
    of `polygons` (a list of (P, 2) px arrays)."""
    img = np.zeros((height, width), np.uint8)
    for poly in polygons:
        hull = cv2.convexHull(poly.astype(np.float32))
        fixed = np.round(hull.astype(np.float64) * (1 << SHIFT)).astype(np.int32)
        cv2.fillConvexPoly(img, fixed, 1, cv2.LINE_8, SHIFT)
    return img


def frame_polygons(projected: list[np.ndarray], c: int, t: int) -> list[np.ndarray]:
    """The (P, 2) px point sets of every primitive of frame t in camera c."""
    return [prim for kind in projected for prim in kind[c, t]]


def silhouettes(rig: Rig, geometry: Geometry) -> np.ndarray:
    """(T, C, H, W) bool exact silhouettes of every frame in every camera."""
    proj = project_contours(rig, geometry)
    return np.stack([np.stack([rasterise(frame_polygons(proj, c, t), rig.width,
                                         rig.height).astype(bool)
                               for c in range(rig.n_cameras)])
                     for t in range(geometry.n_frames)])
