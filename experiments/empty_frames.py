"""Do empty frames break a track? Each test track run twice, unbroken and with empty
silhouettes at a few frames, and how soon the broken track is back.

Per clip, camera count, subject and method (M4, M5 by default): the subject's
`--frames`-frame track as `jaxvh table1` runs it (its models, carving lists, tracker
defaults, orientation templates and mirror mode, `--orientation-templates` and
`--mirror-mode` as table1's; M5's w_input the tracker's 0.1), and the same track, with the same
random key, after the silhouettes of `--gap-length` frames from each frame of
`--blank` were emptied (every pixel 0: no hull). Reported per gap: the broken
track's per-frame RMS joint-angle error minus the unbroken track's (the excess) on
the `--window` frames after the gap, and the frames until the excess is within
`--tolerance` degrees for `--hold` frames in a row (counted from the first frame
after the gap; None when not within the window); per track whether every estimate
is finite and whether the frames marked unusable (`Estimate.valid` false) are
exactly the emptied ones (`lost_exactly_the_empty_frames`). A PNG
plots both error curves of the first clip's first track.

    python experiments/empty_frames.py --clips dance=dance_b,walking=run --json

Models are trained or read from OUT/models/ as `jaxvh table1` does, so a table1 run's
OUT serves.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib
import numpy as np
import table1
from tqdm.auto import tqdm

from jaxvh import evaluate, tracker

matplotlib.use("Agg")
import matplotlib.pyplot as plt


def parse_args(argv):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clips", default="dance=dance_a,exercise=jump,walking=walk")
    ap.add_argument("--subjects", default="1,2", help="comma-separated subject numbers")
    ap.add_argument("--cameras", default="8,4")
    ap.add_argument("--methods", default="M4,M5")
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--blank", default="75,150,225",
                    help="comma-separated first frames of the gaps")
    ap.add_argument("--gap-length", type=int, default=1, help="empty frames per gap")
    ap.add_argument("--tolerance", type=float, default=1.0, help="degrees")
    ap.add_argument("--window", type=int, default=30, help="frames after a gap looked at")
    ap.add_argument("--hold", type=int, default=5,
                    help="recovered: back within the tolerance for this many frames")
    ap.add_argument("--particles", type=int, default=256)
    ap.add_argument("--max-gap", type=int, default=tracker.MAX_GAP,
                    help="the tracker's max_gap: unusable frames in a row it bridges")
    table1.add_tracker_options(ap)
    table1.add_model_folder_options(ap)
    args = ap.parse_args(argv)
    args.clip_pairs = table1.clip_pairs(ap, args.clips)
    table1.subjects_and_cameras(ap, args)
    try:
        args.gaps = sorted(int(g) for g in args.blank.split(",") if g)
    except ValueError:
        ap.error(f"--blank must be comma-separated frame numbers, got {args.blank}")
    args.method_list = [m for m in args.methods.split(",") if m]
    if not args.method_list or set(args.method_list) - set(tracker.METHODS):
        ap.error(f"--methods must be among {','.join(tracker.METHODS)}, got {args.methods}")
    if (args.gap_length < 1 or not 1 <= args.hold <= args.window or args.tolerance <= 0
            or args.max_gap < 0):
        ap.error("--gap-length must be >= 1, --hold between 1 and --window, --tolerance > 0, "
                 "--max-gap >= 0")
    if not args.gaps or args.gaps[0] < 1 or args.gaps[-1] + args.gap_length >= args.frames:
        ap.error(f"--blank must name frames from 1 on whose gaps end before the last "
                 f"frame ({args.frames - 1}), got {args.blank}")
    if any(b - a < args.gap_length for a, b in zip(args.gaps, args.gaps[1:])):
        ap.error(f"--blank's gaps of {args.gap_length} frames overlap: {args.blank}")
    return args


def blanked(seq, frames):
    """seq (a `jaxvh.synth.Sequence`) with every camera's silhouette of `frames` empty."""
    packed = seq.packed_silhouettes.copy()
    packed[list(frames)] = 0
    return seq._replace(packed_silhouettes=packed)


