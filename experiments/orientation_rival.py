"""The rival orientation's parameters (rival_decay, rival_margin) on validation subjects.

    python experiments/orientation_rival.py [--clips dance=dance_a,exercise=jump,walking=walk]
        [--first-subject 6] [--subjects 2] [--frames 150] [--seed 0] [--cameras 8,4]
        [--decays 0.8,0.9,0.95] [--margins 0.01,0.02,0.03,0.05,0.1] [--out table1] [--json]

Every method's orientation comes from the training descriptors alone
(`orientation="training"`), so it can be replayed without the particle filter: each
frame's candidate scores are computed once (`tracker._training_scores` of the hull's
descriptors), then `tracker._choose_orientation` is scanned over the frames for every
(decay, margin) pair and for the window alone (no rival: a margin no evidence reaches).
Models come from OUT/models/ as `experiments/table1.py` caches them (trained there when
missing). Prints per pair the mean heading error (degrees, against the mocap root's
twist heading) over all tracks and the frames turned by more than 90 degrees.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import table1
from tqdm.auto import tqdm

from jaxvh import evaluate, tracker


def parse_args(argv):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clips", default="dance=dance_a,exercise=jump,walking=walk")
    ap.add_argument("--first-subject", type=int, default=6)
    ap.add_argument("--subjects", type=int, default=2)
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--train-frames", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cameras", default="8,4")
    ap.add_argument("--decays", default="0.8,0.9,0.95")
    ap.add_argument("--margins", default="0.01,0.02,0.03,0.05,0.1")
    ap.add_argument("--out", type=Path, default=Path("table1"))
    ap.add_argument("--json", action="store_true", help="print the result as JSON last")
    a = ap.parse_args(argv)
    a.clips = dict(kv.split("=", 1) for kv in a.clips.split(",") if kv)
    a.cameras = [int(c) for c in a.cameras.split(",") if c]
    a.decays = [float(x) for x in a.decays.split(",") if x]
    a.margins = [float(x) for x in a.margins.split(",") if x]
    if not all(0 <= d <= 1 for d in a.decays) or not all(m > 0 for m in a.margins):
        ap.error("--decays must lie in [0, 1] and --margins be positive")
    if a.subjects < 1 or a.first_subject < 1 or a.frames < 2:
        ap.error("--subjects, --first-subject >= 1, --frames >= 2")
    return a


@eqx.filter_jit
def _scores(tr, silhouettes):
    V, valid, _ = tracker._observe(tr, silhouettes)
    return tracker._training_scores(tr, V), valid


@eqx.filter_jit
def _replay(tr, decay, margin, scores, valid):
    """theta steps (T,) of the orientation rule over the frames' scores (T, n) and
    validity (T,), as `tracker.step` updates them."""
    params = tracker.default_params()._replace(rival_decay=decay, rival_margin=margin)

    def body(carry, frame):
        prev, evidence, lost = carry
        s, ok = frame
        k, e = tracker._choose_orientation(tr, params, s, lost, prev, evidence, ok)
        return (k, e, ~ok), k

    init = (jnp.int32(0), jnp.float32(0.0), jnp.bool_(True))
    return jax.lax.scan(body, init, (scores, valid))[1]


def run(args) -> dict:
    pairs = [(None, None)] + [(d, m) for d in args.decays for m in args.margins]
    errors = {pair: [] for pair in pairs}
    tracks = []
    for motion, clip in args.clips.items():
        clothing = "tight" if motion in table1.TIGHT else "loose"
        m, _, _ = table1.trained_model(args.out, motion, clip, clothing, args.train_frames,
                                       args.seed)
        plans = table1.sized_plans(clip, clothing, args.train_frames, args.seed, args.cameras)
        subjects = range(args.first_subject, args.first_subject + args.subjects)
        for s in tqdm(subjects, desc=f"{motion} subjects"):
            views = table1.studio_views(clip, clothing, args.frames, s, args.seed, args.cameras)
            for c, seq in views.items():
                tr = tracker.Tracker(m, plans[c], jnp.float32(seq.subject.height))
                frames = [_scores(tr, jnp.asarray(seq.frame_silhouettes(t)))
                          for t in range(seq.n_frames)]
                scores = jnp.stack([f[0] for f in frames])
                valid = jnp.stack([f[1] for f in frames])
                tracks.append(f"{motion}/{c}/s{s}")
                for d, mg in pairs:
                    # No rival: a margin that no evidence reaches (scores are NCCs <= 1).
                    decay, margin = (0.0, 1e9) if d is None else (d, mg)
                    steps = _replay(tr, jnp.float32(decay), jnp.float32(margin), scores, valid)
                    theta = np.asarray(steps) * (2 * np.pi / tr.n_candidates)
                    errors[d, mg].append(evaluate.heading_error_deg(theta, seq.root_rotation))
    name = lambda d, mg: "window alone" if d is None else f"decay {d}, margin {mg}"
    return {"config": {k: (str(v) if isinstance(v, Path) else v)
                       for k, v in vars(args).items()},
            "tracks": tracks,
            "pairs": [{"rule": name(d, mg), "rival_decay": d, "rival_margin": mg,
                       "mean_heading_error_deg": float(np.mean(np.concatenate(errors[d, mg]))),
                       "frames_over_90_deg": int(sum((e > 90).sum() for e in errors[d, mg])),
                       "per_track_mean_deg": [round(float(e.mean()), 3) for e in errors[d, mg]]}
                      for d, mg in pairs]}


def main(argv=None) -> dict:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    result = run(args)
    base = result["pairs"][0]["per_track_mean_deg"]
    print(f"{'rule':28s} {'mean heading err':>16s} {'frames > 90':>11s} {'tracks worse':>12s}")
    for p in result["pairs"]:
        worse = sum(a > b + 1e-6 for a, b in zip(p["per_track_mean_deg"], base))
        print(f"{p['rule']:28s} {p['mean_heading_error_deg']:16.3f} "
              f"{p['frames_over_90_deg']:11d} {worse:12d}")
    if args.json:
        print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
