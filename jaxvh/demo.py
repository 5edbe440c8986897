"""`jaxvh demo`: the whole pipeline on one studio motion, with figures.

Renders a training sequence (subject 0) and a test sequence (subject 1) of a motion in
a skirt, trains a model on the first, tracks the second with M1-M5 (the orientation
matched against the training descriptors and the training subject's hulls seen by the
test's cameras), prints a table of errors and frame rates, and writes figures and
`result.json` to an output folder.
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from jaxvh import carve, evaluate, figures, model, synth, tracker
from jaxvh.cameras import project
from jaxvh.synth import mocap, skeleton

BONES = [(j.parent, i) for i, j in enumerate(skeleton.JOINTS) if j.parent >= 0]


def skeleton_world(seq, t: int, angles) -> np.ndarray:
    """(J, 3) m world joint positions of `angles` (28,) deg on the subject of `seq`,
    placed at frame t's true root position and rotation (the tracker estimates the
    local joint rotations, not the root)."""
    subj = seq.subject
    skel = skeleton.make_skeleton(subj.height, legs=subj.legs, arms=subj.arms,
                                  torso=subj.torso)
    q, h = mocap.local_rotations(np.asarray(angles)[None])
    pose = mocap.Pose(np.zeros((1, 3)), np.array([[1.0, 0, 0, 0]]), q, h)
    P, R = (np.asarray(a, np.float64) for a in skeleton.forward_kinematics(skel, pose))
    turn = seq.root_rotation[t] @ mocap.Y_UP_TO_Z_UP @ R[0, 0].T
    return seq.root_position[t] + (P[0] - P[0, 0]) @ turn.T


def skeleton_figure(seq, t: int, estimates: dict, path, camera: int = 0) -> None:
    """Skeletons (true and estimated) projected over one camera's silhouette."""
    fig, ax = plt.subplots(figsize=(6, 6))
    ax.imshow(seq.frame_silhouettes(t)[camera], cmap="gray", alpha=0.5)
    colours = {"truth": "tab:green", "M3": "tab:red", "M5": "tab:blue"}
    lo, hi = np.full(2, np.inf), np.full(2, -np.inf)
    for name, angles in [("truth", seq.joint_angles[t])] + list(estimates.items()):
        uv = np.asarray(project(seq.rig, skeleton_world(seq, t, angles))[0])[camera]
        for k, (a, b) in enumerate(BONES):
            ax.plot(uv[[a, b], 0], uv[[a, b], 1], "-", color=colours.get(name, "k"), lw=2.5,
                    label=name if k == 0 else None)
        lo, hi = np.minimum(lo, uv.min(0)), np.maximum(hi, uv.max(0))
    ax.set_xlim(lo[0] - 80, hi[0] + 80)
    ax.set_ylim(hi[1] + 80, lo[1] - 80)
    ax.legend(loc="upper right")
    ax.set_title(f"skeletons over camera {camera}, frame {t}")
    ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def error_figure(results: dict, path) -> None:
    """Per-frame RMS joint-angle error of every method."""
    fig, ax = plt.subplots(figsize=(9, 4))
    for method, r in results.items():
        ax.plot(r["rms_deg"], label=f"{method} ({np.sqrt(np.mean(r['rms_deg'] ** 2)):.2f})")
    ax.set_xlabel("frame")
    ax.set_ylabel("RMS joint-angle error (deg)")
    ax.legend(ncol=5, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def run(out: Path, *, motion: str = "dance_a", cameras: int = 8, train_frames: int = 300,
        test_frames: int = 150, gpdm_steps: int = 200, particles: int = 256,
        seed: int = 0, progress: bool = True) -> dict:
    """The demo; returns the summary written to out/result.json."""
    out.mkdir(parents=True, exist_ok=True)
    train_seq = synth.generate(motion, "loose", 8, train_frames, 0, seed, progress=progress)
    trained, summary = model.train(train_seq, model.TrainConfig(gpdm_steps=gpdm_steps),
                                   progress=progress)
    model.save(trained, out / "model.npz")
    test = synth.generate(motion, "loose", cameras, test_frames, 1, seed, progress=progress)
    # The orientation's templates: the training descriptors and the training subject's
    # hulls seen by the test's cameras (README, Orientation templates).
    train_view = (train_seq if cameras == 8 else
                  synth.generate(motion, "loose", cameras, train_frames, 0, seed,
                                 progress=progress))
    params = tracker.default_params()
    first = [test.frame_silhouettes(t) for t in range(min(10, test_frames))]
    base = tracker.make_tracker(trained, test.rig, test.grid, body_height=test.subject.height,
                                n_particles=particles, sample_silhouettes=first,
                                templates_from=train_view)
    results = {}
    for method in tracker.METHODS:
        results[method] = evaluate.run_sequence(tracker.with_method(base, method), params,
                                                jax.random.key(seed), test, progress=progress)
    table = {m: {"rms_deg": evaluate.rms_deg(r["joint_angles"], test.joint_angles),
                 "geodesic_deg": float(np.mean(r["geodesic_deg"])),
                 "heading_error_deg": float(np.median(r["heading_error_deg"])),
                 "fps": float(1.0 / np.median(r["step_s"][1:])) if len(r["step_s"]) > 1
                 else float("nan"),
                 "compile_s": float(r["step_s"][0]),
                 "nan_frames": int(np.sum(~np.isfinite(r["joint_angles"]).all(1)))}
             for m, r in results.items()}

    mid = test_frames // 2
    sil = test.frame_silhouettes(mid)
    figures.silhouettes(sil, out / "silhouettes.png", f"test subject, frame {mid}")
    hull = carve.dense_hull(base.plan, sil)     # the hull the trackers carve
    figures.hull_vs_refined(test.grid, test.refined_volume(mid), hull,
                            out / "hull_vs_refined.png")
    error_figure(results, out / "errors.png")
    skeleton_figure(test, mid, {m: results[m]["joint_angles"][mid] for m in ("M3", "M5")},
                    out / "skeleton.png")
    result = {"motion": motion, "clothing": "loose", "cameras": cameras,
              "train_frames": train_frames, "test_frames": test_frames,
              "particles": particles, "seed": seed, "orientation_templates": "training+hull",
              "training": summary, "methods": table,
              "device": str(jax.devices()[0])}
    (out / "result.json").write_text(json.dumps(result, indent=1))
    return result
