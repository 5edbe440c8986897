"""The paper's Table 1 on the synthetic studio: RMS joint-angle errors of M1-M5.

    python experiments/table1.py [--clips dance=dance_a,exercise=jump,walking=walk]
        [--subjects 5] [--frames 300] [--train-frames 300] [--seed 0] [--train-seed S]
        [--train-subject-from FIELD=SEED,...] [--filter-seed S] [--out table1]
        [--methods M1,...,M5] [--cameras 8,4] [--particles 256] [--inverse refined|rvm]
        [--params process_noise=0.2,...] [--w-input-choices 0.1,1e6]
        [--start-choices rvm,direct] [--direct-mode-choices on,off]
        [--validation-subjects 6,7] [--mirror-mode on|off]
        [--diagnose-every 10] [--json]

Per motion (clothing loose for dance and walking, tight for exercise, as the paper):
the training sequence (subject 0 of `--train-seed`, by default `--seed`, with the
fields `--train-subject-from` names taken from subject 0 of other seeds;
`--train-frames` frames, 8 cameras) trains one model (cached in OUT/models/), then
every test subject 1..S (of `--seed`) is rendered once with 8 cameras (the 4-camera
setting is its subset `jaxvh.cameras.FOUR_OF_EIGHT`; a count that does not divide 8,
e.g. `--cameras 6`, is rendered on its own ring) and tracked with every method and
camera count (tracks cached in OUT/tracks/ under a tag of their settings and of the
jaxvh source, so an interrupted run resumes and changed code tracks again). Errors are
means over the subjects of each sequence's RMS (and geodesic) error. Before the test subjects, M5
tracks the validation subjects (6 and 7) with each of `--w-input-choices` (0.1 carves
as (9), 1e6 leaves the penalty (8) alone), each of `--start-choices` (f^-1 refined
from the inverse RVM's prediction, or from the direct detection's training pose:
`tracker.with_start`) and each of `--direct-mode-choices` (default on: a likelihood
mode at the direct detection, `tracker.with_direct_mode`; on,off also tries none),
and per camera count the triple of lowest mean error tracks the test subjects (the
start and the direct mode M4's too).

Diagnostics, every `--diagnose-every`-th frame of each test sequence, to explain the
ordering: the phantom volume ratio (visual hull voxels / refined voxels), and the
errors of the detection chain fed the oracle's inputs (true heading; refined volume
or visual hull), with the distance of f^-1 of those descriptors to the nearest
training latent point (the mapping's reach off the training set).

Writes OUT/table1.json (rms_deg[motion][cameras][method], geodesic_deg, heading
errors, per-subject values, M5's paired margin to the runner-up per cell, diagnostics,
timings, config), OUT/table1.md (ours beside the paper's), OUT/fig6_dance_errors.png
and OUT/fig7_latent_tracks.png.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import hashlib
import json
import re
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import equinox as eqx
import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
from tqdm.auto import tqdm

import jaxvh
from jaxvh import carve, descriptor, evaluate, model, pca, rvm, synth, tracker
from jaxvh.cameras import evenly_spaced
from jaxvh.synth import mocap

METHOD_NAMES = {"M1": "Direct detection", "M2": "D with PCA", "M3": "D with GPDM",
                "M4": "T with GPDM", "M5": "Proposed method"}
PAPER = {  # the paper's Table 1, RMS degrees: [cameras][method] = (dance, exercise, walking)
    "8": {"M1": (6.13, 10.21, 8.52), "M2": (6.34, 12.77, 7.45), "M3": (5.81, 7.69, 6.90),
          "M4": (5.39, 6.46, 5.09), "M5": (5.04, 5.03, 3.77)},
    "4": {"M1": (13.77, 13.81, 11.34), "M2": (14.71, 16.7, 8.64), "M3": (6.73, 8.03, 8.42),
          "M4": (6.37, 6.46, 6.27), "M5": (5.59, 5.54, 4.91)},
}
PAPER_MOTIONS = ("dance", "exercise", "walking")
# M5's w_input, chosen per cell on the validation subjects: the default's carving (9),
# or 1e6, where c_in = exp(-sigma_V^2 / w) >= 1 - 1e-6 and (9) moves no radius by more
# than 1e-6 of its gap: the penalty (8) alone.
W_INPUT_CHOICES = (float(tracker.default_params().w_input), 1e6)
# M4/M5's start of f^-1, chosen per cell with w_input: the inverse RVM's prediction, or
# the direct detection's training pose (validation subjects 6-7 of the 15 clips:
# neither start errs less everywhere, see the README's Table 1 notes).
START_CHOICES = tracker.STARTS
# M4/M5's direct mode: on (the default), or chosen per cell with them between on and
# off (`--direct-mode-choices on,off`: not the default, as on 2 validation subjects the
# choice raised M5's summed test error; see the README's Table 1 notes).
DIRECT_MODE_CHOICES = ("on", "off")
TIGHT = ("exercise",)
TEMPLATES = ("training", "training+hull")
# Per-cell tables: the mean over the test subjects of their per-subject values.
TABLES = ("rms_deg", "geodesic_deg", "heading_error_deg", "heading_error_median_deg") + tuple(
    f"{limbs}_swapped_pct" for limbs, _ in evaluate.SWAP_HINGES) + ("rms_unswapped_deg",)


def _pairs(text: str) -> list[tuple[str, ...]]:
    """"a=b,c=d" -> [("a", "b"), ("c", "d")]; an item without "=" stays a 1-tuple."""
    return [tuple(kv.split("=", 1)) for kv in text.split(",") if kv]


def clip_pairs(ap: argparse.ArgumentParser, text: str) -> list[tuple[str, str]]:
    """"motion=clip,..." -> [(motion, clip), ...]; a usage error (ap.error) for a malformed
    pair or a clip the loader does not know."""
    pairs = _pairs(text)
    if not pairs or any(len(p) != 2 for p in pairs):
        ap.error(f"--clips must be motion=clip pairs, got {text!r}")
    for _, clip in pairs:
        try:
            mocap.load_clip(clip)
        except ValueError as err:
            ap.error(f"--clips: {err}")
    return pairs


def subject_fields(ap: argparse.ArgumentParser, text: str) -> dict[str, int]:
    """`--train-subject-from` "FIELD=SEED,..." -> {field: seed}, in synth.Subject's order."""
    pairs = _pairs(text)
    if any(len(p) != 2 or p[0] not in synth.Subject._fields or not re.fullmatch(r"-?\d+", p[1])
           for p in pairs):
        ap.error(f"--train-subject-from must be FIELD=SEED pairs, FIELD one of "
                 f"{', '.join(synth.Subject._fields)} and SEED an integer; got {text!r}")
    seeds = dict(pairs)
    return {f: int(seeds[f]) for f in synth.Subject._fields if f in seeds}


