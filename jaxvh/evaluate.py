"""Evaluation of tracked sequences against the studio's ground truth (paper Section 8).

Metrics, on (T, 28) joint angles in degrees laid out as `jaxvh.synth.mocap.JOINT_NAMES`
(a spherical joint's rotation vector as `name_x, name_y, name_z`, a hinge as one angle):

- `rms_deg`: the paper's Table 1 error, sqrt of the mean over frames and angle
  components of the squared error;
- `geodesic_deg`: the mean over frames and joints of the rotation angle between the
  estimated and the true local rotation (|difference| for a hinge);
- `heading_error_deg`: the orientation estimate (heading = -theta) against the mocap
  root's heading;
- `limbs_swapped`: whether the estimate has the legs (arms) the wrong way round, its
  left knee (elbow) where the true right one is and vice versa: silhouettes barely
  tell left from right, and a loose garment hides the legs.

`run_sequence` tracks one sequence frame by frame (`init` + a loop of `step_jit`,
unpacking one frame at a time) and returns per-frame arrays; `camera_subset` gives the
paper's 4-camera view of an 8-camera sequence without rendering it again.
"""

from __future__ import annotations

import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from jaxvh import model as model_lib
from jaxvh import tracker as tracker_lib
from jaxvh.cameras import FOUR_OF_EIGHT


def rms_deg(estimated, true) -> float:
    """RMS error, degrees, over all frames and components of (T, J) angle arrays."""
    e, t = _pair(estimated, true)
    return float(np.sqrt(np.mean((e - t) ** 2)))


def rms_per_frame(estimated, true) -> np.ndarray:
    """(T,) RMS error, degrees, over the components of each frame (paper Fig. 6)."""
    e, t = _pair(estimated, true)
    return np.sqrt(np.mean((e - t) ** 2, axis=1))


def joint_layout(joint_names) -> tuple[list[tuple[int, int, int]], list[int]]:
    """Column indices of the spherical joints (triples `_x, _y, _z`) and the hinges of a
    joint-angle layout; ValueError for a layout it cannot read."""
    names = list(joint_names)
    spherical, hinges, i = [], [], 0
    while i < len(names):
        stem = names[i][:-2]
        if names[i].endswith("_x") and names[i + 1:i + 3] == [f"{stem}_y", f"{stem}_z"]:
            spherical.append((i, i + 1, i + 2))
            i += 3
        elif names[i][-2:] in ("_y", "_z"):
            raise ValueError(f"joint angle {names[i]!r} is not part of an _x, _y, _z triple")
        else:
            hinges.append(i)
            i += 1
    return spherical, hinges


def rotation_angle_between(r1, r2) -> np.ndarray:
    """(..., 3), (..., 3) rotation vectors, degrees -> (...,) degrees: the angle of the
    rotation R1^T R2 (the geodesic distance on SO(3))."""
    q1, q2 = (_quaternion(np.radians(np.asarray(r, np.float64))) for r in (r1, r2))
    w = np.sum(q1 * q2, axis=-1)                                   # scalar part of q1* q2
    v = (q1[..., :1] * q2[..., 1:] - q2[..., :1] * q1[..., 1:]
         - np.cross(q1[..., 1:], q2[..., 1:]))                       # its vector part
    return np.degrees(2 * np.arctan2(np.linalg.norm(v, axis=-1), np.abs(w)))


def geodesic_per_frame(estimated, true, joint_names) -> np.ndarray:
    """(T,) mean over joints of the rotation angle, degrees, between the estimated and
    true local rotations (spherical: SO(3) geodesic; hinge: |difference|)."""
    e, t = _pair(estimated, true)
    spherical, hinges = joint_layout(joint_names)
    if e.shape[1] != 3 * len(spherical) + len(hinges):
        raise ValueError(f"{e.shape[1]} angle columns for {len(joint_names)} joint names")
    cols = [rotation_angle_between(e[:, list(s)], t[:, list(s)]) for s in spherical]
    cols += [np.abs(e[:, h] - t[:, h]) for h in hinges]
    return np.mean(np.stack(cols, 1), axis=1)


def geodesic_deg(estimated, true, joint_names) -> float:
    """Mean over frames and joints of the joint rotation error, degrees."""
    return float(np.mean(geodesic_per_frame(estimated, true, joint_names)))


def heading_error_deg(theta, root_rotation) -> np.ndarray:
    """(T,) |heading error| in degrees, in [0, 180]: the tracker's theta (T,) rad (its
    heading estimate is -theta) against the heading of the (T, 3, 3) root axes."""
    diff = -np.asarray(theta, np.float64) - model_lib.heading(root_rotation)
    return np.degrees(np.abs(np.angle(np.exp(1j * diff))))


SWAP_HINGES = (("legs", "knee"), ("arms", "elbow"))   # limb pairs of `limbs_swapped`


