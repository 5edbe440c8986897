import jax.numpy as jnp
import numpy as np
import pytest

from jaxvh import analytic, cameras, carve


@pytest.mark.parametrize("shape", [analytic.SPHERE, analytic.BOX, analytic.TWO_SPHERES],
                         ids=["sphere", "box", "two_spheres"])
def test_hull_contains_analytic_shape_and_shrinks_with_cameras(shape, rig, grid):
    sil = analytic.silhouettes(rig, shape)
    centres = grid.centres()
    depth = analytic.distance_inside(centres, shape)
    hulls = {}
    for n in (2, 4, 8):
        idx = list(range(0, 8, 8 // n))
        hulls[n] = carve.visual_hull(rig.subset(idx), grid, sil[idx])
        # Up to the voxel: every voxel centre deeper than one voxel is kept.
        assert hulls[n][depth > grid.voxel_size].all()
    # Adding cameras only carves: the 8-camera hull lies inside the 4- and 2-camera ones.
    assert not (hulls[8] & ~hulls[4]).any() and not (hulls[4] & ~hulls[2]).any()
    vol = {n: h.sum() for n, h in hulls.items()}
    assert vol[8] < vol[4] < vol[2]
    true_vol = analytic.inside(centres, shape).sum()
    assert true_vol <= vol[8] < 1.6 * true_vol


@pytest.mark.parametrize("outside", ["carve", "keep"])
@pytest.mark.parametrize("shape", [analytic.SPHERE, analytic.TWO_SPHERES], ids=["sphere", "two"])
def test_coarse_to_fine_equals_dense_carving(shape, outside, rig, grid, rng):
    # Distorted cameras and a grid that pokes out of the images exercise the margins.
    dist = np.tile([[0.05, -0.02, 0.001, -0.001, 0.003]], (rig.n_cameras, 1))
    rig = cameras.make_rig(np.asarray(rig.K), np.asarray(rig.R), np.asarray(rig.t), dist,
                           width=rig.width, height=rig.height)
    grid = carve.Grid((-0.96, -0.96, 0.0), 0.02, (96, 96, 96))
    sil = analytic.silhouettes(rig, shape)
    sil ^= rng.random(sil.shape) < 0.002        # salt-and-pepper noise, holes and specks
    dense = carve.dense_visual_hull(rig, grid, sil, outside=outside)
    fast = carve.visual_hull(rig, grid, sil, outside=outside)
    assert dense.sum() > 1000
    np.testing.assert_array_equal(fast, dense)


def test_surface_and_median_match_dense_numpy(rig, grid):
    sil = analytic.silhouettes(rig, analytic.TWO_SPHERES)
    p = carve.plan(rig, grid)
    hull = carve.carve(p, jnp.asarray(sil))
    dense = np.asarray(carve.to_dense(p, hull))
    surf = np.asarray(carve.surface(p, hull))
    vox = np.asarray(carve.slot_voxels(p, hull.slot_cell)).reshape(-1, 3)
    listed = np.zeros(grid.shape, bool)
    keep = surf.reshape(-1)
    listed[tuple(vox[keep].T)] = True
    np.testing.assert_array_equal(listed, carve.dense_surface(dense))
    med = np.median(grid.centres()[dense][:, :2], axis=0)
    np.testing.assert_allclose(np.asarray(carve.occupied_median_xy(p, hull)), med,
                               atol=grid.voxel_size / 2 + 1e-6)


@pytest.mark.parametrize("block", [pytest.param(2, marks=pytest.mark.slow), 3,
                                   pytest.param(5, marks=pytest.mark.slow)])
def test_bit_packed_surface_for_other_blocks(block, rig):
    grid = carve.Grid((-0.6, -0.6, 0.3), 0.02, (60, 60, 60))
    sil = analytic.silhouettes(rig, analytic.TWO_SPHERES)
    p = carve.plan(rig, grid, block=block, max_partial=24000, max_boundary=12000)
    hull = carve.carve(p, jnp.asarray(sil))
    carve.check_overflow(p, hull)
    surf = np.asarray(carve.surface(p, hull)).reshape(-1)
    vox = np.asarray(carve.slot_voxels(p, hull.slot_cell)).reshape(-1, 3)
    listed = np.zeros(grid.shape, bool)
    listed[tuple(vox[surf].T)] = True
    expected = carve.dense_surface(np.asarray(carve.to_dense(p, hull)))
    assert expected.sum() > 1000
    np.testing.assert_array_equal(listed, expected)


def test_block_too_large_for_the_packed_surface_is_rejected(rig):
    with pytest.raises(ValueError, match="block 6"):
        carve.plan(rig, carve.Grid((-0.6, -0.6, 0.3), 0.02, (60, 60, 60)), block=6)


def test_hull_touching_the_grid_border_has_surface_there(rig):
    grid = carve.Grid((-0.2, -0.2, 0.6), 0.02, (20, 20, 20))   # inside the sphere
    sil = analytic.silhouettes(rig, [("sphere", (0, 0, 0.8), 0.6)])
    p = carve.plan(rig, grid)
    hull = carve.carve(p, jnp.asarray(sil))
    assert int(carve.surface(p, hull).sum()) == carve.dense_surface(np.ones(grid.shape, bool)).sum()


def test_empty_silhouettes_give_empty_hull(rig, grid):
    sil = np.zeros((rig.n_cameras, rig.height, rig.width), bool)
    assert not carve.visual_hull(rig, grid, sil).any()


def test_overflow_is_reported_not_truncated(rig, grid):
    sil = analytic.silhouettes(rig, analytic.SPHERE)
    with pytest.raises(RuntimeError, match="max_partial"):
        carve.visual_hull(rig, grid, sil, max_partial=16)


def test_hull_from_few_cameras_on_a_fine_grid_sizes_its_lists(rig):
    # Two cameras and 2-voxel cells: the hull needs more cells than plan()'s defaults.
    two = rig.subset([0, 2])
    grid = carve.Grid((-0.64, -0.64, 0.26), 0.01, (128, 128, 128))
    sil = analytic.silhouettes(two, analytic.SPHERE)
    assert bool(carve.carve(carve.plan(two, grid, block=2), jnp.asarray(sil)).overflow)
    np.testing.assert_array_equal(carve.visual_hull(two, grid, sil, block=2),
                                  carve.dense_visual_hull(two, grid, sil))


def test_bad_silhouettes_are_rejected(rig, grid):
    good = np.zeros((rig.n_cameras, rig.height, rig.width), bool)
    with pytest.raises(TypeError, match="bool"):
        carve.visual_hull(rig, grid, good.astype(np.uint8))
    with pytest.raises(ValueError, match="8 cameras"):
        carve.visual_hull(rig, grid, good[:4])
    with pytest.raises(ValueError, match="320x240"):
        carve.visual_hull(rig, grid, good[:, :100])


def test_grid_no_camera_sees_is_rejected(rig):
    far = carve.Grid((50.0, 50.0, 0.0), 0.02, (8, 8, 8))
    with pytest.raises(ValueError, match="does not see the voxel grid"):
        carve.plan(rig, far)
    behind = carve.Grid((-0.1, -0.1, 10.0), 0.02, (8, 8, 8))
    with pytest.raises(ValueError, match="does not see the voxel grid"):
        carve.plan(rig, behind)


def test_bad_grid_is_rejected():
    with pytest.raises(ValueError, match="voxel_size"):
        carve.Grid((0, 0, 0), -1.0, (4, 4, 4))
    with pytest.raises(ValueError, match="block 4 must divide"):
        carve.plan(cameras.studio_rig(2), carve.Grid((-0.5, -0.5, 0), 0.02, (50, 50, 50)))


def test_torch_silhouettes_arrive_through_dlpack(rig, grid):
    torch = pytest.importorskip("torch")
    sil = analytic.silhouettes(rig, analytic.SPHERE)
    from_torch = carve.visual_hull(rig, grid, torch.from_numpy(sil))
    np.testing.assert_array_equal(from_torch, carve.visual_hull(rig, grid, sil))
    with pytest.raises(TypeError, match="bool"):
        carve.visual_hull(rig, grid, torch.from_numpy(sil.astype(np.uint8)))


def test_lists_sized_from_sample_frames_hold_a_large_hull(rig, grid):
    """A hull that overflows small lists fits once the plan is sized from it, or grown
    for it (`dense_hull`); the result then equals dense carving (the oracle)."""
    sil = analytic.silhouettes(rig, analytic.TWO_SPHERES + analytic.BOX)
    small = carve.plan(rig, grid, max_partial=64, max_boundary=64, max_coarse=64, max_tests=64)
    with pytest.raises(RuntimeError, match="max_partial"):
        carve.check_overflow(small, carve.carve(small, jnp.asarray(sil)))
    sized = carve.sized_for(small, [sil])
    assert sized.max_partial > 64 and sized.max_partial % 256 == 0
    hull = carve.carve(sized, jnp.asarray(sil))
    carve.check_overflow(sized, hull)
    dense = carve.dense_visual_hull(rig, grid, sil)
    np.testing.assert_array_equal(np.asarray(carve.to_dense(sized, hull)), dense)
    # dense_hull with the small plan grows its lists for the frame, or raises if told not to.
    np.testing.assert_array_equal(carve.dense_hull(small, sil), dense)
    with pytest.raises(RuntimeError, match="max_partial"):
        carve.dense_hull(small, sil, grow=False)