def training_subject(seed: int, fields_from: dict[str, int] | None) -> int | synth.Subject:
    """Subject 0 of `seed`: its index, or with `fields_from` {field: seed} the
    synth.Subject with those fields taken from subject 0 of those seeds."""
    if not fields_from:
        return 0
    return synth.make_subject(0, seed)._replace(
        **{f: getattr(synth.make_subject(0, s), f) for f, s in fields_from.items()})


def add_model_folder_options(ap: argparse.ArgumentParser) -> None:
    """--seed, --train-frames (the models' training frames), --out (a table1 run's
    OUT, whose models/ the script reads or trains into) and --json, for the scripts
    that track with table1's models."""
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--train-frames", type=int, default=300,
                    help="frames of the models' training sequence, as table1's")
    ap.add_argument("--out", type=Path, default=Path("table1"),
                    help="a table1 run's OUT: its models/ are read, or trained there")
    ap.add_argument("--json", action="store_true", help="print the result as JSON last")


def add_tracker_options(ap: argparse.ArgumentParser, direct_mode: bool = True) -> None:
    """--orientation-templates, --mirror-mode and (if direct_mode; table1 has
    --direct-mode-choices instead) --direct-mode, what `with_run_options` adds to a
    tracker, for table1 and the scripts that track as it does."""
    ap.add_argument("--orientation-templates", default="training+hull", choices=TEMPLATES,
                    help="what every method's orientation is matched against: the training "
                         "descriptors and the training subject's hulls seen by each rig "
                         "(default; tracker.with_hull_templates), or the training "
                         "descriptors alone (before 2026-12-23)")
    ap.add_argument("--mirror-mode", default="on", choices=("on", "off"),
                    help="M4/M5 weigh each particle by a second likelihood mode at the mirror "
                         "image of f^-1 too (on, the default: tracker.with_mirror_mode), or "
                         "not (off, every run before 2026-12-23 16:00)")
    if direct_mode:
        ap.add_argument("--direct-mode", default="on", choices=DIRECT_MODE_CHOICES,
                        help="M4/M5 weigh each particle by a likelihood mode at the direct "
                             "detection too (on, the default: tracker.with_direct_mode), or "
                             "not (off, every run before 2026-12-24 10:00)")


def with_run_options(tr: tracker.Tracker, train_view, args,
                     direct_mode: bool) -> tracker.Tracker:
    """tr with what `add_tracker_options` asks for: the orientation templates of the
    training subject's view by tr's rig (a Sequence), the mirror mode, and the direct
    mode if direct_mode."""
    if args.orientation_templates == "training+hull":
        tr = tracker.with_hull_templates(tr, train_view)
    if args.mirror_mode == "on":
        tr = tracker.with_mirror_mode(tr)
    return tracker.with_direct_mode(tr) if direct_mode else tr


def subjects_and_cameras(ap: argparse.ArgumentParser, args) -> None:
    """args.subjects and args.cameras ("6,7", "8,4") -> args.subject_list (subject
    numbers >= 1) and args.camera_list (camera counts >= 1); a usage error if not."""
    try:
        args.subject_list = [int(s) for s in args.subjects.split(",") if s]
        args.camera_list = [int(c) for c in args.cameras.split(",") if c]
    except ValueError:
        ap.error("--subjects and --cameras must be comma-separated integers")
    if not args.subject_list or min(args.subject_list) < 1:
        ap.error(f"--subjects must be subject numbers >= 1, got {args.subjects}")
    if not args.camera_list or min(args.camera_list) < 1:
        ap.error(f"--cameras must be positive camera counts, got {args.cameras}")


