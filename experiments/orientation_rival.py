"""The rival orientation's parameters (rival_decay, rival_margin) on validation subjects.

    python experiments/orientation_rival.py [--clips dance=dance_a,exercise=jump,walking=walk]
        [--first-subject 6] [--subjects 2] [--frames 150] [--seed 0] [--cameras 8,4]
        [--decays 0.8,0.9,0.95] [--margins 0.01,0.02,0.03,0.05,0.1]
        [--orientation-templates training,training+hull] [--out table1] [--json]

Every method's orientation comes from the training descriptors alone
(`orientation="training"`), so it can be replayed without the particle filter: each
frame's candidate scores are computed once (`tracker._training_scores` of the hull's
descriptors), then `tracker._choose_orientation` is scanned over the frames for every
(decay, margin) pair and for the window alone (no rival: a margin no evidence reaches).
`--orientation-templates` replays each rule with each set of templates the candidates
are matched against: the training descriptors (`training`), or those and the training
subject's hulls seen by each rig (`training+hull`, `tracker.with_hull_templates`).
Models come from OUT/models/ as `experiments/table1.py` caches them (trained there when
missing). Prints per templates and pair the mean heading error (degrees, against the
mocap root's twist heading) over all tracks and the frames turned by more than 45 and
90 degrees, and the same per camera count.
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
    ap.add_argument("--orientation-templates", default="training",
                    help=f"comma-separated, of {', '.join(table1.TEMPLATES)}")
    ap.add_argument("--out", type=Path, default=Path("table1"))
    ap.add_argument("--json", action="store_true", help="print the result as JSON last")
    a = ap.parse_args(argv)
    a.clips = dict(kv.split("=", 1) for kv in a.clips.split(",") if kv)
    a.cameras = [int(c) for c in a.cameras.split(",") if c]
    a.decays = [float(x) for x in a.decays.split(",") if x]
    a.margins = [float(x) for x in a.margins.split(",") if x]
    a.orientation_templates = [t for t in a.orientation_templates.split(",") if t]
    if not a.orientation_templates or set(a.orientation_templates) - set(table1.TEMPLATES):
        ap.error(f"--orientation-templates must name some of {', '.join(table1.TEMPLATES)}")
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
    rules = [(t, d, m) for t in args.orientation_templates for d, m in pairs]
    errors = {rule: [] for rule in rules}
    tracks = []
    for motion, clip in args.clips.items():
        clothing = "tight" if motion in table1.TIGHT else "loose"
        m, _, _ = table1.trained_model(args.out, motion, clip, clothing, args.train_frames,
                                       args.seed)
        training = table1.studio_views(clip, clothing, args.train_frames, 0, args.seed,
                                       args.cameras)
        plans = table1.sized_plans(training)
        trackers = {}
        for c in args.cameras:
            tr = tracker.Tracker(m, plans[c], jnp.float32(m.body_height))
            trackers["training", c] = tr
            if "training+hull" in args.orientation_templates:
                trackers["training+hull", c] = tracker.with_hull_templates(tr, training[c])
        subjects = range(args.first_subject, args.first_subject + args.subjects)
        for s in tqdm(subjects, desc=f"{motion} subjects"):
            views = table1.studio_views(clip, clothing, args.frames, s, args.seed, args.cameras)
            for c, seq in views.items():
                tracks.append(f"{motion}/{c}/s{s}")
                for t in args.orientation_templates:
                    tr = tracker.with_body_height(trackers[t, c], seq.subject.height)
                    frames = [_scores(tr, jnp.asarray(seq.frame_silhouettes(f)))
                              for f in range(seq.n_frames)]
                    scores = jnp.stack([f[0] for f in frames])
                    valid = jnp.stack([f[1] for f in frames])
                    for d, mg in pairs:
                        # No rival: a margin that no evidence reaches (scores are NCCs <= 1).
                        decay, margin = (0.0, 1e9) if d is None else (d, mg)
                        steps = _replay(tr, jnp.float32(decay), jnp.float32(margin), scores,
                                        valid)
                        theta = np.asarray(steps) * (2 * np.pi / tr.n_candidates)
                        errors[t, d, mg].append(
                            evaluate.heading_error_deg(theta, seq.root_rotation))
    name = lambda d, mg: "window alone" if d is None else f"decay {d}, margin {mg}"
    cameras_of = [int(track.split("/")[1]) for track in tracks]

    def summary(errs):
        return {"mean_heading_error_deg": float(np.mean(np.concatenate(errs))),
                "frames_over_45_deg": int(sum((e > 45).sum() for e in errs)),
                "frames_over_90_deg": int(sum((e > 90).sum() for e in errs))}

    return {"config": {k: (str(v) if isinstance(v, Path) else v)
                       for k, v in vars(args).items()},
            "tracks": tracks,
            "pairs": [{"templates": t, "rule": name(d, mg), "rival_decay": d,
                       "rival_margin": mg, **summary(errors[t, d, mg]),
                       "by_cameras": {str(c): summary([e for e, ce in zip(errors[t, d, mg],
                                                                          cameras_of) if ce == c])
                                      for c in args.cameras},
                       "per_track_mean_deg": [round(float(e.mean()), 3)
                                              for e in errors[t, d, mg]]}
                      for t, d, mg in rules]}


def main(argv=None) -> dict:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    result = run(args)
    base = result["pairs"][0]["per_track_mean_deg"]
    print(f"{'templates':14s} {'rule':28s} {'cameras':>7s} {'mean heading err':>16s} "
          f"{'frames > 45':>11s} {'frames > 90':>11s} {'tracks worse':>12s}")
    for p in result["pairs"]:
        worse = sum(a > b + 1e-6 for a, b in zip(p["per_track_mean_deg"], base))
        for c, row in [("all", p)] + list(p["by_cameras"].items()):
            print(f"{p['templates']:14s} {p['rule']:28s} {c:>7s} "
                  f"{row['mean_heading_error_deg']:16.3f} {row['frames_over_45_deg']:11d} "
                  f"{row['frames_over_90_deg']:11d} {worse if c == 'all' else '':>12}")
    if args.json:
        print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
