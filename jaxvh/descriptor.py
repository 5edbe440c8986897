"""The cylindrical volume descriptor of the paper's Section 4.

A cylinder of height `height_factor * H` and radius `radius_factor * H` (H the
subject's body height, metres) stands on the floor (z = `floor`) around the
reference axis, the vertical line through the median (x, y) of the occupied
voxels. It is cut into `n_height` x `n_azimuth` bins (height from the floor up;
azimuth counter-clockwise from +x, seen from above). Per bin:

- count: the number of surface voxels in the bin divided by the number of
  surface voxels in the whole cylinder (the counts sum to 1; all zero if none);
- radius: their mean distance from the axis divided by H (0 for an empty bin).

The vector is `concat(count.ravel(), radius.ravel())`, each (n_height,
n_azimuth) flattened height-major: index `h * n_azimuth + a` for counts and
`n_height * n_azimuth + h * n_azimuth + a` for radii (5 x 16 x 2 = 160 values).
Surface voxels outside the cylinder are left out, not clipped into it.

Orientation: `theta` (radians) rotates the volume counter-clockwise about the
axis before binning, so `theta = 2 pi / n_azimuth` moves bin a's content to bin
a + 1 (a cyclic shift). With `soft=True` each voxel spreads over the two nearest
bin centres in height and in azimuth (linear weights), which makes the
descriptor piecewise-differentiable in voxel positions and theta; membership of
the cylinder stays a hard cut.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxvh import carve


class DescriptorConfig(NamedTuple):
    """Bin layout; the defaults are the paper's (160-D)."""

    n_height: int = 5
    n_azimuth: int = 16
    height_factor: float = 1.23
    radius_factor: float = 0.6
    floor: float = 0.0

    @property
    def n_bins(self) -> int:
        return self.n_height * self.n_azimuth

    @property
    def dim(self) -> int:
        return 2 * self.n_bins


def fast_atan2(y, x):
    """Elementwise atan2 (radians) to within 1e-5 rad by a polynomial.

    XLA's CPU atan2 is not vectorised and dominated the descriptor's time.
    """
    ax, ay = jnp.abs(x), jnp.abs(y)
    a = jnp.minimum(ax, ay) / jnp.maximum(jnp.maximum(ax, ay), 1e-30)
    s = a * a
    # Abramowitz and Stegun 4.4.49 (error <= 1e-5 on [0, 1]).
    r = a * (0.9998660 + s * (-0.3302995 + s * (0.1801410 + s * (-0.0851330 + s * 0.0208351))))
    r = jnp.where(ay > ax, jnp.pi / 2 - r, r)
    r = jnp.where(x < 0, jnp.pi - r, r)
    return jnp.where(y < 0, -r, r)


def _columns(points):
    """(M, 3) m -> points as columns of one (`_polar`): x (M,), y (M,), z (M, 1)."""
    return points[:, 0], points[:, 1], points[:, 2:]


def _polar(columns, axis_xy, body_height, config: DescriptorConfig):
    """Points in vertical columns: x, y (...,) m and levels z (..., L) m ->
    per column azimuth (rad), radius / H and inside the radius, (...,); per level
    the height coordinate in bins and inside the height, (..., L)."""
    x, y, z = columns
    dx, dy = x - axis_xy[0], y - axis_xy[1]
    r = jnp.sqrt(dx * dx + dy * dy + 1e-12)  # written out: XLA's CPU reduces tiny axes slowly
    top = config.height_factor * body_height
    dz = z - config.floor
    return (fast_atan2(dy, dx), r / body_height, r < config.radius_factor * body_height,
            dz / top * config.n_height, (dz >= 0) & (dz < top))


def _normalise(count, radius_sum):
    """Raw per-bin sums -> the descriptor vector (see the module docstring)."""
    total = jnp.sum(count)
    frac = jnp.where(total > 0, count / jnp.maximum(total, 1e-12), 0.0)
    mean_r = jnp.where(count > 0, radius_sum / jnp.maximum(count, 1e-12), 0.0)
    return jnp.concatenate([frac, mean_r])


def _column_sums(columns, weights, axis_xy, body_height, config: DescriptorConfig,
                 n_az: int, azimuth_bin):
    """Per-bin sums of weights and of weight * radius / H over points in vertical
    columns (`_polar`), weights (..., L); azimuth_bin(phi) -> int32 bin in [0, n_az).
    Returns 2 x (n_height * n_az,), height-major.

    Polar coordinates are computed once per column and a column's weights summed per
    height bin before one scatter per column (on XLA's CPU both are costly per element).
    """
    phi, rn, in_r, hc, in_z = _polar(columns, axis_xy, body_height, config)
    nh = config.n_height
    h = jnp.clip(jnp.floor(hc), 0, nh - 1).astype(jnp.int32)
    w = jnp.where(in_z, weights, 0).astype(hc.dtype)
    per_h = jnp.stack([sum(jnp.where(h[..., l] == k, w[..., l], 0) for l in range(w.shape[-1]))
                       for k in range(nh)], -1)
    per_h = jnp.where(in_r[..., None], per_h, 0)
    a = jnp.broadcast_to(azimuth_bin(phi), per_h.shape[:-1]).reshape(-1)
    sums = jnp.zeros((n_az, 2 * nh), hc.dtype).at[a].add(
        jnp.concatenate([per_h, per_h * rn[..., None]], -1).reshape(-1, 2 * nh))
    return sums[:, :nh].T.reshape(-1), sums[:, nh:].T.reshape(-1)