def recovery(err_unbroken, err_broken, gaps, gap_length: int, tolerance: float,
             window: int, hold: int) -> list[dict]:
    """Per gap of `gap_length` frames from each of `gaps`, given per-frame errors (T,):
    excess_deg, err_broken - err_unbroken on the `window` frames after the gap, and
    frames_to_recover, the first k >= 1 such that the excess is <= tolerance on frames
    k .. k + hold - 1 after the gap (None if no such k within the window)."""
    out = []
    for g in gaps:
        after = slice(g + gap_length, min(g + gap_length + window, len(err_broken)))
        excess = np.asarray(err_broken[after]) - np.asarray(err_unbroken[after])
        within = np.convolve(excess <= tolerance, np.ones(hold), "valid") == hold
        out.append({"gap": int(g),
                    "frames_to_recover": int(np.argmax(within)) + 1 if within.any() else None,
                    "excess_deg": [round(float(e), 4) for e in excess]})
    return out


def track_pair(tr, params, key, seq, broken) -> tuple[dict, dict]:
    """The tracks (`evaluate.run_sequence`, the same key) of seq and of broken, seq with
    some frames emptied (`blanked`)."""
    return (evaluate.run_sequence(tr, params, key, seq, progress=False),
            evaluate.run_sequence(tr, params, key, broken, progress=False))


def run_clip(args, motion: str, clip: str, figure_path: Path | None) -> dict:
    clothing = "tight" if motion in table1.TIGHT else "loose"
    m, _, _ = table1.trained_model(args.out, motion, clip, clothing, args.train_frames,
                                   args.seed)
    train_views = table1.studio_views(clip, clothing, args.train_frames, 0, args.seed,
                                      args.camera_list)
    plans = table1.sized_plans(train_views)
    base = {c: table1.with_run_options(
                tracker.Tracker(m, plans[c], jnp.float32(m.body_height),
                                n_particles=args.particles, max_gap=args.max_gap),
                train_views[c], args, direct_mode=args.direct_mode == "on")
            for c in args.camera_list}
    params = tracker.default_params()
    emptied = [g + i for g in args.gaps for i in range(args.gap_length)]
    cells = {str(c): {meth: [] for meth in args.method_list} for c in args.camera_list}
    for s in tqdm(args.subject_list, desc=f"{clip} subjects"):
        views = table1.studio_views(clip, clothing, args.frames, s, args.seed,
                                    args.camera_list)
        key = jax.random.fold_in(jax.random.PRNGKey(0), s)
        for c, view in views.items():
            broken = blanked(view, emptied)       # one copy of the frames per view
            for meth in args.method_list:
                tr = dataclasses.replace(base[c], method=meth,
                                         body_height=jnp.float32(view.subject.height))
                good, bad = track_pair(tr, params, key, view, broken)
                finite = all(bool(np.isfinite(bad[k]).all())
                             for k in ("joint_angles", "latent", "theta"))
                cells[str(c)][meth].append({
                    "subject": s, "finite": finite,
                    "lost_exactly_the_empty_frames":
                        bool(np.array_equal(np.flatnonzero(~bad["valid"]), emptied)),
                    "unbroken_lost_frames": int((~good["valid"]).sum()),
                    "rms_deg_unbroken": table1.sequence_rms(good),
                    "rms_deg_broken": table1.sequence_rms(bad),
                    "gaps": recovery(good["rms_deg"], bad["rms_deg"], args.gaps,
                                     args.gap_length, args.tolerance, args.window,
                                     args.hold)})
                if figure_path is not None:
                    _figure(good, bad, emptied, f"{clip}, subject {s}, {c} cameras, {meth}",
                            figure_path)
                    figure_path = None
    return cells


