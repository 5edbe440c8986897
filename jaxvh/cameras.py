"""Pinhole cameras and camera rigs: projection, the studio rig, calibration files.

World frame: metres, z up, the floor of the capture area is the plane z = 0.
Camera frame: OpenCV's (x right, y down, z forward); a world point X maps to the
camera as R @ X + t, then through the distortion model of OpenCV
(k1, k2, p1, p2, k3) and the intrinsic matrix K to pixels (u right, v down).
"""

from __future__ import annotations

import functools
import json
from pathlib import Path

import cv2
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxvh.fileformat import check_header

N_DIST = 5  # OpenCV's (k1, k2, p1, p2, k3)


class Rig(eqx.Module):
    """A calibrated rig of C cameras that share one image size.

    K: (C, 3, 3) intrinsics in pixels; R: (C, 3, 3) world-to-camera rotations;
    t: (C, 3) world-to-camera translations in metres; dist: (C, 5) OpenCV
    distortion (k1, k2, p1, p2, k3); width, height: image size in pixels.
    """

    K: jax.Array
    R: jax.Array
    t: jax.Array
    dist: jax.Array
    width: int = eqx.field(static=True)
    height: int = eqx.field(static=True)
    distorted: bool = eqx.field(static=True, default=True)

    @property
    def n_cameras(self) -> int:
        return self.K.shape[0]

    @property
    def centres(self) -> np.ndarray:
        """(C, 3) camera centres in world metres, -R^T t."""
        return -np.einsum("cji,cj->ci", np.asarray(self.R), np.asarray(self.t))

    def subset(self, indices) -> Rig:
        """The rig made of the cameras at `indices` (in that order)."""
        idx = np.asarray(indices, dtype=int)
        if idx.ndim != 1 or idx.size == 0 or idx.min() < 0 or idx.max() >= self.n_cameras:
            raise ValueError(f"camera indices {idx.tolist()} are not a non-empty subset "
                             f"of 0..{self.n_cameras - 1}")
        return Rig(self.K[idx], self.R[idx], self.t[idx], self.dist[idx],
                   self.width, self.height, self.distorted)


def make_rig(K, R, t, dist=None, *, width: int, height: int) -> Rig:
    """Validated rig from per-camera arrays; dist defaults to no distortion.

    Raises ValueError naming the camera and the problem for wrong shapes,
    non-finite values, a singular or non-positive K, or a non-rotation R.
    """
    K, R, t = (np.asarray(a, dtype=np.float64) for a in (K, R, t))
    n = K.shape[0] if K.ndim == 3 else -1
    dist = np.zeros((max(n, 0), N_DIST)) if dist is None else np.asarray(dist, np.float64)
    if dist.ndim == 2 and dist.shape[1] < N_DIST:  # OpenCV allows 4 coefficients
        dist = np.pad(dist, ((0, 0), (0, N_DIST - dist.shape[1])))
    for name, arr, shape in (("K", K, (n, 3, 3)), ("R", R, (n, 3, 3)),
                             ("t", t, (n, 3)), ("dist", dist, (n, N_DIST))):
        if n < 1 or arr.shape != shape:
            raise ValueError(f"rig {name} has shape {arr.shape}; expected {shape} "
                             "with one entry per camera (at least one camera)")
        bad = np.flatnonzero(~np.isfinite(arr).reshape(n, -1).all(axis=1))
        if bad.size:
            raise ValueError(f"camera {int(bad[0])} has non-finite values in {name}")
    if not (isinstance(width, (int, np.integer)) and isinstance(height, (int, np.integer))
            and width > 0 and height > 0):
        raise ValueError(f"image size must be positive integers, got {width}x{height}")
    for c in range(n):
        if abs(np.linalg.det(K[c])) < 1e-9 or K[c, 0, 0] <= 0 or K[c, 1, 1] <= 0:
            raise ValueError(f"camera {c} has a singular intrinsic matrix K "
                             "(focal lengths must be positive)")
        if not np.allclose(K[c, 2], [0, 0, 1]):
            raise ValueError(f"camera {c}: the last row of K must be [0, 0, 1]")
        if (not np.allclose(R[c] @ R[c].T, np.eye(3), atol=1e-6)
                or np.linalg.det(R[c]) < 0):
            raise ValueError(f"camera {c}: R is not a rotation matrix")
    f32 = lambda a: jnp.asarray(a, jnp.float32)
    return Rig(f32(K), f32(R), f32(t), f32(dist), int(width), int(height),
               bool(np.any(dist != 0)))