def _bin_sums(columns, weights, axis_xy, body_height, theta, config: DescriptorConfig):
    """`bin_sums` (hard) of points in columns (`_polar`), weights (..., L)."""
    na = config.n_azimuth
    return _column_sums(columns, weights, axis_xy, body_height, config, na, lambda phi: (
        jnp.floor((phi + theta) * (na / (2 * jnp.pi))).astype(jnp.int32) % na))


def bin_sums(points, weights, axis_xy, body_height, theta=0.0, *,
             config: DescriptorConfig = DescriptorConfig(), soft: bool = False):
    """Per-bin sums of weights and of weight * radius / H: (M, 3), (M,) -> 2 x (n_bins,)."""
    if not soft:
        return _bin_sums(_columns(points), weights[:, None], axis_xy, body_height, theta,
                         config)
    phi, rn, in_r, hc, in_z = _polar(_columns(points), axis_xy, body_height, config)
    hc = hc[:, 0]
    w = jnp.where(in_r & in_z[:, 0], weights, 0).astype(hc.dtype)
    nh, na = config.n_height, config.n_azimuth
    ac = (phi + theta) * (na / (2 * jnp.pi))   # azimuth in bins, not yet wrapped
    count = jnp.zeros(nh * na, hc.dtype)
    rsum = jnp.zeros(nh * na, hc.dtype)
    hu, au = hc - 0.5, ac - 0.5
    h0, a0 = jnp.floor(hu), jnp.floor(au)
    fh, fa = hu - h0, au - a0
    for hi, wh in [(h0, 1 - fh), (h0 + 1, fh)]:
        for ai, wa in [(a0, 1 - fa), (a0 + 1, fa)]:
            b = jnp.clip(hi, 0, nh - 1).astype(jnp.int32) * na + ai.astype(jnp.int32) % na
            ww = w * wh * wa
            count = count.at[b].add(ww)
            rsum = rsum.at[b].add(ww * rn)
    return count, rsum


def descriptor(points, weights, axis_xy, body_height, theta=0.0, *,
               config: DescriptorConfig = DescriptorConfig(), soft: bool = False):
    """Descriptor of surface voxels: (M, 3) m, (M,) weights -> (2 * n_bins,).

    weights: 1 for a surface voxel, 0 for a padding slot (any non-negative
    weight works); axis_xy: (2,) m; body_height: () m; theta: () rad.
    """
    return _normalise(*bin_sums(points, weights, axis_xy, body_height, theta,
                                config=config, soft=soft))


def descriptors(points, weights, axis_xy, body_height, thetas, *,
                config: DescriptorConfig = DescriptorConfig(), soft: bool = False):
    """Descriptors for a batch of orientations: (T,) rad -> (T, 2 * n_bins)."""
    return jax.vmap(lambda th: descriptor(points, weights, axis_xy, body_height, th,
                                          config=config, soft=soft))(thetas)


def _fine_sums(columns, weights, axis_xy, body_height, subdivisions: int,
               config: DescriptorConfig):
    """`fine_histogram` of points in columns (`_polar`), weights (..., L)."""
    nh, ns = config.n_height, config.n_azimuth * subdivisions
    count, rsum = _column_sums(columns, weights, axis_xy, body_height, config, ns, lambda phi: (
        jnp.clip(jnp.floor(jnp.mod(phi, 2 * jnp.pi) / (2 * jnp.pi) * ns), 0, ns - 1)
        .astype(jnp.int32)))
    return count.reshape(nh, ns), rsum.reshape(nh, ns)


def fine_histogram(points, weights, axis_xy, body_height, subdivisions: int, *,
                   config: DescriptorConfig = DescriptorConfig()):
    """Per-bin sums on azimuth sub-bins: -> count, radius sum, each (n_height, n_azimuth * s)."""
    return _fine_sums(_columns(points), weights[:, None], axis_xy, body_height, subdivisions,
                      config)


def shifted_descriptors(count, radius_sum, steps, *,
                        config: DescriptorConfig = DescriptorConfig()):
    """Descriptors at theta = steps * 2 pi / (n_azimuth * s) from a fine histogram.

    count, radius_sum: (n_height, n_azimuth * s) from `fine_histogram`; steps: (T,)
    int. Equals `descriptors` at those angles exactly (hard binning), at the cost
    of one histogram for all T orientations instead of T. Returns (T, 2 * n_bins).
    """
    nh, na = config.n_height, config.n_azimuth
    s = count.shape[1] // na

    def at(k):
        c = jnp.roll(count, k, axis=1).reshape(nh, na, s).sum(-1)
        r = jnp.roll(radius_sum, k, axis=1).reshape(nh, na, s).sum(-1)
        return _normalise(c.ravel(), r.ravel())

    return jax.vmap(at)(steps)