def parse_args(argv):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clips", default="dance=dance_a,exercise=jump,walking=walk",
                    help="motion=clip pairs; exercise is tight clothing, others loose")
    ap.add_argument("--subjects", type=int, default=5, help="test subjects 1..S")
    ap.add_argument("--first-subject", type=int, default=1,
                    help="subjects FIRST..FIRST+S-1 (e.g. 6 for validation subjects)")
    ap.add_argument("--frames", type=int, default=300, help="frames of every test sequence")
    ap.add_argument("--train-frames", type=int, default=300,
                    help="frames of the training sequence (the paper's 300)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--filter-seed", type=int, default=None,
                    help="seed of the particle filters' random numbers (default: --seed); "
                         "the studio and the models keep --seed")
    ap.add_argument("--train-seed", type=int, default=None,
                    help="seed of the training subject (default: --seed): another draw of "
                         "the training sequence, and so of the models, before the same test "
                         "subjects (training chance)")
    ap.add_argument("--train-subject-from", default="", metavar="FIELD=SEED,...",
                    help="the training subject with these fields (of synth.Subject: "
                         f"{', '.join(synth.Subject._fields)}) taken from subject 0 of "
                         "SEED, e.g. height=0: which of its properties a cell's ordering "
                         "depends on")
    ap.add_argument("--out", type=Path, default=Path("table1"))
    ap.add_argument("--methods", default="M1,M2,M3,M4,M5")
    ap.add_argument("--cameras", default="8,4")
    ap.add_argument("--particles", type=int, default=256)
    ap.add_argument("--inverse", default="refined", choices=tracker.INVERSES,
                    help="f^-1: the RVM refined on the GPDM's map (default), or the RVM alone "
                         "(the paper's)")
    ap.add_argument("--likelihood", default="adaptive", choices=tracker.LIKELIHOODS,
                    help="M4/M5's likelihood width: set per frame from f^-1's least-squares "
                         "variance (default), or the paper's fixed nu")
    ap.add_argument("--params", default="",
                    help="tracker hyperparameter overrides, e.g. process_noise=0.2,nu=0.07")
    ap.add_argument("--w-input-choices", default=None,
                    help="M5's w_input per cell: of these, the one of lowest error on the "
                         "validation subjects (default 0.1,1e6: the carving (9), or none; "
                         "--params w_input=W alone if it sets one)")
    ap.add_argument("--start-choices", default=",".join(START_CHOICES),
                    help="M4/M5's start of f^-1 per cell (tracker.with_start), chosen with "
                         "M5's w_input on the validation subjects (default rvm,direct; "
                         "rvm alone before 2026-12-24 14:00)")
    ap.add_argument("--direct-mode-choices", default="on",
                    help="M4/M5's direct mode (tracker.with_direct_mode), per cell the one "
                         "of these chosen with M5's w_input and the start on the validation "
                         "subjects (default on: always, since 2026-12-24 10:00; on,off "
                         "chooses; off: every run before)")
    ap.add_argument("--validation-subjects", default="6,7",
                    help="the subjects that choose M5's w_input, the start and the direct "
                         "mode (never test subjects)")
    ap.add_argument("--dynamics-order", default="auto", type=model.dynamics_order,
                    help="the GPDM's dynamics on the last 1 (the paper's) or 2 latent points, "
                         "or auto (default): the better fit of the two")
    add_tracker_options(ap, direct_mode=False)
    ap.add_argument("--diagnose-every", type=int, default=10,
                    help="diagnostics on every k-th frame (0: none)")
    ap.add_argument("--json", action="store_true", help="print the result as JSON last")
    a = ap.parse_args(argv)
    a.clips = dict(clip_pairs(ap, a.clips))
    a.train_subject_from = subject_fields(ap, a.train_subject_from)
    a.methods = [m for m in a.methods.split(",") if m]
    a.cameras = [int(c) for c in a.cameras.split(",") if c]
    bad = [m for m in a.methods if m not in tracker.METHODS]
    if bad or not a.methods:
        ap.error(f"--methods must name some of {', '.join(tracker.METHODS)}; got {bad}")
    if not a.cameras or any(c < 1 for c in a.cameras):
        ap.error(f"--cameras must be positive camera counts, got {a.cameras}")
    if (a.subjects < 1 or a.first_subject < 1 or a.frames < 2 or a.train_frames < 2
            or a.particles < 1 or a.diagnose_every < 0):
        ap.error("--subjects, --particles >= 1, --frames, --train-frames >= 2, "
                 "--diagnose-every >= 0")
    if a.filter_seed is None:
        a.filter_seed = a.seed
    if a.train_seed is None:
        a.train_seed = a.seed
    try:
        a.tracker_params, a.params = tracker.parse_params(a.params)
    except ValueError as err:
        ap.error(f"--params: {err}")
    try:
        a.w_input_choices = ([float(w) for w in a.w_input_choices.split(",") if w]
                             if a.w_input_choices is not None
                             else [a.params["w_input"]] if "w_input" in a.params
                             else list(W_INPUT_CHOICES))
        a.validation_subjects = [int(s) for s in a.validation_subjects.split(",") if s]
    except ValueError:
        ap.error("--w-input-choices must be numbers and --validation-subjects integers")
    if not a.w_input_choices or min(a.w_input_choices) <= 0:
        ap.error(f"--w-input-choices must be positive numbers, got {a.w_input_choices}")
    a.start_choices = [st for st in a.start_choices.split(",") if st]
    if not a.start_choices or set(a.start_choices) - set(tracker.STARTS):
        ap.error(f"--start-choices must be some of {','.join(tracker.STARTS)}, got "
                 f"{a.start_choices}")
    a.direct_mode_choices = [dm for dm in a.direct_mode_choices.split(",") if dm]
    if not a.direct_mode_choices or set(a.direct_mode_choices) - set(DIRECT_MODE_CHOICES):
        ap.error(f"--direct-mode-choices must be some of {','.join(DIRECT_MODE_CHOICES)}, "
                 f"got {a.direct_mode_choices}")
    test = range(a.first_subject, a.first_subject + a.subjects)
    n_choices = len(a.w_input_choices) * len(a.start_choices) * len(a.direct_mode_choices)
    if n_choices > 1 and "M5" in a.methods:
        if not a.validation_subjects or min(a.validation_subjects) < 1:
            ap.error("--validation-subjects must be subject numbers >= 1")
        if set(test) & set(a.validation_subjects):
            ap.error(f"the validation subjects {a.validation_subjects} overlap the test "
                     f"subjects {test.start}..{test.stop - 1}: pass other "
                     "--validation-subjects, or one value each of --w-input-choices, "
                     "--start-choices and --direct-mode-choices")
    return a


def model_stem(out: Path, motion: str, clip: str, clothing: str, frames: int, seed: int,
               order: int | str = "auto", fields_from: dict[str, int] | None = None):
    """OUT/models/ path, without suffix, of the motion's model (.npz) and summary (.json)."""
    swapped = "".join(f"-{f}{s}" for f, s in (fields_from or {}).items())
    return (out / "models"
            / f"{motion}-{clip}-{clothing}-f{frames}-seed{seed}{swapped}-dynamics{order}")


