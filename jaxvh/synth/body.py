"""Bodies of primitives on the skeleton, tight and loose clothing, and exact inside tests.

A body is a union of convex primitives, per frame, in the z-up world (metres):

- spheres (hands): centre, radius;
- capsules (neck, upper arms, forearms, thighs, shins): two end points, radius;
- ellipsoids (pelvis, abdomen, chest, head): centre c and matrix M, the set
  {c + M u : |u| <= 1};
- boxes (feet): centre c and matrix M, the set {c + M u : max |u_i| <= 1};
- frusta (the skirt): a truncated cone of revolution, closed by its two end discs:
  waist centre c0, hem centre c1, radii r0 and r1, discs perpendicular to c1 - c0,
  and cut by the floor (z = `FLOOR_Z`): a skirt's cloth rests on the floor where the
  pendulum would carry it below (kneeling, crawling, lying). The part it would have
  there lies folded on the floor, a layer thinner than a voxel, which is not modelled.
  The body's own primitives are left where the clip puts them (on the floor-bound
  clips they reach a few cm under the floor).

Tight clothing is the body itself. Loose clothing adds a skirt from the waist to below
the knees. Its axis is a damped pendulum hung at the waist: the hem centre follows the
legs (it is pulled towards the mean knee direction, with gravity) through a damped
spring integrated over the sequence, so it lags and swings; the hem radius grows with
the smoothed turning rate of the hips (flare). After the dynamics the radii are raised
wherever needed so that the frustum always contains every part of the legs that lies
between its end discs (the legs never poke through the cloth, up to a cap on the hem
radius that only acrobatic clips reach, see `Skirt`).

Every primitive is convex, which makes both the inside test (`inside`, `voxelise`) and
the silhouette (the convex hull of the projected contour, see `render`) exact.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from jaxvh.carve import Grid
from jaxvh.synth import mocap
from jaxvh.synth.skeleton import JOINT_INDEX as J
from jaxvh.synth.skeleton import Skeleton

FLOOR_Z = 0.0   # m: the studio floor, the plane that cuts the skirt
KINDS = ("spheres", "capsules", "ellipsoids", "boxes", "frusta")
WIDTHS = {"spheres": 4, "capsules": 7, "ellipsoids": 12, "boxes": 12, "frusta": 8}
"""Values per primitive: sphere (centre, r); capsule (a, b, r); ellipsoid / box
(centre, M row-major); frustum (c0, c1, r0, r1)."""


class Geometry(NamedTuple):
    """Primitives of T frames, z-up world metres: each field (T, n_kind, WIDTHS[kind])."""

    spheres: np.ndarray
    capsules: np.ndarray
    ellipsoids: np.ndarray
    boxes: np.ndarray
    frusta: np.ndarray

    @property
    def n_frames(self) -> int:
        return self.spheres.shape[0]

    def frame(self, t: int) -> Geometry:
        """The primitives of frame t (a Geometry with T = 1)."""
        return Geometry(*(a[t:t + 1] for a in self))


class BodyShape(NamedTuple):
    """Per-subject body shape: girth () multiplies every radius and body width."""

    girth: float = 1.0


class Skirt(NamedTuple):
    """A skirt's documented parameters (defaults: a long flared skirt as in the paper's
    Fig. 8).

    waist_height: m above the root joint along the pelvis' up axis;
    waist_radius: m at rest; hem_radius: m at rest;
    below_knee: m of the hem below the knees at rest (the skirt's length follows);
    frequency: Hz of the hem's pendulum-spring; damping: its damping ratio;
    leg_pull: 0..1, how much the hem is drawn towards the knees rather than hanging
    straight down; flare: m of extra hem radius per rad/s of hip turning;
    flare_time: s, time constant smoothing the turning rate;
    max_hem_radius: m, a cap on the hem radius. It binds only in acrobatics that lift
    a leg far out (spin, cartwheel, kick, ...), where a real skirt would ride up; there
    the raised leg may pass through the cloth. Dance and walking never reach it.
    """

    waist_height: float = 0.10
    waist_radius: float = 0.19
    hem_radius: float = 0.34
    below_knee: float = 0.14
    frequency: float = 1.3
    damping: float = 0.35
    leg_pull: float = 0.8
    flare: float = 0.025
    flare_time: float = 0.25
    max_hem_radius: float = 0.8


# Reference-body tables (metres for the reference humanoid, in URDF-local y-up axes of
# the named link). Radial sizes scale with the subject's size times girth, lengths
# along y with the link's length factor.
CAPSULES = (  # (from joint, to joint, radius)
    ("right_hip", "right_knee", 0.072), ("right_knee", "right_ankle", 0.05),
    ("left_hip", "left_knee", 0.072), ("left_knee", "left_ankle", 0.05),
    ("right_shoulder", "right_elbow", 0.045), ("right_elbow", "right_wrist", 0.037),
    ("left_shoulder", "left_elbow", 0.045), ("left_elbow", "left_wrist", 0.037),
)
NECK = (0.085, 0.05)                  # length along the neck link's y, radius
HAND_RADIUS = 0.042
ELLIPSOIDS = (  # (link, centre (3), semi-axes (3), link whose length factor scales y)
    ("root", (0.0, 0.04, 0.0), (0.11, 0.12, 0.165), "chest"),
    ("root", (0.0, 0.18, 0.0), (0.10, 0.14, 0.145), "chest"),
    ("chest", (0.0, 0.12, 0.0), (0.115, 0.175, 0.17), "chest"),
    ("neck", (0.01, 0.175, 0.0), (0.1, 0.1025, 0.085), "neck"),
)
FOOT = ((0.045, -0.0225, 0.0), (0.0885, 0.0275, 0.045))   # ankle-frame centre, half-sizes
LEGS = (("right_hip", "right_knee", 0.072), ("right_knee", "right_ankle", 0.05),
        ("left_hip", "left_knee", 0.072), ("left_knee", "left_ankle", 0.05))


def body_geometry(skeleton: Skeleton, shape: BodyShape, positions, rotations) -> Geometry:
    """The tight-clothed body of T frames from FK joint positions (T, J, 3) m and joint
    rotations (T, J, 3, 3) (URDF-local -> world)."""
    if not (np.isfinite(shape.girth) and 0.5 <= shape.girth <= 2.0):
        raise ValueError(f"body girth must be in [0.5, 2], got {shape.girth}")
    P, R = np.asarray(positions, np.float64), np.asarray(rotations, np.float64)
    T = P.shape[0]
    size = skeleton.segment_scale[J["right_hip"]]       # the uniform part of the scaling
    radial = size * shape.girth
    caps = [np.concatenate([P[:, J[a]], P[:, J[b]], np.full((T, 1), r * radial)], 1)
            for a, b, r in CAPSULES]
    neck_len = NECK[0] * skeleton.segment_scale[J["neck"]]
    neck_top = P[:, J["neck"]] + R[:, J["neck"]] @ np.array([0.0, neck_len, 0.0])
    caps.append(np.concatenate([P[:, J["neck"]], neck_top,
                                np.full((T, 1), NECK[1] * radial)], 1))
    spheres = [np.concatenate([P[:, J[w]], np.full((T, 1), HAND_RADIUS * radial)], 1)
               for w in ("right_wrist", "left_wrist")]
    ells = []
    for link, c, semi, length_link in ELLIPSOIDS:
        f = skeleton.segment_scale[J[length_link]]
        scale = np.array([radial, f, radial])
        M = R[:, J[link]] * (np.asarray(semi) * scale)[None, None, :]
        centre = P[:, J[link]] + R[:, J[link]] @ (np.asarray(c) * np.array([size, f, size]))
        ells.append(np.concatenate([centre, M.reshape(T, 9)], 1))
    boxes = []
    for ankle in ("right_ankle", "left_ankle"):
        M = R[:, J[ankle]] * (np.asarray(FOOT[1]) * size)[None, None, :]
        centre = P[:, J[ankle]] + R[:, J[ankle]] @ (np.asarray(FOOT[0]) * size)
        boxes.append(np.concatenate([centre, M.reshape(T, 9)], 1))
    return Geometry(np.stack(spheres, 1), np.stack(caps, 1), np.stack(ells, 1),
                    np.stack(boxes, 1), np.zeros((T, 0, 8)))


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def skirt_frusta(skeleton: Skeleton, shape: BodyShape, skirt: Skirt, positions,
                 rotations, *, fps: float = mocap.FPS, substeps: int = 8) -> np.ndarray:
    """(T, 1, 8) the skirt frustum of each frame (c0, c1, r0, r1), integrated over the
    sequence from rest at the first frame (the floor cuts it where it reaches below;
    ValueError if the waist itself goes under the floor)."""
    for name in Skirt._fields:
        if not (np.isfinite(getattr(skirt, name)) and getattr(skirt, name) >= 0):
            raise ValueError(f"skirt {name} must be a non-negative number, "
                             f"got {getattr(skirt, name)}")
    if not 0 < skirt.waist_radius <= skirt.hem_radius:
        raise ValueError("skirt needs 0 < waist_radius <= hem_radius, got "
                         f"{skirt.waist_radius}, {skirt.hem_radius}")
    P, R = np.asarray(positions, np.float64), np.asarray(rotations, np.float64)
    T = P.shape[0]
    size = skeleton.segment_scale[J["right_hip"]] * shape.girth
    up = R[:, J["root"], :, 1]                                   # pelvis' up axis, world
    waist = P[:, J["root"]] + skirt.waist_height * size * up
    sunk = np.flatnonzero(waist[:, 2] <= FLOOR_Z)
    if sunk.size:
        t = int(sunk[0])
        raise ValueError(f"the skirt's waist is under the floor at frame {t} "
                         f"(z = {waist[t, 2]:.3f} m): the clip puts the pelvis too low")
    knees = 0.5 * (P[:, J["right_knee"]] + P[:, J["left_knee"]])
    thigh = np.linalg.norm(skeleton.offsets[J["right_knee"]])
    length = skirt.waist_height * size + thigh + skirt.below_knee * size
    down = np.array([0.0, 0.0, -1.0])
    target_dir = _unit((1 - skirt.leg_pull) * down + skirt.leg_pull * _unit(knees - waist))
    target = waist + length * target_dir

    # Damped spring on the hem centre, then kept at the skirt's length from the waist.
    w, z = 2 * np.pi * skirt.frequency, skirt.damping
    dt = 1.0 / (fps * substeps)
    hem, vel = target[0].copy(), np.zeros(3)
    hems = np.empty((T, 3))
    for t in range(T):
        for s in range(substeps):
            a = (s + 1) / substeps
            tgt = target[max(t - 1, 0)] * (1 - a) + target[t] * a
            wst = waist[max(t - 1, 0)] * (1 - a) + waist[t] * a
            vel = vel + dt * (w * w * (tgt - hem) - 2 * z * w * vel)
            hem = wst + length * _unit(hem + dt * vel - wst)
            rod = _unit(hem - wst)
            vel = vel - (vel @ rod) * rod      # the cloth does not stretch
        hems[t] = hem

    # Flare: hem radius grows with the smoothed turning rate of the pelvis.
    fwd = R[:, J["root"], :, 0]
    yaw = np.unwrap(np.arctan2(fwd[:, 1], fwd[:, 0]))
    rate = np.abs(np.gradient(yaw) * fps) if T > 1 else np.zeros(T)
    smooth, alpha = np.empty(T), 1 - np.exp(-1.0 / (fps * max(skirt.flare_time, 1e-6)))
    acc = rate[0]
    for t in range(T):
        acc += alpha * (rate[t] - acc)
        smooth[t] = acc
    r0 = np.full(T, skirt.waist_radius * size)
    r1 = skirt.hem_radius * size + skirt.flare * smooth
    r0, r1 = _contain_legs(P, waist, hems, r0, r1, size)
    r1 = np.minimum(r1, skirt.max_hem_radius * size)
    r0 = np.minimum(r0, r1)
    return np.concatenate([waist, hems, r0[:, None], r1[:, None]], 1)[:, None, :]


def _contain_legs(P, waist, hem, r0, r1, size, samples: int = 16, margin: float = 0.006):
    """Raise (T,) radii r0, r1 so that the frusta contain the leg capsules between their
    end discs (checked at `samples` spheres per leg segment, plus `margin` m)."""
    axis = hem - waist
    L = np.linalg.norm(axis, axis=-1)
    a = axis / L[:, None]
    f = np.linspace(0.0, 1.0, samples)
    pts, rad = [], []
    for j0, j1, r in LEGS:
        pts.append(P[:, J[j0], None] + f[None, :, None] * (P[:, J[j1]] - P[:, J[j0]])[:, None])
        rad.append(np.full(samples, r * size))
    pts, rad = np.concatenate(pts, 1), np.concatenate(rad)          # (T, S, 3), (S,)
    rel = pts - waist[:, None]
    s = np.einsum("tsk,tk->ts", rel, a)
    d = np.linalg.norm(rel - s[..., None] * a[:, None], axis=-1)
    for _ in range(2):  # the slope factor depends on the radii it adjusts
        sec = np.sqrt(1 + ((r1 - r0) / L) ** 2)[:, None]
        need = d + rad[None] * sec + margin                           # (T, S)
        covered = (s >= 0) & (s <= L[:, None])
        near_waist = covered & (s < 0.1 * L[:, None])
        r0 = np.maximum(r0, np.where(near_waist, need, 0).max(1))
        lower = covered & ~near_waist
        frac = np.where(lower, s / L[:, None], 1.0)
        r1 = np.maximum(r1, np.where(lower, r0[:, None] + (need - r0[:, None]) / frac,
                                     0).max(1))
    return r0, r1


# ---------------------------------------------------------------- inside tests

def _inside_kind(kind: str, prim, p):
    """Points p (..., 3) inside one primitive `prim` (WIDTHS[kind],) -> (...,) bool."""
    if kind == "spheres":
        return np.sum((p - prim[:3]) ** 2, -1) <= prim[3] ** 2
    if kind == "capsules":
        a, b, r = prim[:3], prim[3:6], prim[6]
        ab = b - a
        h = np.clip(np.sum((p - a) * ab, -1) / max(ab @ ab, 1e-18), 0.0, 1.0)
        return np.sum((p - a - h[..., None] * ab) ** 2, -1) <= r * r
    if kind in ("ellipsoids", "boxes"):
        u = (p - prim[:3]) @ np.linalg.inv(prim[3:].reshape(3, 3)).T
        return (np.sum(u * u, -1) <= 1.0 if kind == "ellipsoids"
                else np.all(np.abs(u) <= 1.0, -1))
    c0, c1, r0, r1 = prim[:3], prim[3:6], prim[6], prim[7]
    L = np.linalg.norm(c1 - c0)
    a = (c1 - c0) / L
    s = (p - c0) @ a
    d2 = np.sum((p - c0 - s[..., None] * a) ** 2, -1)
    r = r0 + (r1 - r0) * s / L
    return (s >= 0) & (s <= L) & (d2 <= r * r) & (p[..., 2] >= FLOOR_Z)


def inside(geometry: Geometry, points, t: int = 0):
    """Points (N, 3) m inside the geometry of frame t -> (N,) bool."""
    p = np.asarray(points, np.float64)
    out = np.zeros(p.shape[:-1], bool)
    for kind in KINDS:
        for prim in getattr(geometry, kind)[t]:
            out |= _inside_kind(kind, prim, p)
    return out


def bounds(kind: str, prim) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned bounding box (lo (3,), hi (3,)) m of one primitive."""
    if kind == "spheres":
        return prim[:3] - prim[3], prim[:3] + prim[3]
    if kind == "capsules":
        return (np.minimum(prim[:3], prim[3:6]) - prim[6],
                np.maximum(prim[:3], prim[3:6]) + prim[6])
    if kind in ("ellipsoids", "boxes"):
        M = prim[3:].reshape(3, 3)
        e = np.sqrt(np.sum(M * M, 1)) if kind == "ellipsoids" else np.sum(np.abs(M), 1)
        return prim[:3] - e, prim[:3] + e
    c0, c1, r0, r1 = prim[:3], prim[3:6], prim[6], prim[7]
    a = (c1 - c0) / np.linalg.norm(c1 - c0)
    disc = np.sqrt(np.clip(1 - a * a, 0, 1))
    lo = np.minimum(c0 - r0 * disc, c1 - r1 * disc)
    return (np.maximum(lo, [-np.inf, -np.inf, FLOOR_Z]),   # the floor cuts frusta
            np.maximum(c0 + r0 * disc, c1 + r1 * disc))


def voxelise(geometry: Geometry, grid: Grid, t: int = 0) -> np.ndarray:
    """The refined volume of frame t: voxels of `grid` whose centre is inside, bool grid.shape.

    Exact at voxel centres: each primitive is tested on the voxels of its bounding box.
    """
    out = np.zeros(grid.shape, bool)
    origin, vs = np.asarray(grid.origin), grid.voxel_size
    n = np.asarray(grid.shape)
    for kind in KINDS:
        for prim in getattr(geometry, kind)[t]:
            lo, hi = bounds(kind, prim)
            i0 = np.clip(np.floor((lo - origin) / vs - 0.5).astype(int), 0, n)
            i1 = np.clip(np.ceil((hi - origin) / vs - 0.5).astype(int) + 1, 0, n)
            if np.any(i1 <= i0):
                continue
            axes = [origin[k] + (np.arange(i0[k], i1[k]) + 0.5) * vs for k in range(3)]
            p = np.stack(np.meshgrid(*axes, indexing="ij"), -1)
            block = out[i0[0]:i1[0], i0[1]:i1[1], i0[2]:i1[2]]
            block |= _inside_kind(kind, prim, p)
    return out