def surface_points(p: carve.CarvePlan, hull: carve.SparseHull):
    """The hull's surface voxels as a fixed-size list: (M, 3) m centres, (M,) bool."""
    x, y, z = carve.slot_columns(p, hull.slot_cell)
    centres = jnp.stack(jnp.broadcast_arrays(x[..., None], y[..., None], z), -1)
    return centres.reshape(-1, 3), carve.surface(p, hull).reshape(-1)


SLOT_CHUNK = 256
"""Cell slots visited per iteration of `surface_sums` (256 x 64 voxels)."""


def surface_sums(p: carve.CarvePlan, hull: carve.SparseHull, sums_of, init):
    """Accumulate `sums_of(columns, weights)` over the hull's surface voxels,
    `SLOT_CHUNK` cell slots at a time and over the slots in use only; columns: the
    voxel centres of the slots' cells (`carve.slot_columns`, metres), weights: (K, b,
    b, b) 1 for a surface voxel, 0 otherwise.

    The fixed cell lists are sized for the largest hulls; a `lax.while_loop` over the
    used chunks makes the cost follow the hull, not the lists. `init` is the zero of
    the sums (a pytree). Not reverse-differentiable (a while loop): the soft
    descriptor goes through `surface_points` instead.
    """
    C = SLOT_CHUNK
    S = hull.slot_cell.shape[0]
    words = carve.packed_surface(p, hull)
    n_p = jnp.minimum(hull.n_partial, p.max_partial)
    n_b = jnp.minimum(hull.n_boundary, p.max_boundary)
    k_p, k_b = (n_p + C - 1) // C, (n_b + C - 1) // C

    def body(carry):
        k, acc = carry
        start = jnp.where(k < k_p, k * C, p.max_partial + (k - k_p) * C)
        slots = start + jnp.arange(C, dtype=jnp.int32)
        used = jnp.where(k < k_p, slots < n_p, slots < p.max_partial + n_b)
        slots = jnp.minimum(slots, S - 1)
        surf = carve.unpack(jnp.where(used[:, None], words[slots], 0), p.block)
        new = sums_of(carve.slot_columns(p, hull.slot_cell[slots]), surf)
        return k + 1, jax.tree.map(jnp.add, acc, new)

    return jax.lax.while_loop(lambda c: c[0] < k_p + k_b, body, (jnp.int32(0), init))[1]


def hull_fine_histogram(p: carve.CarvePlan, hull: carve.SparseHull, axis_xy, body_height,
                        subdivisions: int, *, config: DescriptorConfig = DescriptorConfig()):
    """`fine_histogram` of the hull's surface voxels, over the used cell slots only."""
    shape = (config.n_height, config.n_azimuth * subdivisions)
    zero = jnp.zeros(shape, jnp.float32)
    return surface_sums(p, hull, lambda cols, w: _fine_sums(
        cols, w, axis_xy, body_height, subdivisions, config), (zero, zero))


def hull_descriptors(p: carve.CarvePlan, silhouettes, body_height, thetas, *,
                     config: DescriptorConfig = DescriptorConfig(), soft: bool = False):
    """Silhouettes -> visual hull -> descriptors at each theta: (T,) rad -> (T, 2 n_bins).

    Also returns the SparseHull (its `overflow` flag says whether the fixed
    cell lists sufficed) and the reference axis (2,) m. Pure; jit it.
    """
    hull = carve.carve(p, silhouettes)
    axis = carve.occupied_median_xy(p, hull)
    if soft:   # differentiable in theta: every slot, no while loop
        pts, w = surface_points(p, hull)
        return descriptors(pts, w, axis, body_height, thetas, config=config, soft=True), hull, axis
    return surface_descriptors(p, hull, axis, body_height, thetas, config=config), hull, axis


def surface_descriptors(p: carve.CarvePlan, hull: carve.SparseHull, axis_xy, body_height,
                        thetas, *, config: DescriptorConfig = DescriptorConfig()):
    """`descriptors` (hard) of the hull's surface voxels, over the used cell slots only:
    (T,) rad -> (T, 2 n_bins)."""
    zero = jnp.zeros((thetas.shape[0], config.n_bins), jnp.float32)
    count, rsum = surface_sums(p, hull, lambda cols, w: jax.vmap(
        lambda th: _bin_sums(cols, w, axis_xy, body_height, th, config))(thetas), (zero, zero))
    return jax.vmap(_normalise)(count, rsum)


def rotate_bins(desc, k: int, config: DescriptorConfig = DescriptorConfig()):
    """Cyclic shift of a descriptor's azimuth bins by k bins (= rotation by k bins)."""
    halves = desc.reshape(2, config.n_height, config.n_azimuth)
    return jnp.roll(halves, k, axis=2).reshape(-1)