def trained_model(out: Path, motion: str, clip: str, clothing: str, frames: int, seed: int,
                  order: int | str = "auto", fields_from: dict[str, int] | None = None):
    """The motion's model (GPDM dynamics of `order`) trained on `training_subject(seed,
    fields_from)`, from OUT/models/ or trained now (also when the cached file is one
    this jaxvh cannot read); (Model, summary dict, digest of the model file)."""
    stem = model_stem(out, motion, clip, clothing, frames, seed, order, fields_from)
    path, info = stem.with_suffix(".npz"), stem.with_suffix(".json")
    if path.is_file() and info.is_file():
        try:
            m = model.load(path)
        except ValueError as err:
            print(f"retraining {motion}: {err}")
        else:
            return m, json.loads(info.read_text()), _digest(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    seq = synth.generate(clip, clothing, 8, frames, training_subject(seed, fields_from), seed)
    m, summary = model.train(seq, model.TrainConfig(dynamics_order=order))
    summary["render_and_train_s"] = round(time.perf_counter() - start, 2)
    model.save(m, path)
    info.write_text(json.dumps(summary, indent=1))
    return m, summary, _digest(path)


def _digest(path: Path) -> str:
    return hashlib.sha1(path.read_bytes()).hexdigest()[:8]


def studio_views(clip: str, clothing: str, frames: int, subject: int | synth.Subject, seed: int,
                 cameras: list[int]) -> dict:
    """Subject `subject` seen by each camera count: {cameras: Sequence}. Counts that
    divide 8 share one 8-camera rendering (its evenly spaced subsets, `camera_subset`);
    any other count is rendered on its own ring (`jaxvh.cameras.studio_rig`)."""
    eight = (synth.generate(clip, clothing, 8, frames, subject, seed)
             if any(8 % c == 0 for c in cameras) else None)
    return {c: (evaluate.camera_subset(eight, evenly_spaced(8, c)) if 8 % c == 0
                else synth.generate(clip, clothing, c, frames, subject, seed))
            for c in cameras}


def sized_plans(views: dict) -> dict:
    """Carving plans {cameras: CarvePlan} with their fixed lists sized on every third
    frame of the training subject's views {cameras: Sequence} (`studio_views`;
    `carve.sized_for`: 1.5 x the most a frame needs, never below the defaults, which
    wide poses such as dance_b's and run's overflow)."""
    grid = carve.studio_grid(0.01, synth.GRID_SIZE)
    return {c: carve.sized_for(carve.plan(v.rig, grid),
                               (v.frame_silhouettes(t) for t in range(0, v.n_frames, 3)))
            for c, v in views.items()}


_SAVED_TRACK = re.compile(r"(?P<seq>.+-c\d+-s(?P<subject>\d+))-(?P<method>M\d)-[0-9a-f]+\.npz")


def saved_tracks(folder: Path) -> dict[str, dict[str, Path]]:
    """{sequence: {method: path}} of the tracks an output folder caches (FOLDER/tracks/,
    diagnostics skipped; a sequence is "motion-clip-clothing-cC-sS"), of its test
    subjects alone where its table1.json names them (the validation subjects have one
    M5 track per w_input); two tracks of one sequence and method (runs of two
    configurations in one folder) are an error."""
    subjects = None
    if (folder / "table1.json").is_file():
        cfg = json.loads((folder / "table1.json").read_text())["config"]
        subjects = range(cfg["first_subject"], cfg["first_subject"] + cfg["subjects"])
    found: dict[str, dict[str, Path]] = {}
    for path in sorted((folder / "tracks").glob("*.npz")):
        m = _SAVED_TRACK.fullmatch(path.name)
        if not m or (subjects is not None and int(m["subject"]) not in subjects):
            continue
        methods = found.setdefault(m["seq"], {})
        if m["method"] in methods:
            raise ValueError(f"{folder}: two {m['method']} tracks of {m['seq']} "
                             f"({methods[m['method']].name}, {path.name})")
        methods[m["method"]] = path
    return found


def output_folders(ap: argparse.ArgumentParser, items: list[str]) -> dict[str, Path]:
    """NAME=DIR arguments -> {NAME: DIR} of table1 output folders; a usage error
    (ap.error) for an item that is not NAME=DIR with DIR/tracks a folder."""
    folders = {}
    for item in items:
        name, sep, folder = item.partition("=")
        if not sep or not (Path(folder) / "tracks").is_dir():
            ap.error(f"expected NAME=DIR with DIR/tracks a folder, got {item!r}")
        folders[name] = Path(folder)
    return folders


def track_cached(out: Path, tag: str, tr, params, key, seq) -> dict:
    """evaluate.run_sequence, cached in OUT/tracks/TAG.npz."""
    path = out / "tracks" / f"{tag}.npz"
    if path.is_file():
        with np.load(path) as f:
            return {k: f[k] for k in f.files}
    res = evaluate.run_sequence(tr, params, key, seq)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **res)
    return res


_hull_descriptor = eqx.filter_jit(descriptor.hull_descriptors)
_dense_count = eqx.filter_jit(lambda p, hull: jnp.sum(carve.to_dense(p, hull)))


@eqx.filter_jit
def _detect_batch(m: model.Model, V, how: str):
    def one(v):
        x = tracker.inverse(m, v, how)
        return x, tracker.pose_from_latent(m, x), rvm.predict(m.direct_map, v)[0]
    return jax.vmap(one)(V)


def _detect(m: model.Model, V, how: str):
    """Descriptors (N, D) -> f^-1 latents (N, d) (`tracker.inverse`, `how`), M3 angles
    (N, J), M1 angles (N, J); one compiled call per shape and `how`."""
    return tuple(np.asarray(a) for a in _detect_batch(m, jnp.asarray(V, jnp.float32), how))


def _nearest(X, ref):
    """(N, d), (M, d) -> (N,) distance of each row of X to its nearest row of ref."""
    return np.sqrt(((X[:, None] - ref[None]) ** 2).sum(-1).min(1))