def _figure(good, bad, emptied, title, path):
    fig, ax = plt.subplots(figsize=(9, 3.2))
    ax.plot(good["rms_deg"], lw=1, label="unbroken")
    ax.plot(bad["rms_deg"], lw=1, label="with empty frames")
    for t in emptied:
        ax.axvline(t, color="k", lw=0.5, ls=":")
    ax.set(xlabel="frame", ylabel="RMS joint-angle error (deg)", title=title)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


EXCESS_WINDOWS = ((1, 3), (4, 10), (11, 30))   # frames after a gap, inclusive


def _mean_or_none(values):
    """The mean of values, None for none (a window past --window)."""
    return float(np.mean(values)) if values else None


def summary(cell: list[dict]) -> dict:
    """One (clip, cameras, method) cell's tracks -> the figures the table prints: the
    gaps' frames to recover (median, max, how many not recovered) and their mean
    excess error over each of EXCESS_WINDOWS."""
    gaps = [g for track in cell for g in track["gaps"]]
    frames = [g["frames_to_recover"] for g in gaps]
    recovered = [f for f in frames if f is not None]
    return {"tracks": len(cell), "all_finite": all(t["finite"] for t in cell),
            "lost_exactly_the_empty_frames": all(t["lost_exactly_the_empty_frames"]
                                                 for t in cell),
            "gaps": len(gaps), "not_recovered": len(frames) - len(recovered),
            "frames_to_recover_median": float(np.median(recovered)) if recovered else None,
            "frames_to_recover_max": max(recovered) if recovered else None,
            "excess_deg": {f"{a}-{b}": _mean_or_none([e for g in gaps
                                                      for e in g["excess_deg"][a - 1:b]])
                           for a, b in EXCESS_WINDOWS},
            "rms_deg_unbroken": float(np.mean([t["rms_deg_unbroken"] for t in cell])),
            "rms_deg_broken": float(np.mean([t["rms_deg_broken"] for t in cell]))}


def main(argv=None) -> dict:
    args = parse_args(argv)
    start = time.perf_counter()
    result = {"config": {k: getattr(args, k) for k in
                         ("clips", "subjects", "cameras", "methods", "frames", "blank",
                          "gap_length", "tolerance", "window", "hold", "particles", "max_gap",
                          "seed", "train_frames")},
              "clips": {}, "summary": {}}
    figure = args.out / "empty_frames.png"
    args.out.mkdir(parents=True, exist_ok=True)
    for i, (motion, clip) in enumerate(args.clip_pairs):
        result["clips"][clip] = cells = run_clip(args, motion, clip, figure if i == 0 else None)
        result["summary"][clip] = {c: {meth: summary(cell) for meth, cell in by.items()}
                                   for c, by in cells.items()}
    result["wall_s"] = round(time.perf_counter() - start, 1)
    windows = [f"{a}-{b}" for a, b in EXCESS_WINDOWS]
    print(f"| clip | cameras | method | finite | invalid = empty | frames to recover "
          f"(median / max; not back in {args.window}) | excess deg, frames "
          f"{' / '.join(windows)} | RMS unbroken / broken |")
    print("|---|---|---|---|---|---|---|---|")
    for clip, by_c in result["summary"].items():
        for c, by_m in by_c.items():
            for meth, s in by_m.items():
                med, top = s["frames_to_recover_median"], s["frames_to_recover_max"]
                print(f"| {clip} | {c} | {meth} | {s['all_finite']} | "
                      f"{s['lost_exactly_the_empty_frames']} | "
                      f"{'-' if med is None else f'{med:g}'} / {'-' if top is None else top}"
                      f"; {s['not_recovered']} of {s['gaps']} | "
                      + " / ".join("-" if s["excess_deg"][w] is None
                                   else f"{s['excess_deg'][w]:+.2f}" for w in windows) + " | "
                      f"{s['rms_deg_unbroken']:.2f} / {s['rms_deg_broken']:.2f} |")
    print(f"figure: {figure}")
    if args.json:
        print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
