"""DeepMimic motion-capture clips (shipped with pybullet): loading, resampling, joint angles.

A clip file holds keyframes `[duration, root position (3), root rotation (4), chest (4),
neck (4), right hip (4), right knee (1), right ankle (4), right shoulder (4), right elbow
(1), left hip (4), left knee (1), left ankle (4), left shoulder (4), left elbow (1)]`,
quaternions w-first, in the clip's world frame: metres, **y up**, the humanoid facing +x
with its right side towards +z. Everything in this module stays in that frame (it is the
frame pybullet poses the humanoid in); `Y_UP_TO_Z_UP` maps it to jaxvh's world frame
(z up): x_z = x_y (forward), y_z = -z_y (left), z_z = y_y (up).

Quaternions here are numpy float64 arrays (..., 4) ordered (w, x, y, z).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pybullet_data

FPS = 30.0
Y_UP_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
"""(3, 3) rotation taking clip (y-up) coordinates to jaxvh world (z-up) coordinates."""

SPHERICAL = ("chest", "neck", "right_hip", "right_ankle", "right_shoulder",
             "left_hip", "left_ankle", "left_shoulder")
HINGES = ("right_knee", "right_elbow", "left_knee", "left_elbow")
CLIP_ORDER = ("chest", "neck", "right_hip", "right_knee", "right_ankle", "right_shoulder",
              "right_elbow", "left_hip", "left_knee", "left_ankle", "left_shoulder",
              "left_elbow")
"""The 12 joints in the order of a clip frame (and of `JOINT_NAMES`)."""


def _joint_names() -> tuple[str, ...]:
    names = []
    for j in CLIP_ORDER:
        names += [j] if j in HINGES else [f"{j}_{a}" for a in "xyz"]
    return tuple(names)


JOINT_NAMES = _joint_names()
"""The 28 joint angles, in clip joint order. A spherical joint gives 3 values `_x, _y, _z`:
the rotation vector (degrees) of its local rotation, in z-up body axes (x forward, y left,
z up of the parent segment at rest); a hinge (knees, elbows) gives its angle in degrees
about the URDF joint axis (the body's right; knees bend negative, elbows positive)."""


class Clip(NamedTuple):
    """A clip's keyframes, y-up clip frame.

    times: (K,) s keyframe times from 0; root_pos: (K, 3) m; root_rot: (K, 4) wxyz;
    rotations: (K, 8, 4) wxyz local rotations of `SPHERICAL`; hinges: (K, 4) rad of
    `HINGES`; loop: True iff the clip wraps ("Loop": "wrap").
    """

    name: str
    path: str
    times: np.ndarray
    root_pos: np.ndarray
    root_rot: np.ndarray
    rotations: np.ndarray
    hinges: np.ndarray
    loop: bool

    @property
    def duration(self) -> float:
        """Length of one pass through the clip, s."""
        return float(self.times[-1])


class Pose(NamedTuple):
    """Poses of T frames, y-up clip frame: root_pos (T, 3) m, root_rot (T, 4) wxyz,
    rotations (T, 8, 4) wxyz, hinges (T, 4) rad (see `Clip`)."""

    root_pos: np.ndarray
    root_rot: np.ndarray
    rotations: np.ndarray
    hinges: np.ndarray


def motions_dir() -> Path:
    """The folder of DeepMimic clips in pybullet's package data."""
    return Path(pybullet_data.getDataPath()) / "data" / "motions"


def available() -> tuple[str, ...]:
    """Short names of every shipped humanoid clip (`dance_a`, `walk`, ...)."""
    return tuple(sorted(p.stem[len("humanoid3d_"):]
                        for p in motions_dir().glob("humanoid3d_*.txt")))


# ---------------------------------------------------------------- quaternions (w, x, y, z)

def qmul(a, b):
    """Hamilton product of (..., 4) wxyz quaternions."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz,
                     aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw], -1)


def qconj(q):
    """Conjugate (inverse of a unit quaternion), (..., 4) wxyz."""
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def qlog(q):
    """(..., 4) unit wxyz -> (..., 3) rotation vector in radians (shortest rotation)."""
    q = np.where(q[..., :1] < 0, -q, q)
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2 * np.arctan2(s, q[..., :1])
    return np.where(s > 1e-12, v * angle / np.maximum(s, 1e-12), 2 * v)


def qexp(r):
    """(..., 3) rotation vector in radians -> (..., 4) unit wxyz quaternion."""
    a = np.linalg.norm(r, axis=-1, keepdims=True)
    half = a / 2
    scale = np.where(a > 1e-12, np.sin(half) / np.maximum(a, 1e-12), 0.5)
    return np.concatenate([np.cos(half), r * scale], -1)


def slerp(a, b, f):
    """Spherical linear interpolation of (..., 4) unit quaternions, f (...,) in [0, 1]."""
    f = np.asarray(f, np.float64)[..., None]
    dot = np.sum(a * b, -1, keepdims=True)
    b = np.where(dot < 0, -b, b)
    dot = np.clip(np.abs(dot), -1.0, 1.0)
    theta = np.arccos(dot)
    sin = np.sin(theta)
    near = sin < 1e-9
    wa = np.where(near, 1 - f, np.sin((1 - f) * theta) / np.where(near, 1, sin))
    wb = np.where(near, f, np.sin(f * theta) / np.where(near, 1, sin))
    out = wa * a + wb * b
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


def qrotate(q, v):
    """Rotate (..., 3) vectors by (..., 4) unit wxyz quaternions."""
    qv = np.concatenate([np.zeros(v.shape[:-1] + (1,)), v], -1)
    return qmul(qmul(q, qv), qconj(q))[..., 1:]


def qyaw(angle):
    """(...,) rad -> (..., 4) rotation about the clip's up axis (y)."""
    angle = np.asarray(angle, np.float64)
    z = np.zeros_like(angle)
    return np.stack([np.cos(angle / 2), z, np.sin(angle / 2), z], -1)


def heading(q):
    """(..., 4) root rotations -> (...,) rad yaw about y of the body's forward (+x) axis."""
    f = qrotate(q, np.broadcast_to([1.0, 0.0, 0.0], q.shape[:-1] + (3,)))
    return np.arctan2(-f[..., 2], f[..., 0])


# ---------------------------------------------------------------- loading

def load_clip(name_or_path) -> Clip:
    """A clip by short name (see `available()`) or by file path; ValueError if unknown.

    A wrapping clip is made to close exactly: the small mismatch between its last
    keyframe and its first (moved by the cycle's root displacement and heading change)
    is spread linearly in time over the cycle.
    """
    path = Path(str(name_or_path))
    if not path.is_file():
        path = motions_dir() / f"humanoid3d_{name_or_path}.txt"
        if not path.is_file():
            raise ValueError(f"unknown motion {name_or_path!r}; available clips: "
                             f"{', '.join(available())} (or a path to a DeepMimic file)")
    try:
        data = json.loads(path.read_text())
        frames = np.asarray(data["Frames"], np.float64)
    except (json.JSONDecodeError, KeyError, ValueError) as err:
        raise ValueError(f"{path} is not a DeepMimic motion file: {err}") from None
    if frames.ndim != 2 or frames.shape[1] != 44 or frames.shape[0] < 2:
        raise ValueError(f"{path}: frames have shape {frames.shape}; a humanoid clip "
                         "needs at least 2 frames of 44 values")
    if np.any(frames[:-1, 0] <= 0) or not np.all(np.isfinite(frames)):
        raise ValueError(f"{path}: frame durations must be positive and values finite")
    times = np.concatenate([[0.0], np.cumsum(frames[:-1, 0])])
    unit = lambda q: q / np.linalg.norm(q, axis=-1, keepdims=True)
    cols = {"root_pos": frames[:, 1:4], "root_rot": unit(frames[:, 4:8])}
    rotations, hinges, i = [], [], 8
    for j in CLIP_ORDER:
        if j in HINGES:
            hinges.append(frames[:, i])
            i += 1
        else:
            rotations.append(unit(frames[:, i:i + 4]))
            i += 4
    rotations, hinges = np.stack(rotations, 1), np.stack(hinges, 1)
    root_pos, root_rot = cols["root_pos"], cols["root_rot"]
    loop = str(data.get("Loop", "none")).lower() == "wrap"
    if loop:
        root_pos, root_rot, rotations, hinges = _close_loop(
            times, root_pos, root_rot, rotations, hinges)
    stem = path.stem
    name = stem.removeprefix("humanoid3d_")
    return Clip(name, str(path), times, root_pos, root_rot, rotations, hinges, loop)


def _close_loop(times, root_pos, root_rot, rotations, hinges):
    """Spread the last-vs-first keyframe mismatch over the cycle so the loop closes."""
    s = (times / times[-1])[:, None]
    d_yaw = heading(root_rot[-1]) - heading(root_rot[0])
    target_rot = qmul(qyaw(d_yaw), root_rot[0])
    fix = qlog(qmul(qconj(root_rot[-1]), target_rot))
    root_rot = qmul(root_rot, qexp(s * fix))
    root_pos = root_pos.copy()
    root_pos[:, 1] += s[:, 0] * (root_pos[0, 1] - root_pos[-1, 1])
    fix = qlog(qmul(qconj(rotations[-1]), rotations[0]))          # (8, 3)
    rotations = qmul(rotations, qexp(s[:, :, None] * fix[None]))
    hinges = hinges + s * (hinges[0] - hinges[-1])
    return root_pos, root_rot, rotations, hinges


# ---------------------------------------------------------------- sampling

def _interpolate(clip: Clip, tau) -> Pose:
    """Poses at clip-local times tau (T,) s in [0, duration], keyframe slerp / lerp."""
    k = np.clip(np.searchsorted(clip.times, tau, side="right") - 1, 0, len(clip.times) - 2)
    f = np.clip((tau - clip.times[k]) / (clip.times[k + 1] - clip.times[k]), 0.0, 1.0)
    lerp = lambda a: a[k] + f.reshape((-1,) + (1,) * (a.ndim - 1)) * (a[k + 1] - a[k])
    return Pose(lerp(clip.root_pos), slerp(clip.root_rot[k], clip.root_rot[k + 1], f),
                slerp(clip.rotations[k], clip.rotations[k + 1], f[:, None]),
                lerp(clip.hinges))


def _cycle_transform(clip: Clip):
    """Heading change (rad) and pivot points of one loop cycle, about the up axis."""
    d_yaw = heading(clip.root_rot[-1]) - heading(clip.root_rot[0])
    return d_yaw, clip.root_pos[0], clip.root_pos[-1]


def sample(clip: Clip, times) -> Pose:
    """Poses at playback times (T,) s (any real numbers).

    A wrapping clip repeats with its root carried on: cycle c is the first cycle moved
    by the rigid planar motion G^c, G taking the first keyframe's root (position and
    heading) to the last one's. Other clips play forward, then backward, and so on.
    """
    times = np.asarray(times, np.float64).reshape(-1)
    if not np.all(np.isfinite(times)):
        raise ValueError("sample times must be finite")
    T = clip.duration
    if not clip.loop:
        tau = np.mod(times, 2 * T)
        return _interpolate(clip, np.where(tau > T, 2 * T - tau, tau))
    cycle = np.floor(times / T)
    pose = _interpolate(clip, times - cycle * T)
    d_yaw, first, last = _cycle_transform(clip)
    pos, rot = pose.root_pos.copy(), pose.root_rot.copy()
    for c in np.unique(cycle):
        sel = cycle == c
        p, q, n = pos[sel], rot[sel], int(abs(c))
        for _ in range(n):  # G^c applied one cycle at a time (G^-1 for c < 0)
            if c > 0:
                p = qrotate(qyaw(d_yaw), p - first) + last
                q = qmul(qyaw(d_yaw), q)
            else:
                p = qrotate(qyaw(-d_yaw), p - last) + first
                q = qmul(qyaw(-d_yaw), q)
        p[:, 1] = pos[sel, 1]
        pos[sel], rot[sel] = p, q
    return pose._replace(root_pos=pos, root_rot=rot)


def resample(clip: Clip, n_frames: int, *, fps: float = FPS, speed: float = 1.0,
             phase: float = 0.0) -> Pose:
    """n_frames poses at `fps`, played `speed` times as fast, starting `phase` (a
    fraction of the clip's duration) into it."""
    if n_frames < 1 or not (np.isfinite(speed) and speed > 0) or not fps > 0:
        raise ValueError(f"need n_frames >= 1, speed > 0, fps > 0; got {n_frames}, "
                         f"{speed}, {fps}")
    return sample(clip, phase * clip.duration + speed * np.arange(n_frames) / fps)


def joint_angles(pose: Pose) -> np.ndarray:
    """(T, 28) degrees in the order of `JOINT_NAMES`."""
    rv = np.einsum("ij,tkj->tki", Y_UP_TO_Z_UP, qlog(pose.rotations))   # (T, 8, 3)
    cols, s, h = [], 0, 0
    for j in CLIP_ORDER:
        if j in HINGES:
            cols.append(pose.hinges[:, h:h + 1])
            h += 1
        else:
            cols.append(rv[:, s])
            s += 1
    return np.degrees(np.concatenate(cols, 1))



def mirror_angles(angles, joint_names=JOINT_NAMES) -> np.ndarray:
    """The mirror image of poses (..., J) degrees (laid out as `joint_names`) about the
    body's sagittal plane: right and left joints exchanged, and each rotation vector's
    x and z components negated (in z-up body axes, x forward and y left, reflecting y
    turns a rotation vector (x, y, z) into (-x, y, -z)); hinge angles are kept."""
    names = list(joint_names)
    angles = np.asarray(angles, np.float64)
    out = np.empty_like(angles)
    for i, name in enumerate(names):
        side, _, rest = name.partition("_")
        other = {"right": f"left_{rest}", "left": f"right_{rest}"}.get(side, name)
        sign = -1.0 if name.endswith(("_x", "_z")) else 1.0
        out[..., i] = sign * angles[..., names.index(other)]
    return out


def mirror_partners(angles, joint_names=JOINT_NAMES) -> tuple[np.ndarray, np.ndarray]:
    """Per pose of (T, J) degrees, the pose whose angles lie nearest its mirror image
    (`mirror_angles`): its index, (T,) int, and that RMS distance over the joints, (T,)
    degrees."""
    angles = np.asarray(angles, np.float64)
    mirrored = mirror_angles(angles, joint_names)
    dist = np.sqrt(np.mean((mirrored[:, None] - angles[None]) ** 2, -1))
    return dist.argmin(1), dist.min(1)


def local_rotations(angles):
    """Inverse of `joint_angles`: (T, 28) degrees -> rotations (T, 8, 4) wxyz and hinges
    (T, 4) rad, in the clip's frame and joint order (as `Pose` holds them)."""
    angles = np.radians(np.asarray(angles, np.float64))
    spherical, hinges, col = [], [], 0
    for j in CLIP_ORDER:
        if j in HINGES:
            hinges.append(angles[:, col])
            col += 1
        else:
            spherical.append(angles[:, col:col + 3] @ Y_UP_TO_Z_UP)   # z-up -> clip axes
            col += 3
    return qexp(np.stack(spherical, 1)), np.stack(hinges, 1)