def diagnose(m: model.Model, views: dict, plans: dict, every: int, how: str) -> dict:
    """Oracle-input diagnostics on frames 0, every, 2 every, ... of a test sequence,
    views {cameras: Sequence} (`studio_views`) with their carving plans {cameras: plan}.

    Per camera count: phantom ratio (hull / refined voxels), and for descriptors of
    the refined volume and of the hull, both at the TRUE heading: f^-1's distance to
    the nearest training latent point, and the RMS errors of the M3 chain and of M1
    fed them. Returns the means, the training set's own f^-1 gap for scale, and the
    RMS error of the true poses projected on the pose PCA (the floor of M2-M5).
    """
    seq = next(iter(views.values()))
    frames = range(0, seq.n_frames, every)
    H = float(seq.subject.height)
    theta = -model.heading(seq.root_rotation)
    true = seq.joint_angles[list(frames)]
    X_train = np.asarray(m.train_latent)
    refined_V, refined_n, hull_V, hull_n = [], [], {c: [] for c in views}, {c: [] for c in views}
    for t in tqdm(frames, desc="diagnose", leave=False):
        vol = seq.refined_volume(t)
        refined_n.append(vol.sum())
        refined_V.append(model.volume_descriptor(seq.grid, vol, H, theta[t],
                                                 m.config.descriptor))
        for c, view in views.items():
            d, hull, _ = _hull_descriptor(plans[c], jnp.asarray(view.frame_silhouettes(t)),
                                          jnp.float32(H), jnp.asarray([theta[t]], jnp.float32),
                                          config=m.config.descriptor)
            hull_V[c].append(np.asarray(d[0]))
            hull_n[c].append(int(_dense_count(plans[c], hull)))
    train_X, _, _ = _detect(m, np.asarray(m.train_descriptors), how)
    spacing = np.sqrt(np.sort(((X_train[:, None] - X_train[None]) ** 2).sum(-1), 1)[:, 1])
    X, A3, A1 = _detect(m, np.stack(refined_V), how)
    pose = m.pose_pca
    recon = np.asarray(jax.vmap(lambda a: pca.inverse(pose, pca.transform(pose, a)))(
        jnp.asarray(true, jnp.float32)))
    out = {"frames": len(true), "train_latent_nn_spacing": float(np.median(spacing)),
           "pose_pca_floor_rms": evaluate.rms_deg(recon, true),
           "train_fInv_gap": float(np.median(np.linalg.norm(train_X - X_train, axis=1))),
           "refined": {"fInv_gap": float(np.median(_nearest(X, X_train))),
                       "rms_M3_chain": evaluate.rms_deg(A3, true),
                       "rms_M1": evaluate.rms_deg(A1, true)}}
    for c in views:
        X, A3, A1 = _detect(m, np.stack(hull_V[c]), how)
        out[str(c)] = {"phantom_ratio": float(np.mean(np.array(hull_n[c]) / np.array(refined_n))),
                       "fInv_gap": float(np.median(_nearest(X, X_train))),
                       "rms_M3_chain": evaluate.rms_deg(A3, true),
                       "rms_M1": evaluate.rms_deg(A1, true)}
    return out


def _nanmean(values) -> float:
    """The mean of the values that are not NaN; NaN when none is."""
    v = np.asarray(values, np.float64)
    v = v[~np.isnan(v)]
    return float(v.mean()) if v.size else float("nan")


def share_pct(flags) -> float:
    """Per-frame flags (T,) of 1.0, 0.0 or NaN (undecidable) -> the percentage of the
    decidable frames flagged; NaN when none is decidable."""
    return 100 * _nanmean(flags)


def sequence_rms(track: dict) -> float:
    """RMS joint-angle error (degrees) over a track's frames, from its per-frame RMS."""
    return float(np.sqrt(np.mean(track["rms_deg"] ** 2)))


def unswapped_rms(track: dict) -> float:
    """RMS joint-angle error (degrees) over the frames with neither the legs nor the arms
    swapped (`evaluate.limbs_swapped`); NaN when every frame has."""
    keep = ~np.any(track["limbs_swapped"] == 1, axis=1)
    return float(np.sqrt(np.mean(track["rms_deg"][keep] ** 2))) if keep.any() else float("nan")


def _mean_tree(trees):
    """Mean of a list of same-shaped nested dicts of numbers."""
    if isinstance(trees[0], dict):
        return {k: _mean_tree([t[k] for t in trees]) for k in trees[0]}
    return float(np.mean(trees))


@functools.cache
def source_digest(root: Path = Path(jaxvh.__file__).parent) -> str:
    """Digest of the Python sources under root (the jaxvh package): a track depends on
    the code that made it as much as on its settings."""
    h = hashlib.sha1()
    for path in sorted(root.rglob("*.py")):
        h.update(path.relative_to(root).as_posix().encode() + b"\0" + path.read_bytes())
    return h.hexdigest()[:8]


def track_tag(args, meth: str, model_digest: str, plan, p, start: str,
              direct_mode: str) -> str:
    """The cache tag of a track: what it depends on, the jaxvh source, the model file
    and the carving lists' sizes, f^-1, the orientation's rival parameters and
    templates, and for M4/M5 the particles, the hyperparameters' values p, the mirror
    mode, the direct mode and f^-1's start (the detection methods use none of them)."""
    values = {k: float(v) for k, v in p._asdict().items()}
    rival = [values["rival_decay"], values["rival_margin"]]
    return hashlib.sha1(json.dumps(
        [source_digest(), args.seed, args.frames, model_digest,
         [getattr(plan, k) for k in carve.LIST_FIELDS], args.inverse, rival,
         args.orientation_templates]
        + ([values, args.particles, args.filter_seed, args.likelihood]
           if meth in ("M4", "M5") else [])
        + (["mirror mode"] if args.mirror_mode == "on" and meth in ("M4", "M5") else [])
        + (["direct mode"] if direct_mode == "on" and meth in ("M4", "M5") else [])
        + ([f"start {start}"] if start != "rvm" and meth in ("M4", "M5") else []),
        sort_keys=True).encode()).hexdigest()[:8]


