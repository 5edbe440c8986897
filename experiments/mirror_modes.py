"""Is the swapped phase a second mode the hull supports? Two candidate mirror images
of the detection f^-1(v), measured on the frames where the detection (M3) has the
legs swapped left for right and on the others.

    python experiments/mirror_modes.py DIR [DIR ...] [--cells walking-crawl-loose-c8,...]
        [--figure-cell walking-crawl-loose-c8] [--out mirror_modes.png] [--json]

Each DIR is a `jaxvh table1` output folder with M3 tracks of its test subjects (its
models and configuration are read from it; the subjects are rendered again). Per frame,
with v the hull's descriptor at the track's orientation and a = f^-1(v) its detection:

- **descriptor mirror**: b = f^-1 of v reflected about the body's sagittal plane
  (`mirror_descriptor`: azimuth bin k <-> n_azimuth - 1 - k, the bins being measured
  from the body's forward axis);
- **pose mirror**: b = the training latent point whose pose lies nearest the mirror
  image (`jaxvh.synth.mocap.mirror_angles`) of the pose of a's nearest training point, plus a's offset
  from that point (`jaxvh.synth.mocap.mirror_partners`);
- **pose mirror, refined**: the pose mirror refined on v (`gpdm.invert` from it), the
  local minimum of the residual in the mirror image's basin;
- **true basin** (an oracle, not a mode a tracker could build): b = the refinement on
  v (`gpdm.invert`) of x*, the latent point whose pose lies nearest the true pose
  (`latent_calibration.oracle_latent`), the local minimum of the residual in the true
  pose's basin. Where r_b > r_a, the observation model itself prefers the detection's
  (swapped) phase to the truth's.

Per candidate: its pose's RMS error against a's, the ratio r_b / r_a of the
observation model's weighted squared residuals |W (v - mu_V(x))|^2, and the log weight
the mode would have beside f^-1(v) under the tracker's own adaptive likelihood,
-(r_b - r_a) / (2 nu_scale s^2) with s^2 = r_a / (D - d) (the quadratic expansion of
r around a that `tracker.likelihood_width` rests on). A second likelihood mode can
keep a tracker off the swapped phase only if, where the detection swaps, the mode is
the better pose and the hull does not rule it out.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import table1
from latent_calibration import oracle_latent
from tqdm import tqdm

from jaxvh import evaluate, gpdm, tracker
from jaxvh.descriptor import DescriptorConfig
from jaxvh.synth import mocap


def mirror_descriptor(v, config: DescriptorConfig = DescriptorConfig()):
    """A descriptor (D,) of a volume reflected about the vertical plane through the axis
    along the orientation's forward (+x) axis: azimuth bin k <-> n_azimuth - 1 - k."""
    halves = v.reshape(2, config.n_height, config.n_azimuth)
    return halves[..., ::-1].reshape(-1)


CANDIDATES = ("desc", "pose", "refined", "truth")


@eqx.filter_jit
def _frame(tr: tracker.Tracker, silhouettes, k, a, b_pose, truth, train_poses):
    """r_a and, per candidate (descriptor mirror, pose mirror, it refined, true basin),
    (r_b, pose of b), given the true joint angles truth (J,) and the training poses (N, J)."""
    m = tr.model
    V, _, _ = tracker._observe(tr, silhouettes)
    v = V[k]
    b_desc = tracker.inverse(m, mirror_descriptor(v, m.config.descriptor), tr.inverse)
    b_refined = gpdm.invert(m.gpdm, v, b_pose)
    nearest = jnp.argsort(jnp.sum((train_poses - truth) ** 2, 1))[:4]
    starts = jnp.concatenate([m.train_latent[nearest], a[None]])
    b_truth = gpdm.invert(m.gpdm, v, oracle_latent(m, truth, starts))
    r = lambda x: jnp.sum(gpdm.weighted_residual(m.gpdm, x, v) ** 2)
    return r(a), [(r(b), tracker.pose_from_latent(m, b))
                  for b in (b_desc, b_pose, b_refined, b_truth)]