def project_camera(K, R, t, dist, points, distorted: bool = True):
    """Pixels of world points in one camera: (N, 3) metres -> (N, 2) px, (N,) depth m.

    `distorted=False` skips the distortion model (a static shortcut for dist = 0).
    """
    # Written out elementwise: a (N, 3) x (3, 3) matmul is far slower on XLA's CPU.
    px, py, pz = points[:, 0], points[:, 1], points[:, 2]
    x, y, z = (R[i, 0] * px + R[i, 1] * py + R[i, 2] * pz + t[i] for i in range(3))
    safe_z = jnp.where(jnp.abs(z) > 1e-9, z, 1e-9)
    x, y = x / safe_z, y / safe_z
    if not distorted:
        return jnp.stack([K[0, 0] * x + K[0, 1] * y + K[0, 2], K[1, 1] * y + K[1, 2]], -1), z
    k1, k2, p1, p2, k3 = dist
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    u = K[0, 0] * xd + K[0, 1] * yd + K[0, 2]  # K[0, 1]: skew, which OpenCV leaves 0
    v = K[1, 1] * yd + K[1, 2]
    return jnp.stack([u, v], axis=-1), z


def project(rig: Rig, points):
    """Pixels of world points in every camera: (N, 3) m -> (C, N, 2) px, (C, N) depth m."""
    one = functools.partial(project_camera, distorted=rig.distorted)
    return jax.vmap(one, in_axes=(0, 0, 0, 0, None))(
        rig.K, rig.R, rig.t, rig.dist, jnp.asarray(points, rig.K.dtype))


def look_at(centre, target, up=(0.0, 0.0, 1.0)):
    """World-to-camera (R, t) of a camera at `centre` looking at `target` (metres)."""
    centre, target, up = (np.asarray(a, np.float64) for a in (centre, target, up))
    forward = target - centre
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-9:
        raise ValueError("look_at: the viewing direction is parallel to `up`")
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    R = np.stack([right, down, forward])
    return R, -R @ centre


def studio_rig(n_cameras: int = 8, *, width: int = 1024, height: int = 768,
               radius: float = 3.6, camera_height: float = 2.6,
               target=(0.0, 0.0, 0.9), focal_px: float = 760.0,
               start_azimuth_deg: float = 22.5) -> Rig:
    """The capture studio: `n_cameras` roof-mounted on a ring, looking at `target`.

    Cameras stand at azimuths start + k * 360 / n degrees on a circle of `radius`
    metres at `camera_height` metres. `studio_rig(8).subset(FOUR_OF_EIGHT)` is
    the paper's 4-camera setting (every second camera, 90 degrees apart).
    The defaults see all of `jaxvh.carve.studio_grid()` from every camera.
    """
    if int(n_cameras) != n_cameras or n_cameras < 1:
        raise ValueError(f"the studio needs a positive whole number of cameras, got {n_cameras}")
    n_cameras = int(n_cameras)
    K = np.array([[focal_px, 0, (width - 1) / 2], [0, focal_px, (height - 1) / 2], [0, 0, 1]])
    Rs, ts = [], []
    for k in range(n_cameras):
        a = np.deg2rad(start_azimuth_deg + 360.0 * k / n_cameras)
        R, t = look_at([radius * np.cos(a), radius * np.sin(a), camera_height], target)
        Rs.append(R)
        ts.append(t)
    return make_rig(np.repeat(K[None], n_cameras, 0), np.stack(Rs), np.stack(ts),
                    width=width, height=height)