def run_motion(args, result: dict, traces: dict, motion: str, clip: str) -> None:
    """One motion of the table: train (or load) its model, choose M5's w_input, the
    start and the direct mode on the validation subjects, track the test subjects;
    fills result's tables for motion and traces[motion, cameras, subject, method] with
    the per-frame tracks."""
    out, params = args.out, args.tracker_params
    clothing = "tight" if motion in TIGHT else "loose"
    m, summary, model_digest = trained_model(out, motion, clip, clothing,
                                             args.train_frames, args.train_seed,
                                             args.dynamics_order, args.train_subject_from)
    result["training"][motion] = summary
    train_views = studio_views(clip, clothing, args.train_frames,
                               training_subject(args.train_seed, args.train_subject_from),
                               args.train_seed, args.cameras)
    plans = sized_plans(train_views)
    result["carving_lists"][motion] = {str(c): {k: getattr(p, k) for k in carve.LIST_FIELDS}
                                       for c, p in plans.items()}
    base = {c: with_run_options(tracker.Tracker(m, plans[c], jnp.float32(m.body_height),
                                                n_particles=args.particles,
                                                inverse=args.inverse,
                                                likelihood=args.likelihood),
                                train_views[c], args, direct_mode=False)
            for c in args.cameras}

    def tag(c, s, meth, p, start, direct_mode):
        return (f"{motion}-{clip}-{clothing}-c{c}-s{s}-{meth}-"
                f"{track_tag(args, meth, model_digest, plans[c], p, start, direct_mode)}")

    def subject_tracks(s, jobs, need_views=False):
        """Subject s's tracks {name: result} of jobs {name: (cameras, method,
        params, f^-1's start, direct mode "on" | "off")}, rendering the subject only
        when a track is not cached (or need_views); (tracks, views or None)."""
        views = None
        if need_views or not all((out / "tracks" / f"{tag(c, s, *job)}.npz").is_file()
                                 for c, *job in jobs.values()):
            views = studio_views(clip, clothing, args.frames, s, args.seed, args.cameras)
        key = jax.random.fold_in(jax.random.PRNGKey(args.filter_seed), s)
        tracks = {}
        for name, (c, meth, p, start, direct_mode) in jobs.items():
            height = views[c].subject.height if views else 1.0   # unused when cached
            tr = dataclasses.replace(base[c], method=meth, body_height=jnp.float32(height),
                                     start=start, direct_mode=direct_mode == "on")
            tracks[name] = track_cached(out, tag(c, s, meth, p, start, direct_mode), tr, p,
                                        key, views[c] if views else None)
        return tracks, views

    # Per camera count, M5's w_input and M4/M5's start of f^-1 and direct mode: the
    # triple of lowest mean RMS error of M5 over the validation subjects (the first on
    # a tie).
    with_w = lambda w: params._replace(w_input=jnp.float32(w))
    choices = [(w, start, dm) for dm in args.direct_mode_choices
               for start in args.start_choices for w in args.w_input_choices]

    def label(w, start, dm):
        return "/".join([f"{w:g}"] + [start] * (len(args.start_choices) > 1)
                        + [f"direct {dm}"] * (len(args.direct_mode_choices) > 1))

    chosen = {c: choices[0] for c in args.cameras}
    errors = {c: {} for c in args.cameras}
    if "M5" in args.methods and len(choices) > 1:
        errors = {c: {ch: [] for ch in choices} for c in args.cameras}
        for s in tqdm(args.validation_subjects, desc=f"{motion} validation subjects"):
            tracks, _ = subject_tracks(s, {(c, ch): (c, "M5", with_w(ch[0]), *ch[1:])
                                           for c in args.cameras for ch in choices})
            for (c, ch), res in tracks.items():
                errors[c][ch].append(sequence_rms(res))
        chosen = {c: min(choices, key=lambda ch: np.mean(errors[c][ch])) for c in args.cameras}
    result["w_input"][motion] = {
        str(c): {"chosen": chosen[c][0], "start": chosen[c][1], "direct_mode": chosen[c][2],
                 "validation_rms_deg": {label(*ch): float(np.mean(e))
                                        for ch, e in errors[c].items()}}
        for c in args.cameras}
    per = {str(c): {meth: [] for meth in args.methods} for c in args.cameras}
    diags = []
    timing = {str(c): {meth: {"fps": [], "first_frame_s": []} for meth in args.methods}
              for c in args.cameras}
    subjects = range(args.first_subject, args.first_subject + args.subjects)
    for s in tqdm(subjects, desc=f"{motion} subjects"):
        diag_path = out / "tracks" / (f"{motion}-{clip}-{clothing}-s{s}-diag-{args.frames}-"
                                      f"{args.diagnose_every}-{model_digest}-"
                                      f"{args.inverse}.json")
        tracks, views = subject_tracks(
            s, {(c, meth): (c, meth, with_w(chosen[c][0]) if meth == "M5" else params,
                            *(chosen[c][1:] if meth in ("M4", "M5") else ("rvm", "off")))
                for c in args.cameras for meth in args.methods},
            need_views=bool(args.diagnose_every) and not diag_path.is_file())
        for (c, meth), res in tracks.items():
            traces[motion, c, s, meth] = res
            per[str(c)][meth].append({
                "rms_deg": sequence_rms(res),
                "geodesic_deg": float(res["geodesic_deg"].mean()),
                "heading_error_deg": float(res["heading_error_deg"].mean()),
                "heading_error_median_deg": float(np.median(res["heading_error_deg"])),
                **{f"{limbs}_swapped_pct": share_pct(res["limbs_swapped"][:, i])
                   for i, (limbs, _) in enumerate(evaluate.SWAP_HINGES)},
                "rms_unswapped_deg": unswapped_rms(res),
                "valid": float(res["valid"].mean()), "overflow": int(res["overflow"].sum()),
                "mean_ess": float(res["ess"].mean())})
            timing[str(c)][meth]["fps"].append(float(1 / np.median(res["step_s"][1:])))
            timing[str(c)][meth]["first_frame_s"].append(float(res["step_s"][0]))
        if args.diagnose_every:
            if not diag_path.is_file():
                d = diagnose(m, views, plans, args.diagnose_every, args.inverse)
                diag_path.write_text(json.dumps(d))
            diags.append(json.loads(diag_path.read_text()))
    for table in TABLES:
        result[table][motion] = {c: {meth: _nanmean([r[table] for r in rows])
                                     for meth, rows in byc.items()}
                                 for c, byc in per.items()}
    result["per_subject"][motion] = per
    result["timings"][motion] = {c: {meth: {k: float(np.median(v)) for k, v in t.items()}
                                     for meth, t in byc.items()} for c, byc in timing.items()}
    if diags:
        result["diagnostics"][motion] = _mean_tree(diags)


def run(args) -> dict:
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    params = args.tracker_params
    result = {"config": {"clips": args.clips, "subjects": args.subjects,
                         "first_subject": args.first_subject, "frames": args.frames,
                         "train_frames": args.train_frames,
                         "seed": args.seed, "filter_seed": args.filter_seed,
                         "train_seed": args.train_seed,
                         "train_subject_from": args.train_subject_from,
                         "methods": args.methods, "cameras": args.cameras,
                         "particles": args.particles, "inverse": args.inverse,
                         "likelihood": args.likelihood,
                         "orientation_templates": args.orientation_templates,
                         "mirror_mode": args.mirror_mode,
                         "direct_mode_choices": args.direct_mode_choices,
                         "dynamics_order": args.dynamics_order,
                         "params": {k: round(float(v), 6) for k, v in params._asdict().items()},
                         "param_overrides": args.params,
                         "w_input_choices": args.w_input_choices,
                         "start_choices": args.start_choices,
                         "validation_subjects": args.validation_subjects,
                         "body_height": "the test subject's (given)",
                         "clothing": {mo: "tight" if mo in TIGHT else "loose"
                                      for mo in args.clips}},
              "paper": PAPER, **{table: {} for table in TABLES}, "per_subject": {},
              "diagnostics": {},
              "training": {}, "carving_lists": {}, "w_input": {}, "timings": {}}
    traces = {}   # (motion, cams, subject, method) -> per-frame arrays, for the figures
    start_all = time.perf_counter()
    for motion, clip in args.clips.items():
        run_motion(args, result, traces, motion, clip)
    result["ordering"] = ordering(result["rms_deg"])
    result["margins"] = margins(result["per_subject"])
    result["timings"]["total_s"] = round(time.perf_counter() - start_all, 1)
    (out / "table1.json").write_text(json.dumps(result, indent=1))
    (out / "table1.md").write_text(markdown(result))
    figure6(traces, args, out / "fig6_dance_errors.png")
    figure7(traces, args, out, out / "fig7_latent_tracks.png")
    return result


