import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from jaxvh import analytic, carve
from jaxvh import descriptor as D

CFG = D.DescriptorConfig()
H = 1.7


def _cloud(rng, n=4000):
    z = rng.uniform(0.0, 1.2 * H, n)
    a = rng.uniform(0, 2 * np.pi, n)
    r = rng.uniform(0.05, 0.55 * H, n)
    axis = np.array([0.1, -0.2])
    pts = np.stack([axis[0] + r * np.cos(a), axis[1] + r * np.sin(a), z], -1)
    return jnp.asarray(pts, jnp.float32), jnp.ones(n, jnp.float32), jnp.asarray(axis, jnp.float32)


def test_cylinder_shell_has_its_radius_and_uniform_counts(rng):
    r0, n = 0.3, 20000
    a = rng.uniform(0, 2 * np.pi, n)
    z = rng.uniform(0, CFG.height_factor * H, n)
    pts = np.stack([r0 * np.cos(a), r0 * np.sin(a), z], -1)
    d = np.asarray(D.descriptor(jnp.asarray(pts), jnp.ones(n), jnp.zeros(2), H))
    counts, radii = d[:CFG.n_bins], d[CFG.n_bins:]
    np.testing.assert_allclose(radii, r0 / H, rtol=1e-5)
    np.testing.assert_allclose(counts.sum(), 1.0, rtol=1e-6)
    np.testing.assert_allclose(counts, 1 / CFG.n_bins, atol=4 * np.sqrt(1 / CFG.n_bins / n))


def test_bin_index_layout_matches_docstring():
    # One voxel at height bin 3, azimuth bin 5 (centre of the bin), radius 0.2 m.
    hb, ab = 3, 5
    z = (hb + 0.5) / CFG.n_height * CFG.height_factor * H
    phi = (ab + 0.5) * 2 * np.pi / CFG.n_azimuth
    pt = jnp.asarray([[0.2 * np.cos(phi), 0.2 * np.sin(phi), z]])
    d = np.asarray(D.descriptor(pt, jnp.ones(1), jnp.zeros(2), H))
    assert d[hb * 16 + ab] == 1.0 and np.count_nonzero(d[:80]) == 1
    np.testing.assert_allclose(d[80 + hb * 16 + ab], 0.2 / H, rtol=1e-5)


def test_points_outside_the_cylinder_are_left_out():
    pts = jnp.asarray([[0.7 * H, 0, 0.5], [0, 0, 1.3 * H], [0, 0, -0.01], [0.1, 0, 0.5]])
    d = np.asarray(D.descriptor(pts, jnp.ones(4), jnp.zeros(2), H))
    assert np.count_nonzero(d[:80]) == 1 and d[:80].sum() == 1.0


@pytest.mark.parametrize("soft", [False, True])
def test_rotation_by_whole_bins_is_cyclic_shift(soft, rng):
    pts, w, axis = _cloud(rng)
    base = D.descriptor(pts, w, axis, H, 0.3, soft=soft)
    for k in (1, 3, -2):
        rotated = D.descriptor(pts, w, axis, H, 0.3 + k * 2 * np.pi / CFG.n_azimuth, soft=soft)
        np.testing.assert_allclose(rotated, D.rotate_bins(base, k), atol=2e-3)


def test_fine_histogram_shifts_equal_direct_descriptors(rng):
    pts, w, axis = _cloud(rng)
    s = 4
    steps = jnp.arange(0, CFG.n_azimuth * s, 3)
    thetas = steps * 2 * np.pi / (CFG.n_azimuth * s)
    count, rsum = D.fine_histogram(pts, w, axis, H, s)
    fast = D.shifted_descriptors(count, rsum, steps)
    direct = D.descriptors(pts, w, axis, H, thetas)
    np.testing.assert_allclose(fast, direct, atol=2e-3)


def test_soft_descriptor_gradients_match_finite_differences(rng):
    with jax.enable_x64(True):
        pts, w, axis = (jnp.asarray(a, jnp.float64) for a in _cloud(rng, 300))
        f = lambda th, p: D.descriptor(p, w, axis, H, th, soft=True)
        check_grads(f, (jnp.float64(0.37), pts), order=1, modes=("rev",), eps=1e-6)


