"""Voxel grids and shape-from-silhouette carving (the visual hull), coarse to fine.

A voxel is occupied iff its centre projects inside the silhouette of every
camera. A centre that projects outside a camera's image (or lies behind it) is
carved away by default (`outside="carve"`, the textbook hull: the intersection
of the silhouette cones); `outside="keep"` lets such a camera abstain instead,
for rigs whose images do not cover the whole grid.

Speed comes from a coarse level: the grid is cut into cells of `block`^3 voxels;
the box spanned by a cell's voxel centres is projected into every camera once per
rig (`plan`) and a summed-area table of each silhouette tells per frame whether a
cell's image rectangle holds no silhouette pixel (cell empty), only silhouette
pixels (cell full), or both. Only the cells in the last, partial, case are carved
voxel by voxel, from a fixed-size list (static shapes); a list that overflows is
reported in `SparseHull.overflow` and raised by `visual_hull`, never truncated
silently.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxvh.cameras import Rig, project, project_camera

EMPTY, PARTIAL, FULL = 0, 1, 2
# A voxel centre may project up to this many pixels outside its cell's corner
# rectangle under lens distortion; the margin keeps the coarse test conservative.
RECT_MARGIN_PX = 1.0
# Without distortion a voxel centre projects inside its cell's corner rectangle
# up to float32 rounding.
RECT_MARGIN_PINHOLE_PX = 0.01
# Coarse tests count silhouette pixels in blocks of this many pixels squared.
PIXEL_BLOCK = 4
# The per-voxel pixel table of a plan is kept up to this size (bytes at one per
# voxel and camera).
PIXEL_TABLE_MAX_BYTES = 1 << 28
# A coarse cell is COARSE^3 cells.
COARSE = 2


@dataclasses.dataclass(frozen=True)
class Grid:
    """A regular voxel grid: `origin` is the corner (min x, y, z) in metres."""

    origin: tuple[float, float, float]
    voxel_size: float
    shape: tuple[int, int, int]

    def __post_init__(self):
        if len(self.origin) != 3 or not np.all(np.isfinite(self.origin)):
            raise ValueError(f"grid origin must be 3 finite numbers, got {self.origin}")
        if not (np.isfinite(self.voxel_size) and self.voxel_size > 0):
            raise ValueError(f"grid voxel_size must be positive, got {self.voxel_size}")
        if len(self.shape) != 3 or min(self.shape) < 1:
            raise ValueError(f"grid shape must be 3 positive ints, got {self.shape}")
        object.__setattr__(self, "origin", tuple(float(o) for o in self.origin))
        object.__setattr__(self, "shape", tuple(int(s) for s in self.shape))

    @property
    def n_voxels(self) -> int:
        return int(np.prod(self.shape))

    def centres(self) -> np.ndarray:
        """(nx, ny, nz, 3) voxel centres in metres."""
        axes = [o + (np.arange(n) + 0.5) * self.voxel_size
                for o, n in zip(self.origin, self.shape)]
        return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)

    def corners(self) -> np.ndarray:
        """(8, 3) corners of the grid's box in metres."""
        lo = np.asarray(self.origin)
        hi = lo + np.asarray(self.shape) * self.voxel_size
        return np.array([[(lo, hi)[i][0], (lo, hi)[j][1], (lo, hi)[k][2]]
                         for i in (0, 1) for j in (0, 1) for k in (0, 1)])


def studio_grid(voxel_size: float = 0.01, size=(2.0, 2.0, 2.0)) -> Grid:
    """The capture area: a box of `size` metres centred on the origin, on the floor."""
    shape = tuple(round(s / voxel_size) for s in size)
    return Grid((-size[0] / 2, -size[1] / 2, 0.0), voxel_size, shape)