def cell_frames(folder: Path, cell: str, sequences: dict) -> dict:
    """Per frame of the cell's test subjects: M3's legs swapped (1, 0, NaN), the RMS
    error of a and of each candidate (degrees), r_b / r_a and the log weight of each;
    and per training frame, partner_deg (`mocap.mirror_partners`' distances)."""
    cfg = json.loads((folder / "table1.json").read_text())["config"]
    motion, clip, clothing, cams = cell.split("-")
    cams = int(cams[1:])
    m, _, _ = table1.trained_model(folder, motion, clip, clothing, cfg["train_frames"],
                                   cfg["train_seed"], cfg["dynamics_order"])
    train_views = table1.studio_views(clip, clothing, cfg["train_frames"], 0,
                                      cfg["train_seed"], [cams])
    train = train_views[cams]
    partners, partner_deg = mocap.mirror_partners(train.joint_angles, train.joint_names)
    X = np.asarray(m.gpdm.X)
    train_poses = jax.vmap(lambda x: tracker.pose_from_latent(m, x))(m.train_latent)
    base = tracker.Tracker(m, table1.sized_plans(train_views)[cams],
                           jnp.float32(m.body_height), inverse=cfg["inverse"])
    D, d = m.train_descriptors.shape[1], m.latent_dim
    nu_scale = cfg["params"]["nu_scale"]
    rows = {k: [] for k in ("swapped", "err_a") + tuple(
        f"{q}_{c}" for q in ("err", "ratio", "logw") for c in CANDIDATES)}
    for seq_name in sorted(s for s in sequences if s.startswith(cell + "-s")):
        subject = int(seq_name.rsplit("-s", 1)[1])
        with np.load(sequences[seq_name]["M3"]) as f:
            track = dict(f)
        seq = table1.studio_views(clip, clothing, cfg["frames"], subject, cfg["seed"],
                                  [cams])[cams]
        tr = dataclasses.replace(base, body_height=jnp.float32(seq.subject.height))
        steps = np.round(track["theta"] / (2 * np.pi / tr.n_candidates)).astype(int)
        for t in tqdm(range(seq.n_frames), desc=seq_name, leave=False):
            a = track["latent"][t]
            near = int(np.argmin(np.sum((X - a) ** 2, 1)))
            b_pose = X[partners[near]] + (a - X[near])
            truth = seq.joint_angles[t:t + 1]
            r_a, modes = jax.device_get(_frame(
                tr, jnp.asarray(seq.frame_silhouettes(t)), steps[t] % tr.n_candidates,
                jnp.float32(a), jnp.float32(b_pose), jnp.float32(truth[0]), train_poses))
            rows["swapped"].append(track["limbs_swapped"][t, 0])
            rows["err_a"].append(track["rms_deg"][t])
            for name, (r_b, pose) in zip(CANDIDATES, modes):
                rows[f"err_{name}"].append(evaluate.rms_per_frame(pose[None], truth)[0])
                rows[f"ratio_{name}"].append(r_b / r_a)
                rows[f"logw_{name}"].append(-(r_b - r_a) * (D - d) / (2 * nu_scale * r_a))
    return {"partner_deg": partner_deg} | {k: np.asarray(v, np.float64)
                                           for k, v in rows.items()}


def summary(frames: dict) -> dict:
    """Per frame class (M3's legs swapped, or not) and candidate: frames, the RMS error
    of a and of the candidate, the share of frames where the candidate errs less, the
    median r_b / r_a and the share of frames whose mode weight is at least 0.05 (only
    the count where a class has no frame); and the median over the training frames of
    the distance from a mirrored pose to its partner, mirror_partner_deg."""
    out = {"mirror_partner_deg": round(float(np.median(frames["partner_deg"])), 2)}
    for label, flag in (("swapped", 1.0), ("straight", 0.0)):
        sel = frames["swapped"] == flag
        if not sel.any():
            out[label] = {"frames": 0}
            continue
        row = {"frames": int(sel.sum()),
               "rms_a": round(float(np.sqrt(np.mean(frames["err_a"][sel] ** 2))), 2)}
        for name in CANDIDATES:
            err = frames[f"err_{name}"][sel]
            row[name] = {
                "rms": round(float(np.sqrt(np.mean(err ** 2))), 2),
                "better_pct": round(float(100 * np.mean(err < frames["err_a"][sel])), 1),
                "median_ratio": round(float(np.median(frames[f"ratio_{name}"][sel])), 2),
                "weight_over_5pct": round(float(100 * np.mean(
                    frames[f"logw_{name}"][sel] > np.log(0.05))), 1)}
        out[label] = row
    return out


