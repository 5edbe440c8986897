"""The trained bundle for one motion: what tracking (M5) and the baselines (M1-M4) need.

`train(sequence, config)` learns, from the refined volumes of a training sequence
(each descriptor taken in the body's own heading, which the mocap root gives):

- gpdm: the GPDM of the descriptors (volume latent space X, maps mu_V, sigma_V^2, mu_X);
- inverse_map: f^-1, a multivariate RVM descriptor -> volume latent;
- pose_pca: the pose eigenspace of the joint angles;
- pose_map: an RVM volume latent -> pose latent;
- direct_map (M1): an RVM descriptor -> joint angles;
- descriptor_pca, pca_pose_map (M2): descriptor PCA (dimension d) and an RVM from its
  coordinates to the pose latent.

`save` / `load` write one .npz file: the arrays, and a JSON header with the format
name and version and the tree of classes (only jaxvh's own, and a few of equinox's,
are rebuilt; nothing is unpickled).
"""

from __future__ import annotations

import dataclasses
import importlib
import io
import json
import time
import zipfile
from pathlib import Path
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

import jaxvh
from jaxvh import carve, descriptor, gpdm, pca, rvm
from jaxvh.descriptor import DescriptorConfig
from jaxvh.fileformat import check_header

FORMAT = "jaxvh-model"
VERSION = 2        # 2: GP posteriors no longer store their Cholesky factor


DYNAMICS_ORDERS = (1, 2, "auto")


def dynamics_order(text: str) -> int | str:
    """A dynamics order as typed on a command line ("1", "2" or "auto") -> 1, 2 or
    "auto"; ValueError for anything else."""
    for order in DYNAMICS_ORDERS:
        if text == str(order):
            return order
    raise ValueError(f"the dynamics order must be 1, 2 or auto, got {text!r}")


class TrainConfig(NamedTuple):
    """latent_dim: d of the GPDM (and of M2's descriptor PCA); gpdm_steps: optimiser
    budget; balanced: B-GPDM weighting; pose_cumulative: variance kept by the pose
    PCA (0.995, not the paper's 0.95: on the studio the 0.95 eigenspace alone costs
    2.1-4.7 degrees, more than direct detection errs; chosen on validation subjects);
    rvm_capacity: most active basis functions of each RVM (the summary's `rvm_full`
    names the maps that used all of them; on the studio f^-1 and the direct map do,
    and no cap, 136-210 relevance vectors, changed no validation error measurably);
    dynamics_order: the GPDM's dynamics on the last 1 (the paper's (7)) or 2 latent
    points, or "auto": fit both and keep the one of lower negative log posterior (two
    proper densities of the same latent points and descriptors, with the same
    hyperparameters); a motion that passes its poses in both directions, as a clip
    played forwards and backwards does, needs order 2 (see the README's Table 1 notes).
    A trained Model's config names the order kept."""

    latent_dim: int = 6
    gpdm_steps: int = 200
    balanced: bool = False
    pose_cumulative: float = 0.995
    rvm_capacity: int = 128
    descriptor: DescriptorConfig = DescriptorConfig()
    dynamics_order: int | str = "auto"   # last: files written before it lack it (`load`)


class Model(eqx.Module):
    """A trained motion model (see the module docstring); body_height m of the
    training subject; train_descriptors (N, D) and train_latent (N, d) for reference."""

    gpdm: gpdm.GPDM
    inverse_map: rvm.RVM
    pose_pca: pca.PCA
    pose_map: rvm.RVM
    direct_map: rvm.RVM
    descriptor_pca: pca.PCA
    pca_pose_map: rvm.RVM
    train_descriptors: jax.Array
    train_joint_angles: jax.Array
    body_height: float = eqx.field(static=True)
    joint_names: tuple = eqx.field(static=True)
    config: TrainConfig = eqx.field(static=True)
    provenance: str = eqx.field(static=True, default="{}")

    @property
    def latent_dim(self) -> int:
        return self.gpdm.X.shape[1]

    @property
    def train_latent(self) -> jax.Array:
        return self.gpdm.X


def heading(root_rotation) -> np.ndarray:
    """(T, 3, 3) pelvis axes (columns forward, left, up) -> (T,) heading, radians
    counter-clockwise from +x: the twist about the vertical of the swing-twist
    decomposition R = R_z(heading) S, S a rotation about a horizontal axis, which is
    2 atan2(q_z, q_w) = atan2(R_10 - R_01, R_00 + R_11). It is the yaw of the forward
    axis projected on the floor when the pelvis only pitches or only rolls, and,
    unlike that projection, it stays defined when the forward axis points up or down
    (a spin's deep bend; singular only for a pelvis upside down)."""
    R = np.asarray(root_rotation)
    return np.arctan2(R[:, 1, 0] - R[:, 0, 1], R[:, 0, 0] + R[:, 1, 1])


_descriptor_jit = jax.jit(descriptor.descriptor, static_argnames=("config", "soft"))