class CarvePlan(eqx.Module):
    """Everything about a (rig, grid) pair that does not change between frames.

    tests: per camera and coarse cell (COARSE^3 cells), where to read the block
    summed-area table and the counts that mean empty / full; cell_tests: the same
    for every cell, grouped by coarse cell; children: (n_coarse_cells, COARSE^3)
    flat cell index of each coarse cell's cells (n_cells where the grid ends);
    axes: the voxel centre coordinates along x, y and z (float32, as
    `Grid.centres`); pixels: the pixel of every voxel centre in every camera
    (`_VoxelPixels`), or None to project voxels per frame. The grid, block and
    list sizes are static.
    """

    rig: Rig
    tests: _CellTests
    grid: Grid = eqx.field(static=True)
    block: int = eqx.field(static=True)
    max_partial: int = eqx.field(static=True)
    max_boundary: int = eqx.field(static=True)
    outside: str = eqx.field(static=True)
    cell_tests: _CellTests = None
    children: jax.Array = None
    axes: tuple = None
    max_coarse: int = eqx.field(static=True, default=0)
    max_tests: int = eqx.field(static=True, default=0)
    pixels: _VoxelPixels | None = None

    @property
    def cells_shape(self) -> tuple[int, int, int]:
        return tuple(s // self.block for s in self.grid.shape)

    @property
    def coarse_shape(self) -> tuple[int, int, int]:
        return tuple(-(-n // COARSE) for n in self.cells_shape)


class SparseHull(NamedTuple):
    """A visual hull in coarse-to-fine form.

    cell_state: (ncx, ncy, ncz) int8, EMPTY / PARTIAL / FULL per cell.
    slot_cell: (S,) int32 flat cell index of each listed cell (n_cells if unused);
      the first max_partial slots hold partial cells, the rest full cells that
      touch a non-full cell (they may hold surface voxels).
    slot_occupancy: (S, b, b, b) bool voxel occupancy of each listed cell.
    n_partial, n_boundary: () int32 how many cells needed a slot.
    overflow: () bool, True iff some list (cells, coarse cells, camera tests)
      needed a slot and got none.
    n_coarse, n_tests: () int32 how many coarse cells and (partial cell, camera)
      voxel tests needed a slot.
    """

    cell_state: jax.Array
    slot_cell: jax.Array
    slot_occupancy: jax.Array
    n_partial: jax.Array
    n_boundary: jax.Array
    overflow: jax.Array
    n_coarse: jax.Array = None
    n_tests: jax.Array = None


def _cell_boxes(grid: Grid, block: int, group: int = 1) -> np.ndarray:
    """(n_groups, 8, 3) corners of the box spanned by the voxel centres of each
    group of group^3 cells (a group is cut short where the grid ends)."""
    ncells = [s // block for s in grid.shape]
    lo, hi = [], []
    for a in range(3):
        first = np.arange(0, ncells[a], group)
        last = np.minimum(first + group, ncells[a]) * block - 1
        lo.append(grid.origin[a] + (first * block + 0.5) * grid.voxel_size)
        hi.append(grid.origin[a] + (last + 0.5) * grid.voxel_size)
    mesh = lambda ax: np.stack(np.meshgrid(*ax, indexing="ij"), -1).reshape(-1, 3)
    lo, hi = mesh(lo), mesh(hi)
    pick = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    return np.where(pick[None], hi[:, None], lo[:, None])


def check_grid_seen(rig: Rig, grid: Grid, samples: int = 9) -> None:
    """Raise ValueError if some camera sees no point of a samples^3 lattice over the grid."""
    lo = np.asarray(grid.origin)
    hi = lo + np.asarray(grid.shape) * grid.voxel_size
    axes = [np.linspace(lo[a], hi[a], samples) for a in range(3)]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    uv, z = (np.asarray(a) for a in project(rig, pts))
    seen = ((z > 0) & (uv[..., 0] >= -0.5) & (uv[..., 0] < rig.width - 0.5)
            & (uv[..., 1] >= -0.5) & (uv[..., 1] < rig.height - 0.5))
    for c in np.flatnonzero(~seen.any(axis=1)):
        raise ValueError(f"camera {int(c)} does not see the voxel grid (origin "
                         f"{grid.origin}, {grid.shape} voxels of {grid.voxel_size} m): "
                         f"it lies behind the camera or outside its "
                         f"{rig.width}x{rig.height} image")


def _children(cells_shape) -> np.ndarray:
    """(n_coarse_cells, COARSE^3) int32 flat cell indices (n_cells past the grid)."""
    g = COARSE
    ncc = [-(-n // g) for n in cells_shape]
    idx = np.full([n * g for n in ncc], np.prod(cells_shape), np.int64)
    idx[:cells_shape[0], :cells_shape[1], :cells_shape[2]] = np.arange(
        np.prod(cells_shape)).reshape(cells_shape)
    idx = idx.reshape(ncc[0], g, ncc[1], g, ncc[2], g).transpose(0, 2, 4, 1, 3, 5)
    return idx.reshape(-1, g ** 3).astype(np.int32)


def plan(rig: Rig, grid: Grid, *, block: int = 4, max_partial: int = 6144,
         max_boundary: int = 2048, outside: str = "carve", max_coarse: int | None = None,
         max_tests: int | None = None, pixel_table: bool | None = None) -> CarvePlan:
    """Precompute the cells' image rectangles for a static rig and grid.

    block: cell edge in voxels (must divide every grid dimension, at most 5);
    max_partial / max_boundary: fixed list sizes for partial cells and for full
    cells on the hull's boundary; max_coarse: list size for coarse cells
    (COARSE^3 cells) that are partial or touch a non-full one (default
    max_partial / 3); max_tests: list size for the (partial cell, camera) pairs
    whose voxels are looked up (default 8/3 max_partial); outside: "carve" or
    "keep" (module docstring); pixel_table: precompute the pixel of every voxel
    in every camera (one or two bytes per voxel and camera; the default, unless
    that exceeds PIXEL_TABLE_MAX_BYTES) instead of projecting voxels per frame.
    """
    if outside not in ("carve", "keep"):
        raise ValueError(f"outside must be 'carve' or 'keep', got {outside!r}")
    if block < 1 or any(s % block for s in grid.shape):
        raise ValueError(f"block {block} must divide the grid shape {grid.shape}")
    if block > 5:
        raise ValueError(f"block {block} is too large: a cell's y-z slab of block^2 "
                         "voxels must fit in 32 bits (`packed_surface`)")
    check_grid_seen(rig, grid)
    max_coarse = max(1, max_partial // 3) if max_coarse is None else max_coarse
    max_tests = max(rig.n_cameras, 8 * max_partial // 3) if max_tests is None else max_tests
    cells_shape = tuple(s // block for s in grid.shape)
    children = _children(cells_shape)
    keep = outside == "keep"

    @jax.jit
    def tests_of(r, corners):
        return _cell_tests(_cell_rects(r, corners), r.width, r.height, keep)

    coarse = tests_of(rig, jnp.asarray(_cell_boxes(grid, block, COARSE).reshape(-1, 3),
                                       jnp.float32))
    fine = tests_of(rig, jnp.asarray(_cell_boxes(grid, block).reshape(-1, 3), jnp.float32))
    # Per coarse cell, its cells' tests in one row: (n_coarse, COARSE^3, ...); cells
    # past the grid get tests that are never empty and never full.
    pad = lambda a, v: jnp.concatenate([a, jnp.full(a.shape[:-1] + (1,), v, a.dtype)], -1)
    ch = jnp.asarray(children)
    fine = _CellTests(jnp.moveaxis(pad(fine.corners, 0)[:, :, ch], (0, 1), (-1, -2)),
                      jnp.moveaxis(pad(fine.empty_at, -1.0)[:, ch], 0, -1),
                      jnp.moveaxis(pad(fine.full_at, 1.0)[:, ch], 0, -1))
    axes = tuple(jnp.asarray(o + (np.arange(n) + 0.5) * grid.voxel_size, jnp.float32)
                 for o, n in zip(grid.origin, grid.shape))
    if pixel_table is None:
        pixel_table = grid.n_voxels * rig.n_cameras <= PIXEL_TABLE_MAX_BYTES
    pixels = _voxel_pixels(rig, grid, block, axes) if pixel_table else None
    return CarvePlan(rig, coarse, grid, block, max_partial, max_boundary, outside,
                     fine, ch, axes, max_coarse, max_tests, pixels)


LIST_FIELDS = ("max_partial", "max_boundary", "max_coarse", "max_tests")
_NEEDS = ("n_partial", "n_boundary", "n_coarse", "n_tests")


def _probe(p: CarvePlan) -> CarvePlan:
    """The plan with lists large enough to measure what a frame needs: 4 x its own
    sizes, at least twice `plan`'s defaults, at most what the grid and rig allow."""
    n_cells = int(np.prod(p.cells_shape))
    caps = (n_cells, n_cells, max(1, n_cells // COARSE ** 3 + 1), n_cells * p.rig.n_cameras)
    defaults = (6144, 2048, 2048, 16384)      # plan()'s, the probe starts above them
    return dataclasses.replace(p, **{k: min(cap, max(4 * getattr(p, k), 2 * d))
                                     for k, cap, d in zip(LIST_FIELDS, caps, defaults)})


def sized_for(p: CarvePlan, frames, headroom: float = 1.5, granule: int = 256) -> CarvePlan:
    """The plan with its fixed lists sized for sample frames (an iterable of (C, H, W)
    bool silhouettes): `headroom` x the most any frame needs, rounded up to a multiple
    of `granule`, and never smaller than the plan's own sizes. The arrays are shared."""
    probe = _probe(p)
    need = np.zeros(len(_NEEDS), int)
    for sil in frames:
        hull = _carve_jit(probe, jnp.asarray(check_silhouettes(p.rig, sil)))
        check_overflow(probe, hull)
        need = np.maximum(need, [int(getattr(hull, k)) for k in _NEEDS])
    sizes = {k: max(getattr(p, k), int(np.ceil(headroom * n / granule)) * granule)
             for k, n in zip(LIST_FIELDS, need)}
    return dataclasses.replace(p, **sizes)


class _VoxelPixels(NamedTuple):
    """Per (cell, camera): base, the flat pixel index (camera offset included) of
    the top-left corner of the pixels its voxel centres fall on; per voxel: code,
    (row - base row) << shift | (col - base col), or `outside` where the centre is
    behind the camera or off the image. Computed with `_carve_points`' arithmetic."""

    base: jax.Array   # (n_cells * C,) int32
    code: jax.Array   # (n_cells * C, b^3) uint8 or uint16
    shift: int
    outside: int


def _voxel_pixels(rig: Rig, grid: Grid, block: int, axes) -> _VoxelPixels | None:
    """The pixel table of `CarvePlan.pixels`, or None where a cell's pixels span
    more than 254 rows or columns (then voxels are projected per frame)."""
    C, H, W = rig.n_cameras, rig.height, rig.width
    cells_shape = tuple(s // block for s in grid.shape)
    n_cells = int(np.prod(cells_shape))
    loc = np.stack(np.meshgrid(*[np.arange(block)] * 3, indexing="ij"), -1).reshape(-1, 3)

    @jax.jit
    def chunk(r, cell):
        ci = jnp.unravel_index(cell, cells_shape)
        pts = jnp.stack([ax[(c * block)[:, None] + loc[:, a]]
                         for a, (ax, c) in enumerate(zip(axes, ci))], -1).reshape(-1, 3)
        uv, z = project(r, pts)                                  # as _carve_points
        col = jnp.floor(uv[..., 0] + 0.5).astype(jnp.int32)
        row = jnp.floor(uv[..., 1] + 0.5).astype(jnp.int32)
        ok = (z > 0) & (col >= 0) & (col < W) & (row >= 0) & (row < H)
        col, row, ok = (jnp.moveaxis(a.reshape(C, -1, block ** 3), 0, 1) for a in (col, row, ok))
        big = jnp.int32(1 << 30)
        c0 = jnp.min(jnp.where(ok, col, big), -1, keepdims=True)
        r0 = jnp.min(jnp.where(ok, row, big), -1, keepdims=True)
        dc, dr = jnp.where(ok, col - c0, 0), jnp.where(ok, row - r0, 0)
        span = jnp.maximum(jnp.max(dc), jnp.max(dr))
        base = jnp.where(jnp.any(ok, -1), r0[..., 0] * W + c0[..., 0], 0)
        base = base + jnp.arange(C, dtype=jnp.int32) * (H * W)
        return base, dr, dc, ok, span

    step = max(1, (1 << 21) // (block ** 3 * C))
    parts = [chunk(rig, jnp.arange(s, min(s + step, n_cells), dtype=jnp.int32))
             for s in range(0, n_cells, step)]
    span = max(int(pt[4]) for pt in parts)
    if span > 254:
        return None
    shift, dtype = (4, np.uint8) if span <= 14 else (8, np.uint16)
    outside = (1 << (2 * shift)) - 1
    codes = [np.where(np.asarray(ok), (np.asarray(dr) << shift) | np.asarray(dc), outside)
             .astype(dtype) for _, dr, dc, ok, _ in parts]
    base = np.concatenate([np.asarray(pt[0]) for pt in parts]).reshape(-1)
    code = np.concatenate(codes).reshape(n_cells * C, block ** 3)
    return _VoxelPixels(jnp.asarray(base), jnp.asarray(code), shift, outside)


def _cell_rects(rig: Rig, corners):
    """(n_cells * 8, 3) box corners -> (C, n_cells, 4) int32 block ranges.

    Each cell's image rectangle (corners' bounding box plus a margin) as
    inclusive ranges of PIXEL_BLOCK-sized pixel blocks (col0, col1, row0, row1).
    """

    margin = RECT_MARGIN_PX if rig.distorted else RECT_MARGIN_PINHOLE_PX

    def one_camera(K, R, t, dist):
        uv, z = project_camera(K, R, t, dist, corners, rig.distorted)
        uv = uv.reshape(-1, 8, 2)
        behind = jnp.any(z.reshape(-1, 8) <= 1e-6, axis=1)
        lo = jnp.floor((uv.min(axis=1) - margin + 0.5) / PIXEL_BLOCK)
        hi = jnp.floor((uv.max(axis=1) + margin + 0.5) / PIXEL_BLOCK)
        # A cell partly behind the camera gets a rectangle larger than the image,
        # so that it is never classified as full or empty there.
        big = 1e6
        lo = jnp.where(behind[:, None], -big, jnp.clip(lo, -big, big))
        hi = jnp.where(behind[:, None], big, jnp.clip(hi, -big, big))
        return jnp.stack([lo[:, 0], hi[:, 0], lo[:, 1], hi[:, 1]], -1).astype(jnp.int32)

    return jax.vmap(one_camera)(rig.K, rig.R, rig.t, rig.dist)


def _block_table(silhouettes):
    """(C, H, W) bool -> (C, Hb + 1, Wb + 1) float32 summed-area table of the
    silhouette pixel counts of PIXEL_BLOCK x PIXEL_BLOCK blocks (zero first row/col).

    Block counts are sums of strided slices (XLA's CPU reduces small inner axes
    slowly) and the prefix sums a loop over rows and small matmuls along them
    (both faster there than cumsum);
    float32 keeps the table exact below 2^24 pixels.
    """
    _C, H, W = silhouettes.shape
    B = PIXEL_BLOCK
    hb, wb = -(-H // B), -(-W // B)
    s = silhouettes
    if (hb * B, wb * B) != (H, W):
        s = jnp.pad(s, ((0, 0), (0, hb * B - H), (0, wb * B - W)))
    counts = sum(s[:, i::B, j::B].astype(jnp.float32) for i in range(B) for j in range(B))
    table = _prefix_sum_mm(_prefix_sum(counts, 1), 2)
    return jnp.pad(table, ((0, 0), (1, 0), (1, 0)))


def _prefix_sum(x, axis):
    """Inclusive prefix sum along `axis` as a scan over that axis."""
    def step(carry, row):
        carry = carry + row
        return carry, carry

    xs = jnp.moveaxis(x, axis, 0)
    _, out = jax.lax.scan(step, jnp.zeros(xs.shape[1:], x.dtype), xs)
    return jnp.moveaxis(out, 0, axis)


def _prefix_sum_mm(x, axis, L: int = 16):
    """Inclusive prefix sum along `axis` as two small triangular matmuls (within
    blocks of L, then over the block totals); exact for float32 integer counts
    below 2^24."""
    n = x.shape[axis]
    nb = -(-n // L)
    x = jnp.moveaxis(x, axis, -1)
    lead = x.shape[:-1]
    x = jnp.pad(x, [(0, 0)] * len(lead) + [(0, nb * L - n)]).reshape(lead + (nb, L))
    within = jnp.einsum("...bi,ij->...bj", x, jnp.triu(jnp.ones((L, L), x.dtype)),
                        precision="highest")
    off = jnp.einsum("...i,ij->...j", within[..., -1],
                     jnp.triu(jnp.ones((nb, nb), x.dtype), 1), precision="highest")
    out = (within + off[..., None]).reshape(lead + (nb * L,))[..., :n]
    return jnp.moveaxis(out, -1, axis)


class _CellTests(NamedTuple):
    """Per (camera, cell): flat indices of the 4 table corners (+ + - -) and the
    silhouette pixel counts of the block rectangle at or below which the cell is
    empty in that camera, and at or above which it is full."""

    corners: jax.Array   # (4, C, n_cells) int32
    empty_at: jax.Array  # (C, n_cells) float32
    full_at: jax.Array   # (C, n_cells) float32


def _cell_tests(rects, width: int, height: int, keep: bool) -> _CellTests:
    """(C, n_cells, 4) block ranges -> the gathers and thresholds of the coarse test.

    keep: pixels beyond the image count as silhouette (outside="keep").
    """
    B = PIXEL_BLOCK
    hb, wb = -(-height // B), -(-width // B)
    c0, c1, r0, r1 = (rects[..., i] for i in range(4))
    cc0, cc1 = jnp.clip(c0, 0, wb), jnp.clip(c1 + 1, 0, wb)
    rr0, rr1 = jnp.clip(r0, 0, hb), jnp.clip(r1 + 1, 0, hb)
    cam = (jnp.arange(rects.shape[0], dtype=jnp.int32) * ((hb + 1) * (wb + 1)))[:, None]
    at = lambda r, c: cam + r * (wb + 1) + c
    area = ((c1 - c0 + 1) * B).astype(jnp.float32) * ((r1 - r0 + 1) * B)
    in_w = jnp.clip((c1 + 1) * B, 0, width) - jnp.clip(c0 * B, 0, width)
    in_h = jnp.clip((r1 + 1) * B, 0, height) - jnp.clip(r0 * B, 0, height)
    in_area = in_w.astype(jnp.float32) * in_h
    if keep:   # count + (area - in_area) == 0 / == area
        empty_at = jnp.where(in_area == area, 0.0, -1.0)
        full_at = in_area
    else:
        empty_at = jnp.zeros_like(area)
        full_at = area
    return _CellTests(jnp.stack([at(rr1, cc1), at(rr0, cc0), at(rr0, cc1), at(rr1, cc0)]),
                      empty_at, full_at)


def _compact(mask, size: int, fill: int):
    """Like jnp.nonzero(mask, size=size, fill_value=fill) for a 1-D mask, and the
    number of True entries; prefix sums as small matmuls (XLA's CPU cumsum is slow)."""
    n = mask.shape[0]
    L = 128
    rows = -(-n // L)
    x = jnp.pad(mask.astype(jnp.float32), (0, rows * L - n)).reshape(rows, L)
    tri = jnp.triu(jnp.ones((L, L), jnp.float32))
    within = x @ tri                              # exact: small integers in float32
    totals = within[:, -1]
    rows2 = -(-rows // L)
    t2 = jnp.pad(totals, (0, rows2 * L - rows)).reshape(rows2, L) @ tri
    off2 = jnp.cumsum(t2[:, -1]) - t2[:, -1]
    row_end = (t2 + off2[:, None]).reshape(-1)[:rows]
    csum = (within + (row_end - totals)[:, None]).reshape(-1)[:n].astype(jnp.int32)
    pos = jnp.where(mask, csum - 1, size)
    out = jnp.full(size, fill, jnp.int32).at[pos].set(
        jnp.arange(n, dtype=jnp.int32), mode="drop", unique_indices=True)
    return out, csum[-1] if n else jnp.int32(0)


def _local_offsets(block: int) -> jax.Array:
    """(block^3, 3) int32 voxel offsets inside a cell, x-major."""
    r = jnp.arange(block)
    return jnp.stack(jnp.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3)


def slot_voxels(p: CarvePlan, slot_cell):
    """(S,) flat cell indices -> (S, block^3, 3) int32 voxel indices."""
    cell = jnp.stack(jnp.unravel_index(slot_cell, p.cells_shape), -1)
    return cell[:, None, :] * p.block + _local_offsets(p.block)[None]


def slot_columns(p: CarvePlan, slot_cell):
    """(S,) flat cell indices -> the voxel centres of each cell as columns, metres:
    x (S, b, 1), y (S, 1, b), z (S, 1, 1, b) (broadcasting to (S, b, b, b))."""
    cell = jnp.unravel_index(jnp.minimum(slot_cell, int(np.prod(p.cells_shape)) - 1),
                             p.cells_shape)
    x, y, z = (ax[(c * p.block)[:, None] + jnp.arange(p.block)] for ax, c in zip(p.axes, cell))
    return x[:, :, None], y[:, None, :], z[:, None, None, :]


def _carve_points(p: CarvePlan, silhouettes, points):
    """(N, 3) metres -> (N,) bool: inside the silhouette of every camera."""
    C, H, W = p.rig.n_cameras, p.rig.height, p.rig.width
    uv, z = project(p.rig, points)
    col = jnp.floor(uv[..., 0] + 0.5).astype(jnp.int32)
    row = jnp.floor(uv[..., 1] + 0.5).astype(jnp.int32)
    in_image = (z > 0) & (col >= 0) & (col < W) & (row >= 0) & (row < H)
    flat = jnp.where(in_image, row * W + col, 0) + (jnp.arange(C, dtype=jnp.int32) * (H * W))[:, None]
    hit = silhouettes.reshape(-1).at[flat].get(mode="promise_in_bounds")
    return jnp.all(jnp.where(in_image, hit, p.outside == "keep"), axis=0)


def _carve_tests(p: CarvePlan, silhouettes, cell, cam):
    """(T,) flat cell indices and (T,) cameras -> (T, b^3) bool: each voxel of the
    cell inside that camera's silhouette, from the plan's pixel table if it has one."""
    if p.pixels is None:
        return _project_tests(p, silhouettes, cell, cam)
    px = p.pixels
    pair = cell * p.rig.n_cameras + cam
    code = px.code.at[pair].get(mode="promise_in_bounds").astype(jnp.int32)
    base = px.base.at[pair].get(mode="promise_in_bounds")
    outside = code == px.outside
    flat = base[:, None] + (code >> px.shift) * p.rig.width + (code & ((1 << px.shift) - 1))
    hit = silhouettes.reshape(-1).at[jnp.where(outside, 0, flat)].get(mode="promise_in_bounds")
    return jnp.where(outside, p.outside == "keep", hit)


def _project_tests(p: CarvePlan, silhouettes, cell, cam):
    """(T,) flat cell indices and (T,) cameras -> (T, b^3) bool: each voxel of the
    cell inside that camera's silhouette.

    The arithmetic is that of `_carve_points` on materialised voxel centres, so
    that the result is bit for bit that of dense carving (XLA contracts
    multiply-adds into FMAs, and would do so differently on broadcast operands).
    """
    b, (H, W) = p.block, (p.rig.height, p.rig.width)
    ci = jnp.unravel_index(cell, p.cells_shape)
    loc = np.stack(np.meshgrid(*[np.arange(b)] * 3, indexing="ij"), -1).reshape(-1, 3)
    pts = jnp.stack([ax.at[(c * b)[:, None] + jnp.asarray(loc[:, a], jnp.int32)].get(
        mode="promise_in_bounds") for a, (ax, c) in enumerate(zip(p.axes, ci))], -1)
    rig = p.rig
    one = lambda K, R, t, d, x: project_camera(K, R, t, d, x, rig.distorted)
    uv, z = jax.vmap(one)(rig.K[cam], rig.R[cam], rig.t[cam], rig.dist[cam], pts)
    col = jnp.floor(uv[..., 0] + 0.5).astype(jnp.int32)
    row = jnp.floor(uv[..., 1] + 0.5).astype(jnp.int32)
    in_image = (z > 0) & (col >= 0) & (col < W) & (row >= 0) & (row < H)
    flat = jnp.where(in_image, row * W + col, 0) + (cam * (H * W))[:, None]
    hit = silhouettes.reshape(-1).at[flat].get(mode="promise_in_bounds")
    return jnp.where(in_image, hit, p.outside == "keep")


def _touches_non_full(state):
    """(ncx, ncy, ncz) cell states -> bool: a FULL cell with a non-FULL 6-neighbour."""
    full = state == FULL
    padded = jnp.pad(full, 1, constant_values=False)
    inner = jnp.ones_like(full)
    for axis in range(3):
        for shift in (0, 2):
            sl = [slice(1, -1)] * 3
            sl[axis] = slice(shift, shift + full.shape[axis])
            inner = inner & padded[tuple(sl)]
    return full & ~inner


def _classify(inside, t: _CellTests):
    """Counts (C, ...) per camera -> per camera empty, full masks."""
    return inside <= t.empty_at, inside >= t.full_at


def carve(p: CarvePlan, silhouettes) -> SparseHull:
    """Visual hull of (C, H, W) bool silhouettes as a SparseHull. Pure; jit it.

    Three levels: coarse cells (COARSE^3 cells) are classified from the block
    summed-area tables; the cells of the coarse cells that are partial or touch
    a non-full one are classified the same way; the voxels of partial cells are
    projected only into the cameras in which their cell is partial (in the other
    cameras the cell is wholly inside the silhouette).
    """
    C = p.rig.n_cameras
    n_cells = int(np.prod(p.cells_shape))
    table = _block_table(silhouettes).reshape(-1)
    counts = lambda idx: table.at[idx].get(mode="promise_in_bounds")

    # Coarse cells.
    ct = p.tests
    c = counts(ct.corners)
    empty, full = _classify(c[0] + c[1] - c[2] - c[3], ct)
    coarse = jnp.where(jnp.any(empty, 0), EMPTY,
                       jnp.where(jnp.all(full, 0), FULL, PARTIAL)).astype(jnp.int8)
    coarse = coarse.reshape(p.coarse_shape)
    n_coarse_cells = coarse.size
    need = ((coarse == PARTIAL) | _touches_non_full(coarse)).reshape(-1)
    coarse_idx, n_coarse = _compact(need, p.max_coarse, n_coarse_cells)
    listed = coarse_idx < n_coarse_cells
    ci = jnp.minimum(coarse_idx, n_coarse_cells - 1)

    # Their cells: (M, g3) states, per camera (M, g3, C) partial.
    ft = p.cell_tests
    c = counts(ft.corners[ci])                                     # (M, g3, C, 4)
    fe, ff = _classify(c[..., 0] + c[..., 1] - c[..., 2] - c[..., 3],
                       _CellTests(None, ft.empty_at[ci], ft.full_at[ci]))
    parent_full = (coarse.reshape(-1)[ci] == FULL)[:, None]
    sub = jnp.where(parent_full, FULL,
                    jnp.where(jnp.any(fe, -1), EMPTY,
                              jnp.where(jnp.all(ff, -1), FULL, PARTIAL))).astype(jnp.int8)
    child = jnp.where(listed[:, None], p.children[ci], n_cells)       # (M, g3)
    state = coarse
    for axis in range(3):
        state = jnp.repeat(state, COARSE, axis=axis)
    state = state[tuple(slice(0, n) for n in p.cells_shape)].reshape(-1)
    state = state.at[child.reshape(-1)].set(sub.reshape(-1), mode="drop")
    state = state.reshape(p.cells_shape)

    # Lists of partial and boundary cells, from the listed coarse cells' cells.
    child = child.reshape(-1)
    exists = child < n_cells
    is_partial = (sub.reshape(-1) == PARTIAL) & exists
    boundary = _touches_non_full(state).reshape(-1)
    is_boundary = boundary.at[jnp.minimum(child, n_cells - 1)].get(
        mode="promise_in_bounds") & exists
    pos_p, n_partial = _compact(is_partial, p.max_partial, child.shape[0])
    pos_b, n_boundary = _compact(is_boundary, p.max_boundary, child.shape[0])
    take = lambda a, pos, fill: jnp.concatenate([a, jnp.full((1,) + a.shape[1:], fill, a.dtype)])[pos]
    partial_idx = take(child, pos_p, n_cells)
    boundary_idx = take(child, pos_b, n_cells)

    # Voxel tests of (partial cell, camera) pairs where that camera is undecided.
    cam_partial = (~fe & ~ff).reshape(-1, C)
    pair_mask = take(cam_partial, pos_p, False).reshape(-1)
    pairs, n_tests = _compact(pair_mask, p.max_tests, p.max_partial * C)
    slot, cam = pairs // C, pairs % C
    test_cell = partial_idx.at[jnp.minimum(slot, p.max_partial - 1)].get(
        mode="promise_in_bounds")
    hit = _carve_tests(p, silhouettes, jnp.minimum(test_cell, n_cells - 1), cam)

    b3 = p.block ** 3
    occ = jnp.ones((p.max_partial, b3), jnp.uint8).at[slot].min(
        hit.astype(jnp.uint8), mode="drop", indices_are_sorted=True)
    occ = occ.astype(bool) & (partial_idx < n_cells)[:, None]
    full_occ = jnp.broadcast_to((boundary_idx < n_cells)[:, None], (p.max_boundary, b3))
    b = p.block
    return SparseHull(
        cell_state=state,
        slot_cell=jnp.concatenate([partial_idx, boundary_idx]).astype(jnp.int32),
        slot_occupancy=jnp.concatenate([occ, full_occ]).reshape(-1, b, b, b),
        n_partial=n_partial,
        n_boundary=n_boundary,
        overflow=((n_partial > p.max_partial) | (n_boundary > p.max_boundary)
                  | (n_coarse > p.max_coarse) | (n_tests > p.max_tests)),
        n_coarse=n_coarse,
        n_tests=n_tests,
    )


def to_dense(p: CarvePlan, hull: SparseHull):
    """SparseHull -> bool array of the grid's shape."""
    b = p.block
    ncx, ncy, ncz = p.cells_shape
    cells = jnp.broadcast_to((hull.cell_state == FULL).reshape(-1, 1, 1, 1),
                             (ncx * ncy * ncz, b, b, b))
    cells = cells.at[hull.slot_cell[: p.max_partial]].set(
        hull.slot_occupancy[: p.max_partial], mode="drop")
    cells = cells.reshape(ncx, ncy, ncz, b, b, b).transpose(0, 3, 1, 4, 2, 5)
    return cells.reshape(p.grid.shape)


_carve_jit = eqx.filter_jit(carve)
_dense_jit = eqx.filter_jit(to_dense)


def _pack(occ):
    """(S, b, b, b) bool -> (S, b) uint32: per x-slab i, bit j * b + k set iff voxel
    (i, j, k) is. A sum of selects: XLA's CPU reduces small axes slowly."""
    b = occ.shape[-1]
    bits = occ.reshape(occ.shape[:2] + (b * b,))
    return sum(jnp.where(bits[..., n], jnp.uint32(1 << n), jnp.uint32(0)) for n in range(b * b))


def unpack(words, block: int):
    """(S, b) uint32 from `_pack` -> (S, b, b, b) bool."""
    bits = (words[..., None] >> jnp.arange(block * block, dtype=jnp.uint32)) & 1
    return bits.astype(bool).reshape(words.shape + (block, block))


def packed_surface(p: CarvePlan, hull: SparseHull):
    """(S, b) uint32: `surface` bit-packed as `_pack` does, for every slot at once.

    Per slot and direction, the 6-neighbour in that direction is a shift of the
    slot's own words, and across the cell's face the neighbour cell's words (its
    slot's, all ones if it is FULL without one, zero if EMPTY or beyond the grid).
    """
    b = p.block
    n_cells = hull.cell_state.size
    ones = jnp.uint32((1 << b * b) - 1)
    row0 = jnp.uint32((1 << b) - 1)                           # bits of j = 0
    col0 = jnp.uint32(sum(1 << (j * b) for j in range(b)))    # bits of k = 0
    # The words of every cell, and zero for index n_cells (beyond the grid); a
    # scatter, so that XLA does not fuse the packing into each use below.
    full = jnp.append(hull.cell_state.reshape(-1), EMPTY) == FULL
    words = jnp.broadcast_to(jnp.where(full, ones, jnp.uint32(0))[:, None], (n_cells + 1, b))
    words = words.at[hull.slot_cell].set(_pack(hull.slot_occupancy))
    flat = jnp.minimum(hull.slot_cell, n_cells)
    cell = jnp.unravel_index(jnp.minimum(flat, n_cells - 1), p.cells_shape)
    strides = (p.cells_shape[1] * p.cells_shape[2], p.cells_shape[2], 1)

    def neighbour(axis, step):
        inside = (cell[axis] + step >= 0) & (cell[axis] + step < p.cells_shape[axis])
        return words[jnp.where(inside & (flat < n_cells), flat + step * strides[axis], n_cells)]

    occ = words[flat]
    (xm, xp), (ym, yp), (zm, zp) = ((neighbour(a, -1), neighbour(a, 1)) for a in range(3))
    interior = (occ
                & jnp.concatenate([xm[:, -1:], occ[:, :-1]], 1)
                & jnp.concatenate([occ[:, 1:], xp[:, :1]], 1)
                & (((occ << b) & ones) | (ym >> (b * (b - 1))))
                & ((occ >> b) | ((yp & row0) << (b * (b - 1))))
                & (((occ << 1) & ~col0 & ones) | ((zm >> (b - 1)) & col0))
                & (((occ >> 1) & ~(col0 << (b - 1))) | ((zp & col0) << (b - 1))))
    return occ & ~interior


def surface(p: CarvePlan, hull: SparseHull):
    """(S, b, b, b) bool: occupied voxels of the listed cells with an empty 6-neighbour.

    Every surface voxel of the hull lies in a listed cell (a partial cell, or a
    full cell next to a non-full one); voxels beyond the grid count as empty.
    """
    return unpack(packed_surface(p, hull), p.block)


def dense_surface(occ):
    """Dense reference: occupied voxels (bool array) with an empty 6-neighbour; beyond
    the array counts as empty. Numpy, for training volumes and tests."""
    pad = np.pad(occ, 1)
    interior = np.ones_like(occ)
    for ax in range(3):
        for sh in (0, 2):
            sl = [slice(1, -1)] * 3
            sl[ax] = slice(sh, sh + occ.shape[ax])
            interior &= pad[tuple(sl)]
    return occ & ~interior


def occupied_median_xy(p: CarvePlan, hull: SparseHull):
    """(2,) metres: the median x and y of the occupied voxels (voxel centres).

    Returns the grid's centre for an empty hull.
    """
    b = p.block
    full = (hull.cell_state == FULL).astype(jnp.int32)
    partial = hull.slot_occupancy[: p.max_partial]
    cell = jnp.stack(jnp.unravel_index(
        jnp.minimum(hull.slot_cell[: p.max_partial], hull.cell_state.size - 1),
        p.cells_shape), -1)
    valid = hull.slot_cell[: p.max_partial] < hull.cell_state.size
    medians = []
    for axis in range(2):
        other = tuple(a for a in range(3) if a != axis)
        per_cell = jnp.repeat(full.sum(axis=other) * b * b, b)          # (n_axis,)
        part = jnp.where(valid[:, None], partial.sum(axis=tuple(a + 1 for a in other)), 0)
        index = cell[:, axis:axis + 1] * b + jnp.arange(b)[None]
        counts = per_cell.at[index.ravel()].add(part.ravel().astype(jnp.int32))
        cum = jnp.cumsum(counts)
        total = cum[-1]
        median_index = jnp.where(total > 0, jnp.argmax(2 * cum >= total),
                                 p.grid.shape[axis] // 2)
        medians.append(p.grid.origin[axis] + (median_index + 0.5) * p.grid.voxel_size)
    return jnp.stack(medians)


def check_silhouettes(rig: Rig, silhouettes):
    """Validate (C, H, W) boolean silhouettes for `rig` and return them as an array.

    NumPy arrays and JAX arrays pass through; other arrays that speak DLPack (a torch
    tensor, on the CPU or a GPU) become JAX arrays without a copy.
    """
    sil = silhouettes
    if not isinstance(sil, (np.ndarray, jax.Array)):
        sil = jnp.from_dlpack(sil) if hasattr(sil, "__dlpack__") else np.asarray(sil)
    if sil.dtype != np.bool_:
        raise TypeError(f"silhouettes must be a bool array, got dtype {sil.dtype} "
                        "(threshold masks first, e.g. `mask > 0`)")
    expected = (rig.n_cameras, rig.height, rig.width)
    if sil.ndim != 3 or sil.shape[0] != rig.n_cameras:
        raise ValueError(f"silhouettes have shape {tuple(sil.shape)}; this rig has "
                         f"{rig.n_cameras} cameras and needs {expected}")
    if sil.shape != expected:
        raise ValueError(f"silhouettes have shape {tuple(sil.shape)}; this rig's images are "
                         f"{rig.width}x{rig.height}, so it needs {expected}")
    return sil


def dense_hull(p: CarvePlan, silhouettes, grow: bool = True) -> np.ndarray:
    """The visual hull of (C, H, W) bool silhouettes with a built plan (e.g. a
    tracker's, `Tracker.plan`) -> bool array of the grid's shape. Where the plan's
    lists overflow, `grow` carves once more with lists 4 x as long (`sized_for`'s
    probe). Raises ValueError for bad input, RuntimeError when a list overflows."""
    sil = jnp.asarray(check_silhouettes(p.rig, silhouettes))
    hull = _carve_jit(p, sil)
    if grow and bool(hull.overflow):
        p = _probe(p)
        hull = _carve_jit(p, sil)
    check_overflow(p, hull)
    return np.asarray(_dense_jit(p, hull))


def visual_hull(rig: Rig, grid: Grid, silhouettes, *, outside: str = "carve",
                block: int = 4, max_partial: int | None = None,
                max_boundary: int | None = None):
    """Visual hull of (C, H, W) bool silhouettes -> bool array of `grid.shape`.

    A convenience around `plan` + `dense_hull`; build the plan once and call `carve`
    yourself when the rig and grid stay fixed. max_partial / max_boundary: `plan`'s
    fixed list sizes, kept as given; left out, `plan`'s defaults, grown where they
    overflow (few cameras, a fine grid). Raises ValueError for bad input,
    RuntimeError when a list overflows.
    """
    check_silhouettes(rig, silhouettes)
    sizes = {k: v for k, v in (("max_partial", max_partial), ("max_boundary", max_boundary))
             if v is not None}
    p = plan(rig, grid, block=block, outside=outside, **sizes)
    return dense_hull(p, silhouettes, grow=not sizes)


def check_overflow(p: CarvePlan, hull: SparseHull) -> None:
    """Raise RuntimeError if the hull's fixed lists overflowed."""
    if bool(hull.overflow):
        extra = ""
        if hull.n_coarse is not None:
            extra = (f", {int(hull.n_coarse)} coarse cells (max_coarse={p.max_coarse})"
                     f" and {int(hull.n_tests)} camera tests (max_tests={p.max_tests})")
            if int(hull.n_coarse) > p.max_coarse:
                extra += " (with the coarse list full, the other counts are lower bounds)"
        raise RuntimeError(
            f"carving needed {int(hull.n_partial)} partial cells (max_partial="
            f"{p.max_partial}), {int(hull.n_boundary)} boundary cells (max_boundary="
            f"{p.max_boundary}){extra}; raise the limits in carve.plan")


def dense_visual_hull(rig: Rig, grid: Grid, silhouettes, *, outside: str = "carve"):
    """Reference carving of every voxel centre (slow, for tests): bool array of grid.shape."""
    sil = check_silhouettes(rig, silhouettes)
    p = CarvePlan(rig, None, grid, 1, 0, 0, outside)
    centres = jnp.asarray(grid.centres().reshape(-1, 3), jnp.float32)
    occ = jax.jit(lambda s, c: _carve_points(p, s, c))(jnp.asarray(sil), centres)
    return np.asarray(occ).reshape(grid.shape)
