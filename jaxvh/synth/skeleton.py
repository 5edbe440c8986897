"""The DeepMimic humanoid of pybullet's `humanoid/humanoid.urdf`, scaled; forward kinematics in JAX.

The URDF is in its own units (pybullet loads it with `globalScaling=0.25` to get metres,
`REFERENCE_SCALE`) and in the clip's y-up frame: at rest every link frame is parallel to
the root's, y up along the body, x forward, z to the body's right. Joints are listed in
the URDF's (= pybullet's) order; spherical joints take the clip's local quaternions,
revolute ones (knees, elbows) an angle about their URDF axis (z).

`forward_kinematics` gives joint frames in jaxvh's z-up world: position
`Y_UP_TO_Z_UP @ p_yup` and rotation `Y_UP_TO_Z_UP @ R_yup`, which maps a link's URDF-local
(y-up) coordinates to z-up world coordinates.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pybullet_data

from jaxvh.synth import mocap

URDF = Path(pybullet_data.getDataPath()) / "humanoid" / "humanoid.urdf"
REFERENCE_SCALE = 0.25
"""URDF units to metres for the reference humanoid (pybullet's DeepMimic scaling)."""

# Segment groups scaled by a subject's proportions: joints whose offset from the parent
# belongs to the group.
LEG_JOINTS = ("right_knee", "right_ankle", "left_knee", "left_ankle")
ARM_JOINTS = ("right_elbow", "right_wrist", "left_elbow", "left_wrist")
TORSO_JOINTS = ("chest", "neck")
HEAD_TOP = 0.7 + 0.41    # URDF units above the neck joint: head sphere centre + radius
SOLE = 0.09 + 0.11       # URDF units below the ankle joint: foot box centre + half height


class Joint(NamedTuple):
    """One URDF joint: parent index (-1 = the base), offset (3,) URDF units in the
    parent's frame, kind 'fixed' | 'spherical' | 'revolute', axis (3,)."""

    name: str
    parent: int
    offset: np.ndarray
    kind: str
    axis: np.ndarray


def parse_urdf(path=URDF) -> tuple[Joint, ...]:
    """The joints of a URDF in file order (pybullet's joint indices)."""
    # pybullet's copy ends in a NUL byte, which XML parsers reject.
    root = ET.fromstring(Path(path).read_bytes().rstrip(b"\x00"))
    joints = root.findall("joint")
    child_to_index = {j.find("child").get("link"): i for i, j in enumerate(joints)}
    out = []
    for j in joints:
        origin = j.find("origin")
        xyz = np.array([float(v) for v in origin.get("xyz").split()])
        rpy = np.array([float(v) for v in origin.get("rpy", "0 0 0").split()])
        if np.any(rpy != 0):
            raise ValueError(f"{path}: joint {j.get('name')} has a rotated origin; "
                             "this skeleton supports translated joint frames only")
        axis = j.find("axis")
        axis = (np.array([float(v) for v in axis.get("xyz").split()]) if axis is not None
                else np.zeros(3))
        parent = child_to_index.get(j.find("parent").get("link"), -1)
        out.append(Joint(j.get("name"), parent, xyz, j.get("type"), axis))
    return tuple(out)


JOINTS = parse_urdf()
JOINT_INDEX = {j.name: i for i, j in enumerate(JOINTS)}


def _standing_height(factor) -> float:
    """Sole-to-head-top height, m, of the rest pose with offsets scaled by factor (J,)."""
    o = REFERENCE_OFFSETS[:, 1] * factor
    i = JOINT_INDEX
    return float(o[i["chest"]] + o[i["neck"]] - o[i["right_knee"]] - o[i["right_ankle"]]
                 + REFERENCE_SCALE * (HEAD_TOP * factor[i["neck"]]
                                      + SOLE * factor[i["right_ankle"]]))


REFERENCE_OFFSETS = np.stack([j.offset for j in JOINTS]) * REFERENCE_SCALE
REFERENCE_HEIGHT = _standing_height(np.ones(len(JOINTS)))
"""Standing height of the reference humanoid, m (about 1.62)."""


class Skeleton(NamedTuple):
    """A scaled humanoid: offsets (J, 3) m in parent frames (y-up URDF axes);
    segment_scale (J,) the factor on each offset relative to `REFERENCE_OFFSETS`
    (for the body's primitives); root_scale () the factor on clip root positions."""

    offsets: np.ndarray
    segment_scale: np.ndarray
    root_scale: float


def make_skeleton(height: float = REFERENCE_HEIGHT, *, legs: float = 1.0,
                  arms: float = 1.0, torso: float = 1.0) -> Skeleton:
    """The humanoid scaled to `height` m, with legs / arms / torso lengths multiplied by
    the given factors before the whole is rescaled to that height."""
    for n, v in (("height", height), ("legs", legs), ("arms", arms), ("torso", torso)):
        if not (np.isfinite(v) and v > 0):
            raise ValueError(f"skeleton {n} must be a positive number, got {v}")
    factor = np.ones(len(JOINTS))
    for names, f in ((LEG_JOINTS, legs), (ARM_JOINTS, arms), (TORSO_JOINTS, torso)):
        factor[[JOINT_INDEX[n] for n in names]] = f
    factor = factor * height / _standing_height(factor)
    # The root rides at hip height, which scales with the legs.
    return Skeleton(REFERENCE_OFFSETS * factor[:, None], factor,
                    float(factor[JOINT_INDEX["right_knee"]]))


def _quat_to_matrix(q):
    """(4,) wxyz unit quaternion -> (3, 3) rotation matrix."""
    w, x, y, z = q
    return jnp.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                      [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                      [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _axis_angle(axis, angle):
    """Rotation matrix of `angle` rad about a unit (3,) axis (Rodrigues)."""
    k = jnp.asarray(axis)
    Kx = jnp.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return jnp.eye(3) + jnp.sin(angle) * Kx + (1 - jnp.cos(angle)) * Kx @ Kx


def _fk_one(offsets, root_pos, root_rot, rotations, hinges):
    """One frame, y-up: -> positions (J, 3) m and rotations (J, 3, 3) of the joint frames."""
    base_R, base_p = _quat_to_matrix(root_rot), root_pos
    Rs, ps = [], []
    for i, j in enumerate(JOINTS):
        pR, pp = (base_R, base_p) if j.parent < 0 else (Rs[j.parent], ps[j.parent])
        p = pp + pR @ offsets[i]
        if j.kind == "spherical":
            R = pR @ _quat_to_matrix(rotations[mocap.SPHERICAL.index(j.name)])
        elif j.kind == "revolute":
            R = pR @ _axis_angle(j.axis, hinges[mocap.HINGES.index(j.name)])
        else:
            R = pR
        Rs.append(R)
        ps.append(p)
    return jnp.stack(ps), jnp.stack(Rs)


@jax.jit
def _fk(offsets, root_scale, root_pos, root_rot, rotations, hinges):
    A = jnp.asarray(mocap.Y_UP_TO_Z_UP, offsets.dtype)
    p, R = jax.vmap(_fk_one, in_axes=(None, 0, 0, 0, 0))(
        offsets, root_pos * root_scale, root_rot, rotations, hinges)
    return jnp.einsum("ij,tkj->tki", A, p), jnp.einsum("ij,tkjl->tkil", A, R)


def forward_kinematics(skeleton: Skeleton, pose: mocap.Pose):
    """Joint frames of T frames, z-up world: (T, J, 3) m positions, (T, J, 3, 3) rotations
    (URDF-local y-up coordinates -> world). Clip root positions are scaled by
    `skeleton.root_scale` so that the feet stay on the floor."""
    f32 = lambda a: jnp.asarray(a, jnp.float32)
    return _fk(f32(skeleton.offsets), f32(skeleton.root_scale), f32(pose.root_pos),
               f32(pose.root_rot), f32(pose.rotations), f32(pose.hinges))