def ordering(rms: dict) -> dict:
    """Per cell, whether the paper's ordering holds: M5 lowest, M5 < M4 < M3 < M1."""
    out = {}
    for motion, byc in rms.items():
        for c, row in byc.items():
            checks = {}
            if "M5" in row:
                checks["M5_lowest"] = bool(row["M5"] <= min(row.values()))
            for a, b in (("M5", "M4"), ("M4", "M3"), ("M3", "M1")):
                if a in row and b in row:
                    checks[f"{a}<{b}"] = bool(row[a] < row[b])
            out[f"{motion}/{c}"] = checks
    return out


def margins(per_subject: dict) -> dict:
    """Per cell, M5 against the runner-up (the other method of lowest mean error),
    paired over the test subjects: the runner-up's error minus M5's, its mean and
    standard error (degrees; positive: M5 lower), and how many subjects M5 beats it on.
    A cell whose mean lies within two standard errors of 0 is not decided by its
    subjects. Empty where M5 or a second method was not run."""
    out = {}
    for motion, byc in per_subject.items():
        for c, rows in byc.items():
            if "M5" not in rows or len(rows) < 2:
                continue
            err = {meth: np.array([r["rms_deg"] for r in rs]) for meth, rs in rows.items()}
            runner_up = min((m for m in err if m != "M5"), key=lambda m: err[m].mean())
            diff = err[runner_up] - err["M5"]
            se = float(diff.std(ddof=1) / np.sqrt(diff.size)) if diff.size > 1 else float("nan")
            out[f"{motion}/{c}"] = {"runner_up": runner_up, "mean_deg": float(diff.mean()),
                                    "se_deg": se, "m5_lower_subjects": int((diff > 0).sum()),
                                    "subjects": int(diff.size)}
    return out


def direct_mode_words(cfg: dict) -> str:
    """The direct mode in a table's settings line, from its config (runs before the
    per-cell choice name one "direct_mode")."""
    choices = cfg.get("direct_mode_choices", [cfg.get("direct_mode", "off")])
    return {("on",): ", direct mode", ("off",): ""}.get(tuple(choices),
                                                       ", direct mode chosen per cell")