def ratio_bins(frames: dict, n: int = 50) -> np.ndarray:
    """(n + 1,) histogram edges over log10 r_b / r_a of every candidate: -0.5 to 2, or
    wider to hold every frame's ratio."""
    ratios = np.log10(np.concatenate([frames[f"ratio_{c}"] for c in CANDIDATES]))
    return np.linspace(min(-0.5, ratios.min()), max(2.0, ratios.max()), n + 1)


def figure(frames: dict, cell: str, path: Path) -> None:
    """Histograms of log10(r_b / r_a) of every candidate, swapped and straight frames."""
    fig, axes = plt.subplots(2, 2, figsize=(10, 6), sharex=True, sharey=True)
    axes = axes.ravel()
    bins = ratio_bins(frames)
    titles = ("descriptor mirror", "pose mirror", "pose mirror refined", "true basin (oracle)")
    for ax, name, title in zip(axes, CANDIDATES, titles):
        for label, flag in (("M3 legs swapped", 1.0), ("M3 legs straight", 0.0)):
            sel = frames["swapped"] == flag
            ax.hist(np.log10(frames[f"ratio_{name}"][sel]), bins=bins, density=True,
                    alpha=0.6, label=f"{label} ({int(sel.sum())})")
        ax.axvline(0, color="k", lw=0.8)
        ax.set_xlabel("log10 r_b / r_a (residual of the mode over f^-1's)")
        ax.set_title(f"{cell}: {title}", fontsize=9)
    for ax in axes[::2]:
        ax.set_ylabel("density")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folders", nargs="+", type=Path, help="table1 output folders")
    ap.add_argument("--cells", default=None,
                    help="motion-clip-clothing-cC,... (default: every cell with M3 tracks)")
    ap.add_argument("--figure-cell", default=None, help="default: the first cell")
    ap.add_argument("--out", type=Path, default=Path("mirror_modes.png"))
    ap.add_argument("--json", action="store_true", help="print the result as JSON last")
    args = ap.parse_args(argv)
    wanted = set(filter(None, (args.cells or "").split(",")))
    todo = []
    for folder in args.folders:
        if not (folder / "table1.json").is_file():
            ap.error(f"{folder} is not a table1 output folder (no table1.json)")
        sequences = {s: by for s, by in table1.saved_tracks(folder).items() if "M3" in by}
        todo += [(folder, cell, sequences) for cell in sorted({s.rsplit("-s", 1)[0]
                                                               for s in sequences})
                 if not wanted or cell in wanted]
    missing = (wanted | {args.figure_cell} - {None}) - {cell for _, cell, _ in todo}
    if missing or not todo:
        ap.error(f"no M3 tracks of {sorted(missing) or 'any cell'} in the folders given")
    drawn = args.figure_cell or todo[0][1]
    result = {}
    for folder, cell, sequences in todo:
        frames = cell_frames(folder, cell, sequences)
        result[cell] = summary(frames)
        if cell == drawn:
            figure(frames, cell, args.out)
    print(f"{'cell':28s} {'frames':8s} {'n':>4s} {'rms a':>6s} | {'mode':7s} {'rms':>6s} "
          f"{'better%':>7s} {'r_b/r_a':>7s} {'w>5%':>5s}")
    for cell, by in result.items():
        for label, row in ((k, r) for k, r in by.items() if k != "mirror_partner_deg"):
            for name in CANDIDATES if row["frames"] else ():
                c = row[name]
                print(f"{cell:28s} {label:8s} {row['frames']:4d} {row['rms_a']:6.2f} | "
                      f"{name:7s} {c['rms']:6.2f} {c['better_pct']:7.1f} "
                      f"{c['median_ratio']:7.2f} {c['weight_over_5pct']:5.1f}")
        print(f"{cell:28s} the pose mirror's partner lies a median "
              f"{by['mirror_partner_deg']:.2f} degrees from the mirrored training pose")
    print(f"figure of {drawn} -> {args.out}")
    if args.json:
        print(json.dumps({"cells": result, "figure": {"cell": drawn, "path": str(args.out)}}))
    return result


if __name__ == "__main__":
    main()