def test_hull_descriptor_of_cylinder_recovers_its_radius(rig, grid):
    # A vertical cylinder of radius 0.25 m, made of silhouettes of stacked spheres'
    # bounding prism: use a box-free analytic cylinder via dense rays.
    r0, cx, cy = 0.25, 0.05, -0.03
    origin, dirs = analytic.pixel_rays(rig)
    o, d = origin[..., :2] - [cx, cy], dirs[..., :2]
    a = np.sum(d * d, -1)
    b = np.sum(o * d, -1)
    c = np.sum(o * o, -1) - r0 ** 2
    disc = b * b - a * c
    t0 = (-b - np.sqrt(np.maximum(disc, 0))) / np.maximum(a, 1e-12)
    t1 = (-b + np.sqrt(np.maximum(disc, 0))) / np.maximum(a, 1e-12)
    z0, z1 = origin[..., 2] + t0 * dirs[..., 2], origin[..., 2] + t1 * dirs[..., 2]
    lo, hi = np.minimum(z0, z1), np.maximum(z0, z1)
    hit = (disc >= 0) & (hi > 0.4) & (lo < 1.2)
    sil = hit.reshape(rig.n_cameras, rig.height, rig.width)
    p = carve.plan(rig, grid)
    desc, _hull, axis = jax.jit(D.hull_descriptors, static_argnums=())(
        p, jnp.asarray(sil), jnp.float32(H), jnp.zeros(1))
    np.testing.assert_allclose(np.asarray(axis), [cx, cy], atol=grid.voxel_size)
    counts, radii = np.asarray(desc[0, :80]).reshape(5, 16), np.asarray(desc[0, 80:]).reshape(5, 16)
    # Height bins 1..2 (0.42..1.25 m) lie inside the cylinder's span 0.4..1.2 m mostly.
    mid = radii[1]
    assert np.all(counts[1] > 0)
    np.testing.assert_allclose(mid * H, r0, atol=1.5 * grid.voxel_size)


def test_hull_descriptors_equal_descriptor_of_dense_hull_surface(rig, grid):
    """Oracle: dense carving of every voxel, its numpy 6-neighbour surface, the median axis."""
    shape = analytic.body_scene(skirt=True, height=1.2)
    sil = analytic.silhouettes(rig, shape)
    dense = carve.dense_visual_hull(rig, grid, sil)
    centres = grid.centres()
    pts = centres[carve.dense_surface(dense)]
    occ = centres[dense]
    axis = np.array([np.sort(occ[:, k])[(len(occ) - 1) // 2] for k in range(2)])
    # The hull's voxel centres are the grid's (float32), so voxels on bin edges (at 0, 45,
    # 90 deg) fall on the same side as in the oracle.
    thetas = jnp.asarray([0.0, 0.013, 0.7, -2.0])
    expected = D.descriptors(jnp.asarray(pts), jnp.ones(len(pts)), jnp.asarray(axis), H, thetas)
    p = carve.plan(rig, grid)
    got, _, got_axis = jax.jit(D.hull_descriptors)(p, jnp.asarray(sil), jnp.float32(H), thetas)
    np.testing.assert_allclose(np.asarray(got_axis), axis, atol=1e-5)
    np.testing.assert_allclose(np.asarray(got), np.asarray(expected), atol=1e-5)
    # The tracker's path, one fine histogram.
    hull = carve.carve(p, jnp.asarray(sil))
    count, rsum = D.hull_fine_histogram(p, hull, jnp.asarray(axis, jnp.float32), H, 4)
    ref_count, ref_rsum = D.fine_histogram(jnp.asarray(pts, jnp.float32), jnp.ones(len(pts)),
                                           jnp.asarray(axis, jnp.float32), H, 4)
    assert float(count.sum()) > 100
    np.testing.assert_array_equal(np.asarray(count), np.asarray(ref_count))
    np.testing.assert_allclose(np.asarray(rsum), np.asarray(ref_rsum), rtol=1e-5, atol=1e-6)