def markdown(result: dict) -> str:
    """Table 1 shaped like the paper's: ours (paper's) per cell, then the geodesic,
    heading and diagnostic tables."""
    cfg = result["config"]
    motions = list(result["rms_deg"])
    first, last = cfg["first_subject"], cfg["first_subject"] + cfg["subjects"] - 1
    swapped = "".join(f", its {f} seed {s}'s" for f, s in cfg.get("train_subject_from", {}).items())
    lines = ["# Table 1 on the studio: RMS joint-angle error (degrees), ours (paper)", "",
             f"Subjects {first}..{last} x {cfg['frames']} frames per motion (training "
             f"subject 0 x {cfg.get('train_frames', cfg['frames'])} frames, seed "
             f"{cfg.get('train_seed', cfg['seed'])}{swapped}), seed {cfg['seed']} (particle filters: "
             f"{cfg.get('filter_seed', cfg['seed'])}), "
             f"{cfg['particles']} particles, f^-1 {cfg.get('inverse', 'rvm')}, likelihood "
             f"width {cfg.get('likelihood', 'fixed')}"
             f"{', mirror mode' if cfg.get('mirror_mode') in (True, 'on') else ''}"
             f"{direct_mode_words(cfg)}, GPDM "
             f"dynamics order "
             f"{cfg.get('dynamics_order', 1)}; clips "
             + ", ".join(f"{k}={v} ({cfg['clothing'][k]})" for k, v in cfg["clips"].items())
             + f"; tracker params {cfg['params']} (overrides: {cfg['param_overrides'] or 'none'}).",
             ""]

    def table(name, values, paper=None, fmt="{:.2f}"):
        rows = []
        for c in [str(c) for c in cfg["cameras"]]:
            rows += [f"| {c} cameras | " + " | ".join(mo.capitalize() for mo in motions) + " |",
                     "|---|" + "---|" * len(motions)]
            for meth in cfg["methods"]:
                cells = []
                for mo in motions:
                    cell = fmt.format(values[mo][c][meth])
                    if paper and mo in PAPER_MOTIONS and c in paper:
                        cell += f" ({paper[c][meth][PAPER_MOTIONS.index(mo)]:.2f})"
                    cells.append(cell)
                rows.append(f"| {meth}. {METHOD_NAMES[meth]} | " + " | ".join(cells) + " |")
            rows.append("")
        return [f"## {name}", ""] + rows

    lines += table("RMS joint-angle error, degrees: ours (paper)", result["rms_deg"], PAPER)
    lines += table("Mean geodesic joint-rotation error, degrees", result["geodesic_deg"])
    lines += table("Heading error vs the mocap root, degrees (mean)", result["heading_error_deg"])
    lines += table("Heading error, degrees (median)", result["heading_error_median_deg"])
    for limbs, hinge in evaluate.SWAP_HINGES:
        lines += table(f"Frames with the {limbs} swapped, % (`evaluate.limbs_swapped`: "
                       f"of the frames whose true {hinge}s differ by 20 degrees or more)",
                       result[f"{limbs}_swapped_pct"], fmt="{:.1f}")
    lines += table("RMS joint-angle error over the frames with neither the legs nor the "
                   "arms swapped, degrees", result["rms_unswapped_deg"])
    lines += ["## Paper's ordering per cell", ""]
    for cell, checks in result["ordering"].items():
        lines.append(f"- {cell}: " + ", ".join(f"{k} {'yes' if v else 'NO'}"
                                              for k, v in checks.items()))
    if result.get("margins"):
        lines += ["", "## M5 against the runner-up, paired over the test subjects", "",
                  "| cell | runner-up | its error - M5's, mean +- s.e. (deg) | M5 lower on |",
                  "|---|---|---|---|"]
        lines += [f"| {cell} | {m['runner_up']} | {m['mean_deg']:+.2f} +- {m['se_deg']:.2f} | "
                  f"{m['m5_lower_subjects']} of {m['subjects']} subjects |"
                  for cell, m in result["margins"].items()]
    chosen = {f"{mo}/{c}": w for mo, byc in result.get("w_input", {}).items()
              for c, w in byc.items() if w["validation_rms_deg"]}
    if chosen:
        lines += ["", "## M5's w_input (and M4/M5's start and direct mode) per cell, chosen "
                  "on validation subjects " + ", ".join(map(str, cfg["validation_subjects"])),
                  "", "| cell | chosen | validation RMS error per choice (deg) |",
                  "|---|---|---|"]
        lines += [f"| {cell} | {w['chosen']:g}" + (f" / {w['start']}" if "start" in w else "")
                  + (f" / direct {w['direct_mode']}" if "direct_mode" in w else "") + " | "
                  + ", ".join(f"{k}: {v:.2f}" for k, v in w["validation_rms_deg"].items()) + " |"
                  for cell, w in chosen.items()]
    overflow = {f"{mo}/{c}": sum(r["overflow"] for r in byc[cfg["methods"][0]])
                for mo, per in result["per_subject"].items() for c, byc in per.items()}
    lines += ["", "Frames whose carving lists overflowed (incomplete hulls): "
              + (", ".join(f"{k} {n}" for k, n in overflow.items() if n) or "none") + "."]
    if result["diagnostics"]:
        lines += ["", "## Diagnostics (oracle inputs at the true heading, mean over subjects)", "",
                  "| motion | input | phantom ratio | f^-1 gap | M3 chain RMS | M1 RMS |",
                  "|---|---|---|---|---|---|"]
        for mo, d in result["diagnostics"].items():
            r = d["refined"]
            lines.append(f"| {mo} | refined volume | 1.00 | {r['fInv_gap']:.3f} | "
                         f"{r['rms_M3_chain']:.2f} | {r['rms_M1']:.2f} |")
            for c in [str(c) for c in cfg["cameras"]]:
                h = d[c]
                lines.append(f"| {mo} | {c}-camera hull | {h['phantom_ratio']:.2f} | "
                             f"{h['fInv_gap']:.3f} | {h['rms_M3_chain']:.2f} | {h['rms_M1']:.2f} |")
        lines += ["", "Pose PCA floor (RMS of the true test poses projected on the pose "
                  "eigenspace, a bound for M2-M5 but not M1): "
                  + ", ".join(f"{mo} {d['pose_pca_floor_rms']:.2f}"
                              for mo, d in result["diagnostics"].items()) + " deg."]
        lines += ["", "f^-1 gap: median distance of f^-1(descriptor) to the nearest training "
                  "latent point (training latent nearest-neighbour spacing: "
                  + ", ".join(f"{mo} {d['train_latent_nn_spacing']:.3f}"
                              for mo, d in result["diagnostics"].items()) + ")."]
    lines += ["", f"Total wall time {result['timings']['total_s']:.0f} s.", ""]
    return "\n".join(lines)


def _dance(args):
    return "dance" if "dance" in args.clips else next(iter(args.clips))


def figure6(traces, args, path):
    """Per-frame RMS error of one dance sequence, M3 vs M5 (paper Fig. 6), per camera count."""
    motion = _dance(args)
    methods = [m for m in ("M3", "M5") if m in args.methods] or args.methods[:1]
    fig, axes = plt.subplots(len(args.cameras), 1, figsize=(9, 3 * len(args.cameras)),
                             squeeze=False)
    for ax, c in zip(axes[:, 0], args.cameras):
        for meth in methods:
            track = traces[motion, c, args.first_subject, meth]
            ax.plot(track["rms_deg"], label=f"{meth} ({sequence_rms(track):.2f} deg RMS)")
        ax.set_xlabel("frame")
        ax.set_ylabel("RMS error, deg")
        ax.set_title(f"{motion} ({args.clips[motion]}), subject {args.first_subject}, "
                     f"{c} cameras")
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def figure7(traces, args, out, path):
    """First 3 latent dimensions: training latent points, f^-1 of the input hulls (M3's
    latent) and the M5 track (paper Fig. 7), for subjects 1 and 2 of the dance."""
    motion = _dance(args)
    clothing = "tight" if motion in TIGHT else "loose"
    m = model.load(model_stem(out, motion, args.clips[motion], clothing, args.train_frames,
                              args.train_seed, args.dynamics_order,
                              args.train_subject_from).with_suffix(".npz"))
    X = np.asarray(m.train_latent)
    c = args.cameras[0]
    subjects = list(range(args.first_subject, args.first_subject + min(args.subjects, 2)))
    fig = plt.figure(figsize=(6 * len(subjects), 5.5))
    for i, s in enumerate(subjects):
        ax = fig.add_subplot(1, len(subjects), i + 1, projection="3d")
        ax.plot(*X[:, :3].T, ".", color="tab:green", ms=3, label="training refined volumes")
        for meth, colour, label in (("M3", "tab:blue", "f^-1 of input hulls"),
                                    ("M5", "tab:red", "M5 track")):
            if (motion, c, s, meth) in traces:
                ax.plot(*traces[motion, c, s, meth]["latent"][:, :3].T, "-", color=colour,
                        lw=1, label=label)
        ax.set_title(f"{motion} subject {s}, {c} cameras")
        ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main(argv=None) -> dict:
    """Entry point for `jaxvh table1` and `python experiments/table1.py`."""
    args = parse_args(argv)
    result = run(args)
    print((args.out / "table1.md").read_text())
    if args.json:
        print(json.dumps({k: result[k] for k in ("rms_deg", "geodesic_deg", "ordering")}))
    return result


if __name__ == "__main__":
    main()
