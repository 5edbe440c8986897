import cv2
import numpy as np
import pytest

from jaxvh.cameras import FOUR_OF_EIGHT, studio_rig
from jaxvh.carve import Grid, visual_hull
from jaxvh.synth import body, mocap, render, skeleton


def _geometry(spheres=(), capsules=(), ellipsoids=(), boxes=(), frusta=()):
    rows = dict(zip(body.KINDS, (spheres, capsules, ellipsoids, boxes, frusta)))
    return body.Geometry(*(np.asarray(rows[k], np.float64).reshape(1, -1, body.WIDTHS[k])
                           for k in body.KINDS))


def _conic(rig, c, centre, r):
    """The analytic image conic (3, 3) of a sphere in camera c, pixel coordinates."""
    K, R, t = (np.asarray(a, np.float64) for a in (rig.K[c], rig.R[c], rig.t[c]))
    x = R @ centre + t
    Q = np.outer(x, x) - (x @ x - r * r) * np.eye(3)
    Ki = np.linalg.inv(K)
    return -Ki.T @ Q @ Ki          # negative inside the ellipse


@pytest.mark.parametrize("centre,r", [((0.1, -0.2, 1.0), 0.25), ((0.6, 0.5, 0.4), 0.08)])
def test_sphere_silhouette_matches_projected_ellipse(centre, r):
    rig = studio_rig(8)
    centre = np.asarray(centre)
    sil = render.silhouettes(rig, _geometry(spheres=[[*centre, r]]))[0]
    v, u = np.mgrid[0:rig.height, 0:rig.width]
    X = np.stack([u, v, np.ones_like(u)], -1).astype(np.float64)
    for c in range(rig.n_cameras):
        Cm = _conic(rig, c, centre, r)
        f = np.einsum("...i,ij,...j->...", X, Cm, X)
        grad = 2 * np.einsum("ij,...j->...i", Cm, X)[..., :2]
        dist = f / np.linalg.norm(grad, axis=-1)           # signed px, first order
        assert sil[c][dist < -1.0].all(), "pixels well inside the ellipse are missing"
        assert not sil[c][dist > 1.0].any(), "pixels well outside the ellipse are set"
        assert sil[c].sum() > 50


def test_inside_matches_definitions():
    g = _geometry(capsules=[[0, 0, 0, 0, 0, 1, 0.1]],
                  boxes=[[2, 0, 0, 0.1, 0, 0, 0, 0.2, 0, 0, 0, 0.3]],
                  frusta=[[5, 0, 1, 5, 0, 0, 0.1, 0.3]])
    pts = np.array([[0.05, 0, 0.5], [0.15, 0, 0.5], [0, 0, 1.09], [2.09, 0.19, 0.29],
                    [2.11, 0, 0], [5.19, 0, 0.5], [5.21, 0, 0.5], [5, 0, 1.01]])
    np.testing.assert_array_equal(body.inside(g, pts), [1, 0, 1, 1, 0, 1, 0, 0])


def test_voxelise_equals_inside_at_centres():
    grid = Grid((-0.3, -0.3, 0.0), 0.02, (30, 30, 40))
    g = _geometry(spheres=[[0.05, 0, 0.3, 0.12]], capsules=[[0, 0, 0.2, 0.1, 0.1, 0.6, 0.05]],
                  ellipsoids=[[0, 0.1, 0.5, 0.1, 0.05, 0, 0, 0.1, 0, 0, 0, 0.2]],
                  frusta=[[0, 0, 0.7, 0.1, 0, 0.3, 0.1, 0.25]])
    ref = body.inside(g, grid.centres().reshape(-1, 3)).reshape(grid.shape)
    np.testing.assert_array_equal(body.voxelise(g, grid), ref)


def _ray_cast(rig, c, geometry, rows, cols, near, far, step=0.002):
    """Oracle silhouette of camera c at pixel centres (rows, cols): does the ray hit a
    point `body.inside` the geometry, sampled every `step` m between depths near, far."""
    K, R, t = (np.asarray(a, np.float64) for a in (rig.K[c], rig.R[c], rig.t[c]))
    pix = np.stack([cols, rows, np.ones_like(cols)], -1).reshape(-1, 3).astype(np.float64)
    d = pix @ np.linalg.inv(K).T @ R
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    s = np.arange(near, far, step)
    hit = np.zeros(len(d), bool)
    for i in range(0, len(d), 400):
        p = -R.T @ t + d[i:i + 400, None] * s[None, :, None]
        hit[i:i + 400] = body.inside(geometry, p.reshape(-1, 3)).reshape(p.shape[:2]).any(1)
    return hit.reshape(rows.shape)