def evenly_spaced(n_cameras: int, n: int) -> tuple[int, ...]:
    """Indices of n of a ring of n_cameras, evenly spaced: every (n_cameras / n)-th from 0."""
    if int(n) != n or n < 1 or n_cameras % n:
        raise ValueError(f"{n} cameras are not an evenly spaced subset of {n_cameras}: "
                         f"the count must divide {n_cameras}")
    return tuple(range(0, n_cameras, n_cameras // int(n)))


FOUR_OF_EIGHT = evenly_spaced(8, 4)
"""Indices of the paper's 4-camera setting within the 8-camera studio rig: (0, 2, 4, 6)."""


def _rig_arrays(rig: Rig) -> dict:
    return {k: np.asarray(getattr(rig, k), np.float64) for k in ("K", "R", "t", "dist")}


def save_json(rig: Rig, path) -> None:
    """Write a rig as JSON: image size and per-camera K, R, t, dist lists."""
    arrays = _rig_arrays(rig)
    cams = [{k: arrays[k][c].tolist() for k in arrays} for c in range(rig.n_cameras)]
    Path(path).write_text(json.dumps(
        {"format": "jaxvh-rig", "version": 1, "width": rig.width, "height": rig.height,
         "cameras": cams}, indent=1))


def load_json(path) -> Rig:
    """Read a rig written by `save_json`; a clear ValueError for a foreign file."""
    try:
        data = json.loads(Path(path).read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path} is not a JSON rig file: {err}") from None
    check_header(data, path, "jaxvh-rig", 1, "rig")
    cams = data["cameras"]
    stack = lambda k: np.array([c[k] for c in cams], np.float64)
    return make_rig(stack("K"), stack("R"), stack("t"), stack("dist"),
                    width=data["width"], height=data["height"])


def save_opencv_yaml(rig: Rig, path) -> None:
    """Write a rig with cv2.FileStorage in the layout `load_opencv_yaml` reads."""
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("n_cameras", rig.n_cameras)
    fs.write("image_width", rig.width)
    fs.write("image_height", rig.height)
    arrays = _rig_arrays(rig)
    for c in range(rig.n_cameras):
        fs.write(f"camera_matrix_{c}", arrays["K"][c])
        fs.write(f"distortion_coefficients_{c}", arrays["dist"][c][None])
        fs.write(f"R_{c}", arrays["R"][c])
        fs.write(f"T_{c}", arrays["t"][c][:, None])
    fs.release()


def load_opencv_yaml(path) -> Rig:
    """Read an OpenCV calibration file (cv2.FileStorage YAML or XML).

    Layout: `n_cameras`, `image_width`, `image_height`, and per camera c the
    matrices `camera_matrix_c` (3x3), `distortion_coefficients_c` (4, 5 or more
    values; the first five are used), `R_c` (3x3 rotation, or a 3-vector
    Rodrigues rotation) and `T_c` (3 values, metres).
    """
    if not Path(path).is_file():
        raise FileNotFoundError(f"no calibration file at {path}")
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    try:
        n = fs.getNode("n_cameras")
        if n.empty():
            raise ValueError(f"{path}: no 'n_cameras' entry; not a jaxvh/OpenCV rig file")
        n = int(n.real())

        def mat(name):
            node = fs.getNode(name)
            if node.empty():
                raise ValueError(f"{path}: missing entry '{name}'")
            return np.asarray(node.mat(), np.float64)

        K, R, t, dist = [], [], [], []
        for c in range(n):
            K.append(mat(f"camera_matrix_{c}"))
            r = mat(f"R_{c}")
            R.append(cv2.Rodrigues(r.reshape(3))[0] if r.size == 3 else r)
            t.append(mat(f"T_{c}").reshape(3))
            d = mat(f"distortion_coefficients_{c}").ravel()[:N_DIST]
            dist.append(np.pad(d, (0, N_DIST - d.size)))
        width = int(fs.getNode("image_width").real())
        height = int(fs.getNode("image_height").real())
    finally:
        fs.release()
    return make_rig(np.stack(K), np.stack(R), np.stack(t), np.stack(dist),
                    width=width, height=height)
