"""The synthetic capture studio: mocap, skeleton, body, clothing, rendering, sequences.

`generate(motion, clothing, n_cameras, frames, subject, seed)` plays a DeepMimic clip
(`jaxvh.synth.mocap`) on a subject's skeleton (`skeleton`) and body (`body`), in tight
clothing or a skirt, in front of the studio rig, and returns a `Sequence`: exact
silhouettes (`render`), joint angles, root pose, and the true geometry, whose
voxelisation on the carving grid is the refined volume. `save` / `load` write and read
it as one compressed .npz that loads back bit-exactly.

The studio keeps the subject in its capture area like a treadmill: the clip's root
translation carries on in `mocap`, and here its horizontal drift (a moving average over
one clip cycle) is subtracted, so a walk stays in place while its sway remains.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np
from tqdm.auto import tqdm

import jaxvh
from jaxvh.cameras import Rig, make_rig, studio_rig
from jaxvh.carve import Grid, studio_grid
from jaxvh.fileformat import check_header
from jaxvh.synth import body, mocap, render, skeleton

FORMAT = "jaxvh-sequence"
VERSION = 1
CLOTHING = ("tight", "loose")
GRID_SIZE = (2.0, 2.0, 2.4)   # m: the studio's capture area, tall enough for raised arms
WARMUP_S = 1.0                # s of motion played before frame 0 to settle the skirt


class Subject(NamedTuple):
    """A subject: height m; girth, legs, arms, torso factors (1 = reference build);
    playback speed factor; phase (fraction of the clip) at frame 0; skirt parameters."""

    height: float
    girth: float
    legs: float
    arms: float
    torso: float
    speed: float
    phase: float
    skirt: body.Skirt


def make_subject(k: int = 0, seed: int = 0) -> Subject:
    """Subject k of a seed (k = 0: the training subject, 1..5: the test subjects).

    Height 1.65 m +- 10 %, girth 0.9-1.15, limb and torso lengths +- 6 %, playback
    speed 0.85-1.15, any phase, skirt radii +- 12 % and length and dynamics varied.
    """
    if int(k) != k or k < 0:
        raise ValueError(f"subject index must be a non-negative integer, got {k}")
    rng = np.random.default_rng([int(seed), int(k)])
    u = lambda lo, hi: float(rng.uniform(lo, hi))
    d = body.Skirt()
    skirt = body.Skirt(waist_height=d.waist_height, waist_radius=d.waist_radius * u(0.9, 1.1),
                       hem_radius=d.hem_radius * u(0.88, 1.12),
                       below_knee=u(0.08, 0.22), frequency=u(1.1, 1.5),
                       damping=u(0.25, 0.45), leg_pull=d.leg_pull,
                       flare=d.flare * u(0.8, 1.2), flare_time=d.flare_time)
    return Subject(height=1.65 * u(0.9, 1.1), girth=u(0.9, 1.15), legs=u(0.94, 1.06),
                   arms=u(0.94, 1.06), torso=u(0.94, 1.06), speed=u(0.85, 1.15),
                   phase=u(0.0, 1.0), skirt=skirt)


class Sequence(NamedTuple):
    """A synthetic multi-view sequence of T frames and C cameras.

    packed_silhouettes: (T, C, H, ceil(W / 8)) uint8, np.packbits along the rows;
    joint_angles: (T, 28) degrees in the order of `joint_names`;
    root_position: (T, 3) m, z-up world (treadmilled); root_rotation: (T, 3, 3) the
      pelvis' axes (columns: forward, left, up) in the world;
    joints: (T, J, 3) m world positions of the skeleton's joints (`skeleton.JOINTS`);
    geometry: the true body (and skirt) primitives of every frame;
    rig, grid: the cameras and the carving grid; subject: its parameters;
    provenance: dict of clip, motion, clothing, seed, subject index, jaxvh version.
    """

    packed_silhouettes: np.ndarray
    joint_angles: np.ndarray
    root_position: np.ndarray
    root_rotation: np.ndarray
    joints: np.ndarray
    geometry: body.Geometry
    rig: Rig
    grid: Grid
    subject: Subject
    provenance: dict

    joint_names = mocap.JOINT_NAMES

    @property
    def n_frames(self) -> int:
        return self.packed_silhouettes.shape[0]

    @property
    def silhouettes(self) -> np.ndarray:
        """(T, C, H, W) bool (unpacked on every access: 0.24 GB per 100 frames x 8 cameras)."""
        return np.unpackbits(self.packed_silhouettes, axis=-1,
                             count=self.rig.width).astype(bool)

    def frame_silhouettes(self, t: int) -> np.ndarray:
        """(C, H, W) bool silhouettes of frame t."""
        return np.unpackbits(self.packed_silhouettes[t], axis=-1,
                             count=self.rig.width).astype(bool)

    def refined_volume(self, t: int) -> np.ndarray:
        """The true geometry of frame t voxelised on `grid`: bool grid.shape."""
        if not 0 <= t < self.n_frames:
            raise ValueError(f"frame {t} is not in 0..{self.n_frames - 1}")
        return body.voxelise(self.geometry, self.grid, t)


def _moving_average(x, window: int):
    """(T, d) -> (T - window + 1, d) means of `window` consecutive rows."""
    c = np.cumsum(np.concatenate([np.zeros((1, x.shape[1])), x]), 0)
    return (c[window:] - c[:-window]) / window


def generate(motion, clothing: str = "tight", n_cameras: int = 8, frames: int = 300,
             subject: int | Subject = 0, seed: int = 0, *, progress: bool = True) -> Sequence:
    """Render `frames` frames (30 fps) of `motion` (a clip name or path) played by a
    subject (an index for `make_subject(subject, seed)`, or a Subject) in `clothing`
    ("tight" | "loose") before `n_cameras` cameras on the studio's ring (`studio_rig`;
    a count that divides 8 gives exactly the 8-camera rig's evenly spaced subset)."""
    if clothing not in CLOTHING:
        raise ValueError(f"clothing must be one of {CLOTHING}, got {clothing!r}")
    if int(frames) != frames or frames < 1:
        raise ValueError(f"frames must be a positive integer, got {frames}")
    rig = studio_rig(n_cameras)
    clip = mocap.load_clip(motion)
    subj = subject if isinstance(subject, Subject) else make_subject(subject, seed)
    geometry, angles, root_p, root_R, joints = _play(clip, subj, clothing, int(frames))
    packed = np.zeros((frames, rig.n_cameras, rig.height, (rig.width + 7) // 8), np.uint8)
    chunk = 25
    with tqdm(total=frames, desc=f"synth {clip.name} {clothing} x{n_cameras}",
              unit="frame", disable=not progress) as bar:
        for t0 in range(0, frames, chunk):
            part = body.Geometry(*(a[t0:t0 + chunk] for a in geometry))
            proj = render.project_contours(rig, part)
            for t in range(part.n_frames):
                for c in range(rig.n_cameras):
                    img = render.rasterise(render.frame_polygons(proj, c, t),
                                           rig.width, rig.height)
                    packed[t0 + t, c] = np.packbits(img, axis=-1)
                bar.update(1)
    provenance = {"clip": clip.name, "clip_file": Path(clip.path).name, "loop": clip.loop,
                  "clothing": clothing, "n_cameras": int(n_cameras), "frames": int(frames),
                  "fps": mocap.FPS,
                  "subject": "custom" if isinstance(subject, Subject) else int(subject),
                  "seed": int(seed), "jaxvh_version": jaxvh.__version__}
    return Sequence(packed, angles, root_p, root_R, joints, geometry, rig,
                    studio_grid(0.01, GRID_SIZE), subj, provenance)


def _play(clip: mocap.Clip, subj: Subject, clothing: str, frames: int):
    """Geometry, (T, 28) angles, (T, 3) root position, (T, 3, 3) root rotation and
    (T, J, 3) joints of `frames` frames: warm-up and half a cycle of padding are
    played around them for the skirt and the treadmill, then cut away."""
    cycle = max(round(clip.duration * mocap.FPS / subj.speed), 1)
    before = round(WARMUP_S * mocap.FPS) + cycle // 2
    after = cycle - 1 - cycle // 2
    times = (subj.phase * clip.duration
             + subj.speed * np.arange(-before, frames + after) / mocap.FPS)
    pose = mocap.sample(clip, times)
    skel = skeleton.make_skeleton(subj.height, legs=subj.legs, arms=subj.arms,
                                  torso=subj.torso)
    P, R = (np.asarray(a, np.float64) for a in skeleton.forward_kinematics(skel, pose))
    drift = _moving_average(P[:, 0, :2], cycle)           # centred on row i + cycle // 2
    drift = np.concatenate([np.repeat(drift[:1], cycle // 2, 0), drift,
                            np.repeat(drift[-1:], after, 0)])
    P[:, :, :2] -= drift[:, None]
    shape = body.BodyShape(subj.girth)
    geometry = body.body_geometry(skel, shape, P, R)
    if clothing == "loose":
        geometry = geometry._replace(frusta=body.skirt_frusta(skel, shape, subj.skirt, P, R))
    keep = slice(before, before + frames)
    geometry = body.Geometry(*(a[keep] for a in geometry))
    angles = mocap.joint_angles(mocap.Pose(*(a[keep] for a in pose)))
    root_R = R[keep, 0] @ mocap.Y_UP_TO_Z_UP.T        # body axes (z-up convention) -> world
    return geometry, angles, P[keep, 0], root_R, P[keep]


# ---------------------------------------------------------------- files

def save(seq: Sequence, path) -> None:
    """Write a sequence to one compressed .npz (silhouettes bit-packed; refined volumes
    as their exact primitive geometry, voxelised again on load)."""
    rig = {f"rig_{k}": np.asarray(getattr(seq.rig, k)) for k in ("K", "R", "t", "dist")}
    subject = seq.subject._replace(skirt=seq.subject.skirt._asdict())._asdict()
    meta = {"format": FORMAT, "version": VERSION, "width": seq.rig.width,
            "height": seq.rig.height, "grid": {"origin": seq.grid.origin,
                                               "voxel_size": seq.grid.voxel_size,
                                               "shape": seq.grid.shape},
            "subject": subject, "provenance": seq.provenance,
            "joint_names": list(seq.joint_names)}
    with open(path, "wb") as f:
        np.savez_compressed(
            f, meta=np.frombuffer(json.dumps(meta).encode(), np.uint8),
            packed_silhouettes=seq.packed_silhouettes, joint_angles=seq.joint_angles,
            root_position=seq.root_position, root_rotation=seq.root_rotation,
            joints=seq.joints, **{f"geometry_{k}": v for k, v in seq.geometry._asdict().items()},
            **rig)


def load(path) -> Sequence:
    """Read a sequence written by `save`; ValueError for a foreign or newer file."""
    if not Path(path).is_file():
        raise FileNotFoundError(f"no sequence file at {path}")
    try:
        data = np.load(path, allow_pickle=False)
        meta = json.loads(data["meta"].tobytes().decode())
    except (ValueError, KeyError, OSError) as err:
        raise ValueError(f"{path} is not a jaxvh sequence file: {err}") from None
    check_header(meta, path, FORMAT, VERSION, "sequence")
    rig = make_rig(data["rig_K"], data["rig_R"], data["rig_t"], data["rig_dist"],
                   width=meta["width"], height=meta["height"])
    g = meta["grid"]
    s = meta["subject"]
    subject = Subject(**{**s, "skirt": body.Skirt(**s["skirt"])})
    geometry = body.Geometry(*(data[f"geometry_{k}"] for k in body.Geometry._fields))
    return Sequence(data["packed_silhouettes"], data["joint_angles"], data["root_position"],
                    data["root_rotation"], data["joints"], geometry, rig,
                    Grid(tuple(g["origin"]), g["voxel_size"], tuple(g["shape"])),
                    subject, meta["provenance"])


def synth_command(motion: str, clothing: str = "tight", cameras: int = 8,
                  frames: int = 300, subject: int = 0, seed: int = 0,
                  out="sequence.npz", progress: bool = True) -> dict:
    """`jaxvh synth`: generate a sequence, save it to `out`; returns a summary dict
    (path, frames, cameras, seconds, bytes) that the CLI prints."""
    start = time.perf_counter()
    seq = generate(motion, clothing, cameras, frames, subject, seed, progress=progress)
    save(seq, out)
    return {"path": str(out), "motion": seq.provenance["clip"], "clothing": clothing,
            "frames": int(frames), "cameras": int(cameras), "subject": int(subject),
            "seed": int(seed), "seconds": round(time.perf_counter() - start, 2),
            "bytes": Path(out).stat().st_size}