def test_frustum_cut_by_the_floor_matches_ray_casting():
    # A skirt's frustum tilted into the floor: a third of it lies below z = 0.
    g = _geometry(frusta=[[0, 0, 0.25, 0.6, 0.1, -0.05, 0.15, 0.35]])
    rig = studio_rig(8)
    sil = render.silhouettes(rig, g)[0]
    for c in (0, 3, 6):
        rows, cols = np.nonzero(sil[c])
        rows, cols = np.mgrid[rows.min() - 30:rows.max() + 30, cols.min() - 30:cols.max() + 30]
        depth = np.linalg.norm(rig.centres[c] - np.array([0.3, 0.0, 0.1]))
        hit = _ray_cast(rig, c, g, rows, cols, depth - 1.0, depth + 1.0).astype(np.uint8)
        got = sil[c][rows, cols]
        kernel = np.ones((3, 3), np.uint8)
        assert got[cv2.erode(hit, kernel) > 0].all(), "pixels inside the cut solid are missing"
        assert not got[cv2.dilate(hit, kernel) == 0].any(), "pixels outside it are set"
        assert hit.sum() > 1000


@pytest.fixture(scope="module")
def skirted_frame():
    pose = mocap.resample(mocap.load_clip("dance_a"), 12, phase=0.4)
    skel = skeleton.make_skeleton(1.65)
    P, R = map(np.asarray, skeleton.forward_kinematics(skel, pose))
    P = P - P[:, :1] * np.array([1, 1, 0])   # centre the root over the origin
    g = body.body_geometry(skel, body.BodyShape(), P, R)
    return g._replace(frusta=body.skirt_frusta(skel, body.BodyShape(), body.Skirt(), P, R))


def test_skirt_contains_the_legs_it_covers(skirted_frame):
    rng = np.random.default_rng(0)
    g = skirted_frame
    for t in range(g.n_frames):
        legs = g.capsules[t, :4]
        a, b, r = legs[:, None, :3], legs[:, None, 3:6], legs[:, None, 6:]
        h = rng.uniform(size=(4, 500, 1))
        d = rng.normal(size=(4, 500, 3))
        d *= rng.uniform(size=(4, 500, 1)) ** (1 / 3) * r / np.linalg.norm(d, axis=-1,
                                                                           keepdims=True)
        pts = (a + h * (b - a) + d).reshape(-1, 3)
        c0, c1 = g.frusta[t, 0, :3], g.frusta[t, 0, 3:6]
        axis = (c1 - c0) / np.linalg.norm(c1 - c0)
        s = (pts - c0) @ axis
        between = (s >= 0) & (s <= np.linalg.norm(c1 - c0))
        assert between.sum() > 100
        assert body._inside_kind("frusta", g.frusta[t, 0], pts[between]).all()


@pytest.mark.parametrize("clothing,more", [("tight", 1.15), ("loose", 1.08)])
def test_visual_hull_contains_refined_volume(skirted_frame, clothing, more):
    g = skirted_frame.frame(6)
    if clothing == "tight":
        g = g._replace(frusta=g.frusta[:, :0])
    grid = Grid((-1.0, -1.0, 0.0), 0.02, (100, 100, 100))
    refined = body.voxelise(g, grid)
    rig = studio_rig(8)
    sil = render.silhouettes(rig, g)[0]
    hull8 = np.asarray(visual_hull(rig, grid, sil))
    hull4 = np.asarray(visual_hull(rig.subset(FOUR_OF_EIGHT), grid, sil[list(FOUR_OF_EIGHT)]))
    assert (hull8 & refined).sum() >= 0.98 * refined.sum()
    assert (hull4 & refined).sum() >= 0.98 * refined.sum()
    assert hull4.sum() > more * hull8.sum()