def volume_descriptor(grid: carve.Grid, occupancy, body_height: float, theta: float = 0.0,
                      config: DescriptorConfig = DescriptorConfig()):
    """Descriptor of a dense volume (bool grid.shape), rotated by theta rad: (2 n_bins,)."""
    occupancy = np.asarray(occupancy, bool)
    if not occupancy.any():
        raise ValueError("the volume is empty: no descriptor")
    # Work in the occupied box (beyond it all is empty, as dense_surface assumes) and
    # pad the point list to a power of two, so that a few compiled descriptors serve
    # every frame.
    lo = np.array([np.flatnonzero(occupancy.any(axis=tuple(a for a in range(3) if a != k)))[0]
                   for k in range(3)])
    hi = np.array([np.flatnonzero(occupancy.any(axis=tuple(a for a in range(3) if a != k)))[-1]
                   for k in range(3)]) + 1
    box = occupancy[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
    idx = np.argwhere(carve.dense_surface(box)) + lo
    counts_x = box.sum(axis=(1, 2))
    counts_y = box.sum(axis=(0, 2))
    med = [lo[k] + int(np.searchsorted(np.cumsum(c), c.sum() / 2)) for k, c in
           ((0, counts_x), (1, counts_y))]
    axis = np.asarray(grid.origin[:2]) + (np.asarray(med) + 0.5) * grid.voxel_size
    points = np.asarray(grid.origin) + (idx + 0.5) * grid.voxel_size
    size = 1 << int(np.ceil(np.log2(max(len(points), 1))))
    padded = np.zeros((size, 3), np.float32)
    padded[:len(points)] = points
    weights = (np.arange(size) < len(points)).astype(np.float32)
    return np.asarray(_descriptor_jit(padded, weights, jnp.asarray(axis, jnp.float32),
                                      body_height, theta, config=config))


def training_descriptors(sequence, config: DescriptorConfig = DescriptorConfig(),
                         progress: bool = True) -> np.ndarray:
    """(T, 2 n_bins) descriptors of a sequence's refined volumes in the body's heading."""
    theta = -heading(sequence.root_rotation)
    H = float(sequence.subject.height)
    return np.stack([volume_descriptor(sequence.grid, sequence.refined_volume(t), H,
                                       theta[t], config)
                     for t in tqdm(range(sequence.n_frames), desc="descriptors",
                                   disable=not progress, unit="frame")])


def train(sequence, config: TrainConfig = TrainConfig(), *, progress: bool = True,
          descriptors=None) -> tuple[Model, dict]:
    """Learn a Model from a training sequence; returns it and a summary dict.

    descriptors: (T, D) precomputed training descriptors (else computed from the
    sequence's refined volumes).
    """
    if config.dynamics_order not in DYNAMICS_ORDERS:
        raise ValueError(f"dynamics_order must be one of {DYNAMICS_ORDERS}, got "
                         f"{config.dynamics_order!r}")
    start = time.perf_counter()
    V = (training_descriptors(sequence, config.descriptor, progress) if descriptors is None
         else np.asarray(descriptors, np.float64))
    angles = np.asarray(sequence.joint_angles, np.float64)
    if V.shape[0] != angles.shape[0]:
        raise ValueError(f"{V.shape[0]} descriptors for {angles.shape[0]} pose frames")
    with jax.enable_x64(True):
        orders = (1, 2) if config.dynamics_order == "auto" else (config.dynamics_order,)
        gpdm_fits = {order: gpdm.fit(V, config.latent_dim, order=order,
                                     balanced=config.balanced, max_steps=config.gpdm_steps,
                                     progress=progress)
                     for order in orders}
        order = min(orders, key=lambda o: gpdm_fits[o][1].objective)
        model_gpdm, gpdm_info = gpdm_fits[order]
        X = np.asarray(model_gpdm.X, np.float64)
        pose_space = pca.fit(angles, config.pose_cumulative)
        Z = np.asarray(jax.vmap(lambda a: pca.transform(pose_space, a))(jnp.asarray(angles)))
        desc_space = pca.fit(V, n_components=config.latent_dim)
        U = np.asarray(jax.vmap(lambda v: pca.transform(desc_space, v))(jnp.asarray(V)))
        fits = {}
        for name, (inp, out) in tqdm({"inverse_map": (V, X), "pose_map": (X, Z),
                                      "direct_map": (V, angles),
                                      "pca_pose_map": (U, Z)}.items(),
                                     desc="RVMs", disable=not progress):
            fits[name] = rvm.fit(inp, out, capacity=config.rvm_capacity)
    f32 = lambda tree: jax.tree.map(
        lambda a: jnp.asarray(a, jnp.float32) if eqx.is_inexact_array(a) else a, tree)
    model = Model(
        gpdm=f32(model_gpdm), inverse_map=f32(fits["inverse_map"][0]),
        pose_pca=f32(pose_space), pose_map=f32(fits["pose_map"][0]),
        direct_map=f32(fits["direct_map"][0]), descriptor_pca=f32(desc_space),
        pca_pose_map=f32(fits["pca_pose_map"][0]),
        train_descriptors=jnp.asarray(V, jnp.float32),
        train_joint_angles=jnp.asarray(angles, jnp.float32),
        body_height=float(sequence.subject.height),
        joint_names=tuple(sequence.joint_names), config=config._replace(dynamics_order=order),
        provenance=json.dumps(dict(getattr(sequence, "provenance", {}), jaxvh=jaxvh.__version__)),
    )
    summary = {
        "frames": int(V.shape[0]), "descriptor_dim": int(V.shape[1]),
        "latent_dim": int(config.latent_dim), "dynamics_order": order,
        "gpdm_objectives": {str(o): float(f[1].objective) for o, f in gpdm_fits.items()},
        "pose_dim": int(pose_space.components.shape[0]),
        "gpdm_objective": float(gpdm_info.objective), "gpdm_steps": int(gpdm_info.steps),
        "relevance_vectors": {k: int(v[0].n_relevance) for k, v in fits.items()},
        "rvm_full": sorted(k for k, v in fits.items() if v[1].full),
        "rvm_singular": sorted(k for k, v in fits.items() if v[1].singular),
        "seconds": round(time.perf_counter() - start, 2),
    }
    return model, summary


# --- files -----------------------------------------------------------------------

_ALLOWED = ("jaxvh.", "equinox.")


def _encode(obj, arrays: dict):
    """A pytree of Modules / NamedTuples / arrays / scalars -> JSON-able header."""
    if isinstance(obj, (jax.Array, np.ndarray)):
        key = f"a{len(arrays)}"
        arrays[key] = np.asarray(obj)
        return {"array": key}
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {"class": f"{type(obj).__module__}:{type(obj).__qualname__}",
                "fields": {f.name: _encode(getattr(obj, f.name), arrays)
                           for f in dataclasses.fields(obj)}}
    if isinstance(obj, tuple) and hasattr(obj, "_fields"):
        return {"class": f"{type(obj).__module__}:{type(obj).__qualname__}",
                "tuple": [_encode(v, arrays) for v in obj]}
    if isinstance(obj, (tuple, list)):
        return {"list": [_encode(v, arrays) for v in obj], "tuple_type": type(obj).__name__}
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return {"value": obj}
    raise TypeError(f"cannot save an object of type {type(obj).__name__}")


def _class(name: str):
    module, _, qual = name.partition(":")
    if not module.startswith(_ALLOWED):
        raise ValueError(f"model file names a foreign class {name!r}")
    obj = importlib.import_module(module)
    for part in qual.split("."):
        obj = getattr(obj, part)
    return obj


def _decode(node, arrays):
    if "array" in node:
        return jnp.asarray(arrays[node["array"]])
    if "value" in node:
        return node["value"]
    if "list" in node:
        items = [_decode(v, arrays) for v in node["list"]]
        return tuple(items) if node.get("tuple_type") == "tuple" else items
    cls = _class(node["class"])
    if "tuple" in node:
        return cls(*[_decode(v, arrays) for v in node["tuple"]])
    expected = {f.name for f in dataclasses.fields(cls)}
    if set(node["fields"]) != expected:
        raise ValueError(f"{cls.__qualname__} in the file has fields {sorted(node['fields'])}, "
                         f"this jaxvh expects {sorted(expected)}")
    obj = object.__new__(cls)   # frozen dataclasses (equinox Modules): set fields directly
    for name, value in node["fields"].items():
        object.__setattr__(obj, name, _decode(value, arrays))
    return obj


def save(model: Model, path) -> None:
    """Write a Model to one .npz file (format name and version in its header)."""
    arrays: dict = {}
    header = {"format": FORMAT, "version": VERSION, "jaxvh": jaxvh.__version__,
              "tree": _encode(model, arrays)}
    buf = io.BytesIO()
    np.savez_compressed(buf, header=np.frombuffer(json.dumps(header).encode(), np.uint8),
                        **arrays)
    Path(path).write_bytes(buf.getvalue())


def load(path) -> Model:
    """Read a Model written by `save`; ValueError for a foreign, corrupt or newer file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no model file at {path}")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as err:
        raise ValueError(f"{path} is not a jaxvh model file (unreadable: {err})") from None
    try:
        header = json.loads(arrays.pop("header").tobytes().decode())
    except (KeyError, UnicodeDecodeError, json.JSONDecodeError):
        raise ValueError(f"{path} is not a jaxvh model file (no header)") from None
    check_header(header, path, FORMAT, VERSION, "model", oldest=VERSION)
    try:
        model = _decode(header["tree"], arrays)
    except (KeyError, AttributeError, TypeError, ImportError, ValueError) as err:
        raise ValueError(f"{path} is a corrupt or incompatible jaxvh model file: {err}") from None
    if not isinstance(model, Model):
        raise ValueError(f"{path} does not hold a jaxvh Model")  # noqa: TRY004 (a bad file)
    # the order its GPDM was fitted with (files written before dynamics_order lack it)
    return dataclasses.replace(model, config=model.config._replace(
        dynamics_order=model.gpdm.order))