def limbs_swapped(estimated, true, joint_names, min_gap_deg: float = 20.0) -> np.ndarray:
    """(T, 2): per frame, for the legs and the arms (`SWAP_HINGES`), 1.0 where the
    estimated right and left hinge angles (knees, elbows) lie nearer the true ones
    exchanged than as they are (summed absolute differences), 0.0 where not, and NaN
    where the true pair differ by less than `min_gap_deg` degrees (no side to swap);
    from (T, J) angle arrays, degrees, laid out as `joint_names`."""
    e, t = _pair(estimated, true)
    names = list(joint_names)
    if e.shape[1] != len(names):
        raise ValueError(f"{e.shape[1]} angle columns for {len(names)} joint names")
    cols = []
    for _, hinge in SWAP_HINGES:
        missing = [n for n in (f"right_{hinge}", f"left_{hinge}") if n not in names]
        if missing:
            raise ValueError(f"joint_names lack {missing} (limbs_swapped compares the "
                             f"right and left {hinge}s)")
        r, l = names.index(f"right_{hinge}"), names.index(f"left_{hinge}")
        crossed = np.abs(e[:, r] - t[:, l]) + np.abs(e[:, l] - t[:, r])
        straight = np.abs(e[:, r] - t[:, r]) + np.abs(e[:, l] - t[:, l])
        cols.append(np.where(np.abs(t[:, r] - t[:, l]) >= min_gap_deg,
                             (crossed < straight).astype(np.float64), np.nan))
    return np.stack(cols, 1)


def camera_subset(seq, indices=FOUR_OF_EIGHT):
    """The sequence seen by the cameras at `indices` only (default: the paper's 4 of
    the studio's 8), sharing the rendered silhouettes."""
    idx = list(indices)
    return seq._replace(packed_silhouettes=seq.packed_silhouettes[:, idx],
                        rig=seq.rig.subset(idx))


def run_sequence(tracker, params, key, seq, progress: bool = True) -> dict:
    """Track `seq` (a `jaxvh.synth.Sequence`, or anything with `packed_silhouettes`
    (T, C, H, ceil(W/8)) and `frame_silhouettes(t)`) frame by frame with `tracker`.

    Returns per-frame numpy arrays: joint_angles (T, J) deg, latent (T, d), theta (T,)
    rad, valid, overflow (T,) bool, ess (T,), step_s (T,) s of wall time per step
    (frame 0: init + the first step, compilation included); and, when `seq` has
    ground truth, rms_deg, geodesic_deg and heading_error_deg (T,) deg and
    limbs_swapped (T, 2) (`limbs_swapped`).
    """
    T = seq.packed_silhouettes.shape[0]
    if seq.packed_silhouettes.shape[1] != tracker.plan.rig.n_cameras:
        raise ValueError(f"the sequence has {seq.packed_silhouettes.shape[1]} cameras, the "
                         f"tracker's rig {tracker.plan.rig.n_cameras} (see camera_subset)")
    rows: dict[str, list] = {k: [] for k in tracker_lib.Estimate._fields}
    step_s = []
    start = time.perf_counter()
    state = tracker_lib.init(tracker, params, key, seq.frame_silhouettes(0))
    for t in tqdm(range(T), desc=f"track {tracker.method}", unit="frame",
                  disable=not progress, leave=False):
        state, est = tracker_lib.step_jit(tracker, params, state,
                                          jnp.asarray(seq.frame_silhouettes(t)))
        est = jax.device_get(est)
        for name, value in zip(tracker_lib.Estimate._fields, est):
            rows[name].append(value)
        now = time.perf_counter()
        step_s.append(now - start)
        start = now
    out = {k: np.stack(v) for k, v in rows.items()}
    out["step_s"] = np.asarray(step_s)
    if out["overflow"].any():
        warnings.warn(f"{int(out['overflow'].sum())} of {T} frames overflowed the carving "
                      "lists: their hulls are incomplete; size the plan for such frames "
                      "(make_tracker(..., sample_silhouettes=...), carve.sized_for)",
                      stacklevel=2)
    if getattr(seq, "joint_angles", None) is not None:
        out["rms_deg"] = rms_per_frame(out["joint_angles"], seq.joint_angles)
        out["geodesic_deg"] = geodesic_per_frame(out["joint_angles"], seq.joint_angles,
                                                 seq.joint_names)
        out["heading_error_deg"] = heading_error_deg(out["theta"], seq.root_rotation)
        out["limbs_swapped"] = limbs_swapped(out["joint_angles"], seq.joint_angles,
                                             seq.joint_names)
    return out


def _pair(estimated, true):
    e, t = np.asarray(estimated, np.float64), np.asarray(true, np.float64)
    if e.shape != t.shape or e.ndim != 2:
        raise ValueError(f"need two (T, J) arrays of one shape, got {e.shape} and {t.shape}")
    return e, t


def _quaternion(r):
    """(..., 3) rotation vectors, radians -> (..., 4) unit quaternions (w, x, y, z)."""
    a = np.linalg.norm(r, axis=-1, keepdims=True)
    scale = np.where(a > 1e-12, np.sin(a / 2) / np.maximum(a, 1e-12), 0.5)
    return np.concatenate([np.cos(a / 2), r * scale], -1)
