"""Pose tracking: the particle filter with the visual hull constraint (paper Section 6-7),
and the baselines M1-M4, behind one `init` / `step` pair.

One frame of `step` (M5), silhouettes -> joint angles in one jitted function:

1. visual hull of the silhouettes (`jaxvh.carve`), surface voxels, reference axis;
2. particle reliabilities c(x_i) = exp(-sigma_V^2(x_i) / w_particle) (10) and their
   descriptors f(x_i) = mu_V(x_i) (5);
3. orientation: the hull's descriptor v^theta on a grid of `subdivisions` candidates
   per azimuth bin (one fine histogram, exact shifts), theta-hat within `window`
   candidates of the last orientation (over the full circle at the first frame and
   whenever the track was lost) maximising the normalised cross-correlation with the
   nearest training descriptor (`orientation="training"`, the default, as M1-M3 do;
   given the training subject seen by this rig, also its hulls: `with_hull_templates`),
   or, the paper's step 3, its reliability-weighted mean over the f(x_i)
   (`orientation="particles"`; it drifts: see the README's Table 1 notes). Ours: the
   best candidate outside the window is a rival, and theta-hat jumps to it once its
   evidence, the decayed sum of how far it beat the window's best frame by frame,
   exceeds `rival_margin` (a front-back flip of the first frame is undone after a
   few frames that tell front from back; one ambiguous frame moves nothing);
4. v = v^theta-hat;
5. per particle: carving (9) of v's radius half where r_rv < r_vh, penalty (8), and
   f^-1 of each carved descriptor (`visual_hull_constraint`); c(f^-1(v)) of the
   input with w_input. f^-1 (`inverse`): by default the RVM's prediction refined to
   the latent point that best explains v under the GPDM's observation model
   (`gpdm.invert`), and for the carved descriptors the RVM's prediction of each,
   shifted by what the refinement moved f^-1(v); `inverse="rvm"` is the paper's
   RVM alone;
6. log-likelihoods -|x_i^theta - x_i|^2 / nu_t + log c(x_i) - log P_i, plus the log
   importance ratio prior / proposal of each particle (below); the width nu_t is
   the paper's fixed nu (`likelihood="fixed"`) or, by default ("adaptive"), set per
   frame from how well the hull determines f^-1 (`likelihood_width`);
7. the weighted mean of the particles -> RVM -> pose latent -> PCA inverse -> angles;
8. systematic resampling when the effective sample size falls under
   `ess_threshold * n_particles` (else the weights carry over), then the next frame's
   predictive prior: a Gaussian around mu_X (7) of each particle (with a GPDM of
   order 2, of the particle and the point before it on its path), of variance
   sigma_n^2 + process_noise^2 (the GPDM's learned dynamics noise, its prediction
   x_t ~ N(mu_X, sigma_n^2 I) at the training points, plus an extra diffusion; the
   paper shifts by (7) and names no noise; sigma_n ranks motions by how
   unpredictable they are: 0.02-0.03 on the default clips, 0.14 on a punch), with
   the particles drawn from it.

Our addition to the paper (`propose`): a share `detection_fraction` of each frame's
particles is drawn around f^-1(v) instead of from the dynamics, and the prior lets
the pose jump, with probability `jump_probability` per frame, to where the dynamics
carry the last frame's f^-1. Each particle is weighted by prior / proposal (the
mixture densities, P x P Gaussians: a marginal particle filter), so the weighted
particles stand for the posterior under that prior; the jump is what lets a cloud
that has locked onto a wrong part of the motion hand over to the particles drawn at
f^-1 when two consecutive detections agree and the cloud explains the hull far
worse. With `detection_fraction = jump_probability = 0` it is the paper's filter
(its weights in the marginal form).

Ours, too (`with_mirror_mode`; `make_tracker`'s default): M4/M5's likelihood gets a
second mode at the mirror image of f^-1 (the training pose nearest the mirrored pose),
weighted by how well it explains the hull (`mirror_mode`): a silhouette barely tells
left from right, and where the hull cannot, the dynamics decide. And
(`with_direct_mode`, also `make_tracker`'s default) a mode at the direct detection:
the observation model's optimum in the basin of the training pose nearest M1's joint
angles (`direct_detection`), weighted the same way (`mode_weight`): where f^-1 lands in another basin of
the hull's residual than the direct regression points to, both stay in the
likelihood. With `start="direct"` (`with_start`) the two swap roles: M4/M5's f^-1 is
the refinement from the direct detection's training pose, and the direct mode sits at
the one from the inverse RVM's prediction (`tracker_input`).

Degenerate frames: a hull with fewer than `min_surface` surface voxels (empty
silhouettes, a subject out of view) is a missing observation: it adds no likelihood,
draws no particle around f^-1 and keeps the orientation, and the dynamics carry the
particles, and the last frames' f^-1 that the jump and the detection particles read,
through it. After more than `max_gap` such frames in a row the track is
lost: the next good frame re-seeds the particles around f^-1 of its descriptor, with
a full-circle orientation search, as the first frame does.
No NaN arises: weights live in log space and every ratio has a floor.

Gradients: the step is differentiable in the continuous parameters (nu or nu_scale, w, C^p,
process noise, through reparameterised noise). The orientation is a discrete argmax
and resampling and the choice of the particles drawn around f^-1 pick indices; all
are constants for the gradient (the resampled particles keep their pathwise
gradient, the standard stop-gradient estimator).

Methods (`Tracker.method`): "M1" direct detection (RVM descriptor -> joint angles),
"M2" detection through the descriptor PCA, "M3" detection through f^-1 and the pose
regression, "M4" the particle filter without the visual hull constraint (the
likelihood compares each particle with f^-1(v)), "M5" the proposed method. M1-M3
find the orientation against the training descriptors.
"""

from __future__ import annotations

import dataclasses
import functools
import warnings
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxvh import carve, descriptor, gpdm, pca, rvm
from jaxvh import model as model_lib
from jaxvh.cameras import Rig
from jaxvh.model import Model
from jaxvh.synth import mocap

METHODS = ("M1", "M2", "M3", "M4", "M5")
ORIENTATIONS = ("training", "particles")
INVERSES = ("refined", "rvm")
STARTS = ("rvm", "direct")
LIKELIHOODS = ("adaptive", "fixed")
MIN_LIKELIHOOD_WIDTH = 1e-4  # floor of the adaptive nu_t, latent units^2 (a hull explained exactly)
# Unusable frames in a row the dynamics bridge (Degenerate frames, above): of 1, 3, 5
# and 15, the longest gap up to which bridging erred less than re-seeding on
# validation subjects 6-7 (README, Tracking: empty frames).
MAX_GAP = 3


class Tracker(eqx.Module):
    """A model ready to track with one rig: the carving plan, the subject's height
    body_height () m, and the static settings of the step (orientation: how M4/M5
    find theta-hat, one of ORIENTATIONS; inverse: how f^-1 is computed, one of
    INVERSES, see `inverse`; likelihood: M4/M5's likelihood width, one of
    LIKELIHOODS, see `likelihood_width`; max_gap: the unusable frames in a row that
    the dynamics bridge before the track counts as lost; templates: (N, D) the
    descriptors the orientation is matched against, None for the model's training
    descriptors, see `with_hull_templates`; mirror_partners: (N, d) the latent point of
    each training point's mirror-image pose, None for no mirror mode, see
    `with_mirror_mode`; direct_mode: whether M4/M5's likelihood has a mode at the
    direct detection, see `with_direct_mode`; start: where M4/M5's refinement of
    f^-1 starts, one of STARTS, see `tracker_input`)."""

    model: Model
    plan: carve.CarvePlan
    body_height: jax.Array
    method: str = eqx.field(static=True, default="M5")
    n_particles: int = eqx.field(static=True, default=256)
    subdivisions: int = eqx.field(static=True, default=4)
    window: int = eqx.field(static=True, default=8)
    max_gap: int = eqx.field(static=True, default=MAX_GAP)
    min_surface: int = eqx.field(static=True, default=50)
    orientation: str = eqx.field(static=True, default="training")
    inverse: str = eqx.field(static=True, default="refined")
    likelihood: str = eqx.field(static=True, default="adaptive")
    templates: jax.Array | None = None
    mirror_partners: jax.Array | None = None
    direct_mode: bool = eqx.field(static=True, default=False)
    start: str = eqx.field(static=True, default="rvm")

    @property
    def n_candidates(self) -> int:
        return self.model.config.descriptor.n_azimuth * self.subdivisions


class TrackerParams(NamedTuple):
    """Continuous hyperparameters (arrays, differentiable): nu (likelihood width, latent
    units squared, with likelihood="fixed"), nu_scale (with "adaptive": nu_t is 2
    nu_scale times the least-squares variance of f^-1, `likelihood_width`),
    w_particle / w_input (reliability weights of (10)), penalty_const (C^p of (8),
    radius units / H), process_noise (latent std per frame, added to the GPDM's
    dynamics noise), ess_threshold (fraction of n_particles), seed_spread (latent
    std of re-seeded particles and of the detection proposal), detection_fraction
    (share of the particles drawn around f^-1 of each frame's hull, in [0, 1]),
    jump_probability (prior probability per frame that the pose leaves the dynamics
    for where they carry the last frame's f^-1, in [0, 1]), rival_decay (the factor
    per frame of the rival orientation's evidence, in [0, 1]) and rival_margin (the
    evidence, in cross-correlation units, at which theta-hat jumps to the rival; the
    two steer a discrete choice: no gradient flows through them)."""

    nu: jax.Array
    w_particle: jax.Array
    w_input: jax.Array
    penalty_const: jax.Array
    process_noise: jax.Array
    ess_threshold: jax.Array
    seed_spread: jax.Array
    detection_fraction: jax.Array
    jump_probability: jax.Array
    nu_scale: jax.Array
    rival_decay: jax.Array
    rival_margin: jax.Array


NU_SCALE = 15.0  # chosen on validation subjects 6-7 among 5, 15, 45, 135 (README, Table 1)
RIVAL_DECAY, RIVAL_MARGIN = 0.9, 0.02   # validation subjects 6-7 (README, Table 1)


def default_params() -> TrackerParams:
    """The paper's nu = 0.07 and w_particle = 1, and ours for the rest (nu_scale chosen
    on validation subjects, see the README's Table 1 notes). w_input = 0.1,
    not the paper's 10: sigma_V^2 of our unit-variance observation kernel lies in
    [0, 1], so with w = 10 the carving (9) could move r_vh by at most 1 - e^-0.1 =
    9.5 % of the gap (0.15 % at f^-1 of the studio's hulls) and did nothing; 0.1 was
    chosen on validation subjects (see the README's Table 1 notes)."""
    f = lambda v: jnp.asarray(v, jnp.float32)
    return TrackerParams(nu=f(0.07), w_particle=f(1.0), w_input=f(0.1),
                         penalty_const=f(0.1), process_noise=f(0.05),
                         ess_threshold=f(0.5), seed_spread=f(0.1),
                         detection_fraction=f(0.1), jump_probability=f(1e-4),
                         nu_scale=f(NU_SCALE), rival_decay=f(RIVAL_DECAY),
                         rival_margin=f(RIVAL_MARGIN))


_FRACTIONS = ("ess_threshold", "detection_fraction", "jump_probability", "rival_decay")


def parse_params(overrides: str) -> tuple[TrackerParams, dict]:
    """The default parameters with "name=number,..." overrides (e.g.
    "process_noise=0.2,nu=0.07"); (params, the overrides as a dict). ValueError names a
    malformed pair or an unknown name."""
    pairs = {}
    for item in filter(None, overrides.split(",")):
        name, sep, value = item.partition("=")
        try:
            number = float(value)
        except ValueError:
            number = float("nan")
        if not sep or not np.isfinite(number):
            raise ValueError(f"tracker parameter {item!r} is not name=<finite number>")
        pairs[name.strip()] = number
    unknown = set(pairs) - set(TrackerParams._fields)
    if unknown:
        raise ValueError(f"unknown tracker parameters {sorted(unknown)}; the names are "
                         f"{', '.join(TrackerParams._fields)}")
    for name, value in pairs.items():
        if name in _FRACTIONS:
            ok, need = 0 <= value <= 1, "lie in [0, 1]"
        elif name == "process_noise":
            ok, need = value >= 0, "be >= 0"
        else:
            ok, need = value > 0, "be positive"
        if not ok:
            raise ValueError(f"tracker parameter {name} must {need}, got {value}")
    params = default_params()._replace(
        **{k: jnp.asarray(v, jnp.float32) for k, v in pairs.items()})
    return params, pairs


class TrackerState(NamedTuple):
    """key; particles (P, d) latent points drawn for this frame from the predictive
    prior, the Gaussian mixture sum_j w_j N(x; prior_means_j, prior_spread^2 I) with
    prior_means (P, d), log-weights log_weights (P,) (normalised) and prior_spread ()
    latent std; history (P, order - 1, d) the points before each particle on its
    path, newest first (what the GPDM's dynamics of that order read besides it; none
    for the paper's order 1); last_inputs (order, d) f^-1 of the last hulls, newest
    first (the dynamics' prediction in place of an unusable frame's); theta_step ()
    int32 index of the last orientation candidate; rival_evidence () the decayed sum
    of how far the best candidate outside the window beat the best inside it; missed
    () int32 the unusable frames since the last usable one; lost () bool: re-seed and
    search the full circle at the next good frame (before the first, and after more
    than Tracker.max_gap missed)."""

    key: jax.Array
    particles: jax.Array
    prior_means: jax.Array
    log_weights: jax.Array
    prior_spread: jax.Array
    history: jax.Array
    last_inputs: jax.Array
    theta_step: jax.Array
    rival_evidence: jax.Array
    missed: jax.Array
    lost: jax.Array


class Estimate(NamedTuple):
    """joint_angles (J,) degrees; latent (d,) volume latent; theta () rad, the rotation
    that turns the hull into the body's own heading (heading = -theta); valid () bool
    (the hull was usable); ess () effective sample size; overflow () bool (a carving
    list overflowed: raise its size in the plan); likelihood_width () nu_t latent
    units^2 (M4, M5; 0 for M1-M3)."""

    joint_angles: jax.Array
    latent: jax.Array
    theta: jax.Array
    valid: jax.Array
    ess: jax.Array
    overflow: jax.Array
    likelihood_width: jax.Array


def make_tracker(model: Model, rig: Rig, grid: carve.Grid, *, method: str = "M5",
                 body_height: float | None = None, n_particles: int = 256,
                 subdivisions: int = 4, window: int = 8, max_gap: int = MAX_GAP,
                 min_surface: int = 50,
                 orientation: str = "training", inverse: str = "refined",
                 likelihood: str = "adaptive", sample_silhouettes=None, templates_from=None,
                 mirror_mode: bool = True, direct_mode: bool = True, start: str = "rvm",
                 **plan_options) -> Tracker:
    """A Tracker for `rig` and `grid`. body_height m of the tracked subject (default:
    the training subject's; `estimate_body_height` gives one from silhouettes);
    sample_silhouettes: frames (each (C, H, W) bool) to size the carving's fixed cell
    lists from (`carve.sized_for`), for hulls larger than the defaults expect;
    templates_from: the training subject seen by `rig` (a `jaxvh.synth.Sequence`), whose
    hulls the orientation is matched against too (`with_hull_templates`); mirror_mode
    (default): M4/M5 weigh each particle by a second likelihood mode at the mirror image
    of f^-1 too (`with_mirror_mode`; chosen on validation subjects, see the README);
    direct_mode (default): and by one at the direct detection (`with_direct_mode`; chosen
    on validation subjects too); start: where M4/M5's f^-1 is refined from (`with_start`)."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if orientation not in ORIENTATIONS:
        raise ValueError(f"orientation must be one of {ORIENTATIONS}, got {orientation!r}")
    if inverse not in INVERSES:
        raise ValueError(f"inverse must be one of {INVERSES}, got {inverse!r}")
    if likelihood not in LIKELIHOODS:
        raise ValueError(f"likelihood must be one of {LIKELIHOODS}, got {likelihood!r}")
    if start not in STARTS:
        raise ValueError(f"start must be one of {STARTS}, got {start!r}")
    if n_particles < 1 or subdivisions < 1 or window < 0 or max_gap < 0:
        raise ValueError("n_particles and subdivisions must be >= 1, window and max_gap >= 0")
    p = carve.plan(rig, grid, **plan_options)
    if sample_silhouettes is not None:
        p = carve.sized_for(p, sample_silhouettes)
    tracker = Tracker(model, p, jnp.float32(model.body_height), method, n_particles,
                      subdivisions, window, max_gap, min_surface, orientation, inverse,
                      likelihood)
    if templates_from is not None:      # at the training subject's height, the model's
        tracker = with_hull_templates(tracker, templates_from)
    if mirror_mode:
        tracker = with_mirror_mode(tracker)
    if direct_mode:
        tracker = with_direct_mode(tracker)
    tracker = with_start(tracker, start)
    return tracker if body_height is None else with_body_height(tracker, body_height)


def with_method(tracker: Tracker, method: str) -> Tracker:
    """The same tracker (carving plan shared, not rebuilt) running another method."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    return dataclasses.replace(tracker, method=method)


def with_body_height(tracker: Tracker, body_height: float) -> Tracker:
    """The same tracker for a subject of `body_height` m (no recompilation)."""
    height = float(body_height)
    if not (np.isfinite(height) and 0.5 < height < 3.0):
        raise ValueError(f"body_height must be a person's height in metres, got {height}")
    return eqx.tree_at(lambda t: t.body_height, tracker, jnp.float32(height))


def hull_templates(tracker: Tracker, sequence) -> np.ndarray:
    """(N, D) descriptors of a sequence's visual hulls under the tracker's rig, each
    at the candidate orientation nearest its true heading (within half a candidate's
    step, `360 / n_candidates / 2` degrees), one per frame with a usable hull that fits
    the carving lists (a frame that overflows them is left out, with a warning). The
    sequence (a `jaxvh.synth.Sequence`, or anything with `root_rotation` (T, 3, 3)
    and `frame_silhouettes(t)`) is the training subject seen by this rig, and the
    tracker's body height is that subject's (the model's, `make_tracker`'s default)."""
    rig, own = tracker.plan.rig, getattr(sequence, "rig", None)
    if own is not None and not (
            (own.n_cameras, own.width, own.height) == (rig.n_cameras, rig.width, rig.height)
            and all(np.allclose(getattr(own, k), getattr(rig, k), atol=1e-6)
                    for k in ("K", "R", "t", "dist"))):
        raise ValueError("the sequence's rig is not the tracker's: hull templates must be "
                         "seen by the cameras that track (the same subset of them)")
    n = tracker.n_candidates
    theta = -model_lib.heading(sequence.root_rotation)
    steps = np.round(theta / (2 * np.pi / n)).astype(int) % n
    out, overflowed = [], 0
    for t, k in enumerate(steps):
        sil = jnp.asarray(carve.check_silhouettes(rig, sequence.frame_silhouettes(t)))
        V, valid, overflow = _observe_jit(tracker, sil)
        overflowed += bool(valid & overflow)
        if bool(valid & ~overflow):
            out.append(np.asarray(V[k]))
    if overflowed:
        warnings.warn(f"{overflowed} frames of the template sequence overflowed the carving "
                      "lists and give no template (size them on it too: carve.sized_for)")
    if not out:
        raise ValueError("no frame of the sequence has a usable visual hull")
    return np.stack(out)


def with_hull_templates(tracker: Tracker, sequence) -> Tracker:
    """The same tracker matching its orientation against the model's training
    descriptors and the training subject's hulls seen by this rig
    (`hull_templates(tracker, sequence)`). The training descriptors come from refined
    volumes; with few cameras the phantom volumes of the hull can match them better
    turned than at the true heading, and the rig's own hulls, which carry the same
    phantom volumes, do not (README, *Orientation templates*)."""
    hulls = jnp.asarray(hull_templates(tracker, sequence), jnp.float32)
    train = jnp.asarray(tracker.model.train_descriptors, jnp.float32)
    return dataclasses.replace(tracker, templates=jnp.concatenate([train, hulls]))


def with_mirror_mode(tracker: Tracker) -> Tracker:
    """The same tracker with the mirror mode (`mirror_mode`): each training latent point
    paired with the training point whose pose (`pose_from_latent`) lies nearest its
    mirror image (`jaxvh.synth.mocap.mirror_partners`)."""
    m = tracker.model
    X = jnp.asarray(m.train_latent, jnp.float32)
    poses = jax.vmap(lambda x: pose_from_latent(m, x))(X)
    partner, _ = mocap.mirror_partners(poses, m.joint_names)
    return dataclasses.replace(tracker, mirror_partners=X[partner])


def with_direct_mode(tracker: Tracker) -> Tracker:
    """The same tracker with the direct mode in M4/M5's likelihood: a mode at the other
    start's optimum (`tracker_input`) weighted by `mode_weight`."""
    return dataclasses.replace(tracker, direct_mode=True)


def with_start(tracker: Tracker, start: str) -> Tracker:
    """The same tracker refining M4/M5's f^-1 from `start` (one of STARTS, see
    `tracker_input`)."""
    if start not in STARTS:
        raise ValueError(f"start must be one of {STARTS}, got {start!r}")
    return dataclasses.replace(tracker, start=start)


def mode_weight(tracker: Tracker, params: TrackerParams, v, x_in, b):
    """log weight () of a second likelihood mode at b (d,) beside f^-1(v) = x_in (d,):
    the observation model's evidence at the scale of the adaptive width,
    exp(-(r_b - r_a) / (2 nu_scale s^2)) with r = |W (v - mu_V(.))|^2 and s^2 = r_a /
    (D - d) (the quadratic expansion of r about x_in that `likelihood_width` rests
    on), at most 1: a mode that explains the hull worse than f^-1 vanishes, one that
    explains it as well leaves the choice to the dynamics."""
    g = tracker.model.gpdm
    r_a, r_b = (jnp.sum(gpdm.weighted_residual(g, x, v) ** 2) for x in (x_in, b))
    D, d = v.shape[0], x_in.shape[0]
    log_w = -(r_b - r_a) * (D - d) / (2 * params.nu_scale * r_a + 1e-30)
    return jnp.minimum(jnp.where(jnp.isfinite(log_w), log_w, -jnp.inf), 0.0)


def mirror_mode(tracker: Tracker, params: TrackerParams, v, x_in):
    """The likelihood mode of M4/M5 at the mirror image of f^-1(v) = x_in (d,): (b (d,),
    log weight () by `mode_weight`). b is the mirror partner of x_in's nearest training
    point (`with_mirror_mode`) plus x_in's offset from that point: where the hull tells
    a pose from its mirror image the mode vanishes, where it does not the dynamics
    decide between them."""
    X = tracker.model.train_latent
    near = jnp.argmin(jnp.sum((X - x_in) ** 2, 1))
    b = tracker.mirror_partners[near] + (x_in - X[near])
    return b, mode_weight(tracker, params, v, x_in, b)


def direct_detection(model: Model, v):
    """The direct detection of v (D,) in the latent space, c (d,): the latent point of the
    training pose nearest M1's joint angles of v (the direct RVM), refined on v
    (`gpdm.invert`): the observation model's optimum in that pose's basin. The hull's
    residual has several basins, and f^-1, started from the inverse RVM, may settle
    in another (on a crawl, the legs' phase half a cycle on)."""
    angles, _ = rvm.predict(model.direct_map, v)
    near = jnp.argmin(jnp.sum((model.train_joint_angles - angles) ** 2, 1))
    return gpdm.invert(model.gpdm, v, model.train_latent[near])


def tracker_input(tracker: Tracker, v, x_refined):
    """M4/M5's f^-1 of v (D,) and the other start's optimum, ((d,), (d,)), given f^-1
    from the inverse RVM's prediction, x_refined (d,) (`refine`): start "rvm" gives
    (x_refined, `direct_detection`), "direct" (`direct_detection`, x_refined). The
    first is x_in, which the particles are drawn and weighed around; the second is the
    direct mode's point, weighted by `mode_weight` (where it explains the hull nearly
    as well as x_in, the dynamics decide between the two)."""
    c = direct_detection(tracker.model, v)
    return (x_refined, c) if tracker.start == "rvm" else (c, x_refined)


def estimate_body_height(tracker: Tracker, silhouettes_frames) -> float:
    """Body height m from the visual hull: the median over frames (F, C, H, W) of the
    hull's top above the floor (raised arms in some frames do not dominate)."""
    tops = []
    for sil in silhouettes_frames:
        hull = _carve_jit(tracker.plan, jnp.asarray(carve.check_silhouettes(tracker.plan.rig, sil)))
        occ = np.asarray(carve.to_dense(tracker.plan, hull))
        if occ.any():
            k = np.flatnonzero(occ.any(axis=(0, 1)))[-1]
            g = tracker.plan.grid
            tops.append(g.origin[2] + (k + 1) * g.voxel_size
                        - tracker.model.config.descriptor.floor)
    if not tops:
        raise ValueError("no frame has a visual hull: cannot estimate the body height")
    return float(np.median(tops))


_carve_jit = eqx.filter_jit(carve.carve)


def _ncc(a, b):
    """Normalised cross-correlation of the paper (no mean removal); (D,), (D,) -> ()."""
    return jnp.dot(a, b) / jnp.sqrt(jnp.dot(a, a) * jnp.dot(b, b) + 1e-12)


def _observe(tracker: Tracker, silhouettes):
    """Silhouettes -> descriptors at every orientation candidate (T, D), whether the
    hull is usable, and the overflow flag."""
    p = tracker.plan
    cfg = tracker.model.config.descriptor
    hull = carve.carve(p, silhouettes)
    axis = carve.occupied_median_xy(p, hull)
    count, rsum = descriptor.hull_fine_histogram(p, hull, axis, tracker.body_height,
                                                 tracker.subdivisions, config=cfg)
    steps = jnp.arange(tracker.n_candidates)
    V = descriptor.shifted_descriptors(count, rsum, steps, config=cfg)
    return V, jnp.sum(count) >= tracker.min_surface, hull.overflow


_observe_jit = eqx.filter_jit(_observe)


def _training_scores(tracker: Tracker, V):
    """Each candidate's best cross-correlation with a training descriptor (or one of
    `Tracker.templates`); (T, D) -> (T,)."""
    train = tracker.model.train_descriptors if tracker.templates is None else tracker.templates
    return jnp.max(jax.vmap(lambda v: jax.vmap(lambda t: _ncc(v, t))(train))(V), axis=1)


def _choose_orientation(tracker: Tracker, params: TrackerParams, scores, lost, prev_step,
                        evidence, valid=True):
    """(index, evidence) of the orientation from the candidates' scores (T,): the best
    over the full circle when lost; else the best within `window` candidates of
    `prev_step`, or the rival (the best outside them) once the rival's evidence
    (rival_decay times the last frame's `evidence`, plus by how much it beats the
    window's best now) exceeds rival_margin, which resets it. An unusable frame
    (valid False) keeps `prev_step` and `evidence`."""
    n = tracker.n_candidates
    dist = jnp.abs((jnp.arange(n) - prev_step + n // 2) % n - n // 2)
    inside = dist <= tracker.window
    best = jnp.argmax(jnp.where(inside, scores, -jnp.inf))
    rival = jnp.argmax(jnp.where(inside, -jnp.inf, scores))
    gain = jnp.where(jnp.all(inside), 0.0, scores[rival] - scores[best])
    accrued = params.rival_decay * evidence + gain
    switch = accrued > params.rival_margin
    index = jnp.where(lost, jnp.argmax(scores), jnp.where(switch, rival, best))
    return (jnp.where(valid, index, prev_step).astype(jnp.int32),
            jnp.where(valid, jnp.where(lost | switch, 0.0, accrued), evidence))


def inverse(model: Model, v, how: str = "refined"):
    """f^-1: descriptor (D,) -> volume latent (d,). "rvm": the RVM's prediction (the
    paper's); "refined": that prediction refined to the latent point most likely to
    have produced v under the GPDM's observation model (`gpdm.invert`). The RVM
    averages over its relevance vectors and lands between training poses; the
    refinement inverts the GPDM's own map (see the README's Table 1 notes)."""
    x, _ = rvm.predict(model.inverse_map, v)
    return refine(model, v, x, how)


def refine(model: Model, v, x_rvm, how: str):
    """f^-1(v) (d,) from the RVM's prediction x_rvm (d,) of descriptor v (D,), for a
    caller that needs both (`inverse` from v alone)."""
    if how not in INVERSES:
        raise ValueError(f"inverse must be one of {INVERSES}, got {how!r}")
    return gpdm.invert(model.gpdm, v, x_rvm) if how == "refined" else x_rvm


def likelihood_width(tracker: Tracker, params: TrackerParams, v, x_in):
    """nu_t () latent units^2 of this frame's likelihood exp(-|x^theta - x|^2 / nu_t),
    given the hull's descriptor v (D,) and f^-1(v) = x_in (d,). "fixed": the paper's
    nu. "adaptive": 2 nu_scale `gpdm.invert_variance(v, x_in)`, a Gaussian likelihood whose
    variance per dimension is nu_scale times that of f^-1 (the least-squares variance
    treats the residual as noise around the right pose; on a new subject it is mostly
    the observation model's misfit, which moves f^-1, so the variance alone is too
    small: `experiments/latent_calibration.py`), floored at MIN_LIKELIHOOD_WIDTH:
    sharp where the hull pins the pose down (tight clothing, many cameras), broad
    where it does not, so that the dynamics carry the track there."""
    if tracker.likelihood == "fixed":
        return params.nu
    width = 2 * params.nu_scale * gpdm.invert_variance(tracker.model.gpdm, v, x_in)
    return jnp.maximum(jnp.where(jnp.isfinite(width), width, params.nu), MIN_LIKELIHOOD_WIDTH)


def pose_from_latent(model: Model, x):
    """Volume latent (d,) -> joint angles (J,) through the pose RVM and PCA."""
    z, _ = rvm.predict(model.pose_map, x)
    return pca.inverse(model.pose_pca, z)


def _systematic_resample(key, log_weights, n: int):
    """Indices (n,) of systematic resampling from normalised log-weights (P,)."""
    cdf = jnp.cumsum(jnp.exp(log_weights))
    u = (jax.random.uniform(key) + jnp.arange(n)) / n
    return jnp.clip(jnp.searchsorted(cdf, u * cdf[-1]), 0, log_weights.shape[0] - 1)


def init(tracker: Tracker, params: TrackerParams, key, first_silhouettes=None) -> TrackerState:
    """Initial state: particles around f^-1 of the first frame's hull, at the
    orientation that best matches the training descriptors. Without a first frame
    (or with an unusable one), the first `step` seeds them."""
    d = tracker.model.latent_dim
    P = tracker.n_particles
    order = tracker.model.gpdm.order
    state = TrackerState(key=key, particles=jnp.zeros((P, d), jnp.float32),
                         prior_means=jnp.zeros((P, d), jnp.float32),
                         log_weights=jnp.full(P, -jnp.log(P), jnp.float32),
                         prior_spread=jnp.asarray(params.seed_spread, jnp.float32),
                         history=jnp.zeros((P, order - 1, d), jnp.float32),
                         last_inputs=jnp.zeros((order, d), jnp.float32),
                         theta_step=jnp.int32(0), rival_evidence=jnp.float32(0.0),
                         missed=jnp.int32(0), lost=jnp.bool_(True))
    if first_silhouettes is None:
        return state
    sil = carve.check_silhouettes(tracker.plan.rig, first_silhouettes)
    return _seed_jit(tracker, params, state, jnp.asarray(sil))


def _seed(tracker, params, state, silhouettes):
    V, valid, _ = _observe(tracker, silhouettes)
    step_idx, _ = _choose_orientation(tracker, params, _training_scores(tracker, V), True, 0, 0.0)
    key, sub = jax.random.split(state.key)
    x_in = inverse(tracker.model, V[step_idx], tracker.inverse)
    if tracker.method in ("M4", "M5") and tracker.start == "direct":
        x_in, _ = tracker_input(tracker, V[step_idx], x_in)
    seeded = _seeded(state._replace(key=key), params, x_in,
                     _around(params, sub, x_in, tracker.n_particles))
    seeded = seeded._replace(last_inputs=jnp.broadcast_to(x_in, state.last_inputs.shape),
                             theta_step=step_idx)
    return jax.tree.map(lambda new, old: jnp.where(valid, new, old), seeded,
                        state._replace(key=key))._replace(lost=~valid)


_seed_jit = eqx.filter_jit(_seed)


def _around(params, key, x_in, n: int):
    """n (n, d) latent points drawn from N(x_in, seed_spread^2 I), x_in (d,)."""
    return x_in + params.seed_spread * jax.random.normal(key, (n, x_in.shape[0]), x_in.dtype)


def _at_rest(points, history):
    """Histories like `history` (P, order - 1, d) for points (P, d) that stood still."""
    return jnp.broadcast_to(points[:, None], history.shape)


def _seeded(state, params, x_in, seeds):
    """The state whose predictive prior is N(x_in, seed_spread^2 I), drawn as seeds (P, d)
    (each at rest: its history is itself)."""
    P = seeds.shape[0]
    return state._replace(particles=seeds, prior_means=jnp.broadcast_to(x_in, seeds.shape),
                          history=_at_rest(seeds, state.history),
                          log_weights=jnp.full(P, -jnp.log(P), seeds.dtype),
                          prior_spread=jnp.asarray(params.seed_spread, seeds.dtype))


def _log_gaussian(x, mean, spread):
    """log N(x; mean, spread^2 I) of points (..., d) around mean (..., d), spread ()."""
    d = x.shape[-1]
    return (-0.5 * jnp.sum((x - mean) ** 2, -1) / spread**2
            - d * jnp.log(spread) - 0.5 * d * jnp.log(2 * jnp.pi))


def reliability(model: Model, x, w):
    """c(x) (10) of a latent point x (d,): exp(-sigma^2_V(x) / w), ()."""
    return jnp.exp(-gpdm.sigma2_V(model.gpdm, x) / w)


def particle_descriptors(model: Model, xs, w):
    """f(x_i) (5), (P, D), and c(x_i) (10) with weight w, (P,), of latent points xs (P, d)."""
    f = jax.vmap(lambda x: gpdm.mu_V(model.gpdm, x))(xs)
    return f, jax.vmap(lambda x: reliability(model, x, w))(xs)


def visual_hull_constraint(v, f, c, c_in, penalty_const):
    """The visual hull constraint, (8) and (9), of the hull's descriptor v (D,) against
    the particles' descriptors f (P, D) (each [counts, mean radii], radius half
    last), with their reliabilities c (P,) and that of the input c_in ().

    Returns the carved descriptors (P, D): in each bin where the particle's radius
    r_rv lies inside the hull's r_vh, r_vh moves towards r_rv by the share
    (1 - c_in) c_i of the gap (9), counts and the other bins unchanged; and the
    penalties (P,) sum_b max(r_rv - r_vh, 0) + C^p (8), in radius units.
    """
    nb = v.shape[0] // 2
    r_vh, r_rv = v[nb:], f[:, nb:]
    shrink = (r_vh - r_rv) * (1 - c_in) * c[:, None]
    carved = jnp.where(r_rv < r_vh, r_vh - shrink, r_vh)
    penalty = jnp.sum(jnp.maximum(r_rv - r_vh, 0), axis=1) + penalty_const
    return jnp.concatenate([jnp.broadcast_to(v[:nb], carved.shape), carved], 1), penalty


def log_likelihood(model: Model, params: TrackerParams, method: str, v, x_rvm, x_in, nu,
                   particles, modes=()):
    """log of (6) up to a constant, (P,), of particles (P, d) given the hull's descriptor
    v (D,), the RVM's f^-1 of it x_rvm (d,), f^-1 of it x_in (d,) and the width nu ().

    M4: -|x_in - x_i|^2 / nu + log c(x_i). M5: x_in replaced by f^-1 of each particle's
    carved descriptor (9) (the RVM's, shifted by what the refinement moved x_in; no
    shift with inverse="rvm"), and - log P_i (8). modes: pairs (b (d,), log weight ())
    of `mirror_mode` and the direct mode (`tracker_input`); with them the Gaussian term is the mixture of
    the one at x_in (x^theta_i) and, with each weight, the same at each b (x^theta_i +
    b - x_in)."""
    if method not in ("M4", "M5"):
        raise ValueError(f"only M4 and M5 weigh particles, got method {method!r}")
    f, c = particle_descriptors(model, particles, params.w_particle)

    def fit(x_theta):   # -|x^theta_i - x_i|^2 / nu, mixed with the modes'
        terms = [-jnp.sum((x_theta - particles) ** 2, 1) / nu]
        terms += [log_w - jnp.sum((x_theta + (b - x_in) - particles) ** 2, 1) / nu
                  for b, log_w in modes]
        return functools.reduce(jnp.logaddexp, terms)

    if method == "M4":
        return fit(x_in) + jnp.log(c + 1e-30)
    v_carved, penalty = visual_hull_constraint(v, f, c, reliability(model, x_in, params.w_input),
                                               params.penalty_const)
    x_carved, _ = jax.vmap(lambda u: rvm.predict(model.inverse_map, u))(v_carved)
    return fit(x_carved + (x_in - x_rvm)) + jnp.log(c + 1e-30) - jnp.log(penalty)


def propose(model: Model, params: TrackerParams, state: TrackerState, key, x_in, valid):
    """This frame's particles (P, d), their histories (P, order - 1, d) and log p(x_i) -
    log q(x_i) (P,), given f^-1 of the hull x_in (d,) and whether the hull is usable,
    valid () bool.

    The proposal q draws each particle from the predictive prior of `state` (one of
    its components, uniformly: the state's particles) or, with probability
    detection_fraction (0 on an unusable frame), from N(x_in, seed_spread^2 I); when
    the track is lost it draws them all there (a re-seed, whose prior is that
    Gaussian). The prior p mixes the predictive prior with a jump, with probability
    jump_probability, to where the dynamics carry the last frames' f^-1,
    N(mu_X(last_inputs), (seed_spread^2 + prior_spread^2) I): the pose may leave the
    cloud for two detections that agree. Without it, a particle drawn around x_in
    far from a lost cloud would get no weight. A particle drawn from the prior keeps
    its component's history; one drawn around x_in takes the last frames' f^-1 as
    its own (its own position when the track was lost)."""
    P = state.particles.shape[0]
    k_seed, k_detect = jax.random.split(key)
    around_input = _around(params, k_seed, x_in, P)
    prior = jax.tree.map(lambda new, old: jnp.where(state.lost & valid, new, old),
                         _seeded(state, params, x_in, around_input), state)
    detect = jnp.where(valid, params.detection_fraction, 0.0)
    drawn = jax.random.uniform(k_detect, (P,)) < detect
    particles = jnp.where(drawn[:, None], around_input, prior.particles)
    input_history = jnp.where(state.lost, _at_rest(around_input, state.history),
                              jnp.broadcast_to(state.last_inputs[:-1], state.history.shape))
    history = jnp.where(drawn[:, None, None], input_history, prior.history)

    log_n = _log_gaussian(particles[:, None], prior.prior_means[None], prior.prior_spread)
    dynamics = jax.scipy.special.logsumexp(prior.log_weights[None] + log_n, axis=1)
    uniform = jax.scipy.special.logsumexp(log_n, axis=1) - jnp.log(P)
    eps = params.jump_probability
    jump_spread = jnp.sqrt(params.seed_spread**2 + prior.prior_spread**2)
    jump = _log_gaussian(particles, gpdm.mu_X(model.gpdm, prior.last_inputs), jump_spread)
    log_p = jnp.logaddexp(jnp.log1p(-eps) + dynamics, jnp.log(eps) + jump)
    log_q = jnp.logaddexp(jnp.log1p(-detect) + uniform,
                          jnp.log(detect) + _log_gaussian(particles, x_in, params.seed_spread))
    return particles, history, log_p - log_q


def step(tracker: Tracker, params: TrackerParams, state: TrackerState, silhouettes):
    """One frame: (C, H, W) bool silhouettes -> (new state, Estimate). Pure; jit it
    once (`step_jit`), and `lax.scan` it over a sequence (`track`)."""
    model = tracker.model
    P = tracker.n_particles
    V, valid, overflow = _observe(tracker, silhouettes)
    key, k_seed, k_resample, k_noise = jax.random.split(state.key, 4)

    # When lost, the orientation comes from the training descriptors and the particles
    # are re-seeded around f^-1 of that view.
    scores = _training_scores(tracker, V)
    if tracker.method in ("M4", "M5") and tracker.orientation == "particles":
        f, c = particle_descriptors(model, state.particles, params.w_particle)
        ncc = jax.vmap(lambda v: jax.vmap(lambda g: _ncc(v, g))(f))(V)
        tracked = ncc @ c / (jnp.sum(c) + 1e-30)
        scores = jnp.where(state.lost, scores, tracked)
    theta_step, evidence = _choose_orientation(tracker, params, scores, state.lost,
                                               state.theta_step, state.rival_evidence, valid)
    v = V[theta_step]
    x_rvm, _ = rvm.predict(model.inverse_map, v)
    x_in = refine(model, v, x_rvm, tracker.inverse)

    if tracker.method in ("M4", "M5"):
        if tracker.direct_mode or tracker.start == "direct":
            x_in, x_other = tracker_input(tracker, v, x_in)
        nu = likelihood_width(tracker, params, v, x_in)
        particles, history, log_ratio = propose(model, params, state, k_seed, x_in, valid)
        modes = (() if tracker.mirror_partners is None else (mirror_mode(tracker, params, v, x_in),))
        if tracker.direct_mode:
            modes += ((x_other, mode_weight(tracker, params, v, x_in, x_other)),)
        loglik = log_likelihood(model, params, tracker.method, v, x_rvm, x_in, nu, particles,
                                modes)
        log_w = log_ratio + jnp.where(valid, loglik, 0.0)
        log_w = log_w - jax.scipy.special.logsumexp(log_w)
        weights = jnp.exp(log_w)
        latent = weights @ particles
        angles = pose_from_latent(model, latent)
        ess = 1.0 / jnp.sum(weights ** 2)
        # Predict the next frame: resample when the effective sample size is low, then
        # each particle's component is mu_X (7) of it (and of its history), spread by
        # the GPDM's dynamics noise plus process_noise.
        idx = _systematic_resample(k_resample, jax.lax.stop_gradient(log_w), P)
        do_resample = ess < params.ess_threshold * P
        ancestors = jnp.where(do_resample, idx, jnp.arange(P))
        paths = jnp.concatenate([particles[ancestors][:, None], history[ancestors]], 1)
        means = jax.vmap(lambda h: gpdm.mu_X(model.gpdm, h))(paths)
        spread = jnp.sqrt(params.process_noise**2 + gpdm.dynamics_noise(model.gpdm))
        noise = jax.random.normal(k_noise, particles.shape, particles.dtype)
        new_prior = state._replace(particles=means + spread * noise, prior_means=means,
                                   history=paths[:, :-1],
                                   log_weights=jnp.where(do_resample, -jnp.log(P), log_w),
                                   prior_spread=spread.astype(particles.dtype))
    else:
        ess, nu = jnp.float32(P), jnp.float32(0.0)
        new_prior = state
        if tracker.method == "M1":
            angles, _ = rvm.predict(model.direct_map, v)
            latent = x_in
        elif tracker.method == "M2":
            u = pca.transform(model.descriptor_pca, v)
            z, _ = rvm.predict(model.pca_pose_map, u)
            angles, latent = pca.inverse(model.pose_pca, z), x_in
        else:
            angles, latent = pose_from_latent(model, x_in), x_in

    theta = theta_step.astype(jnp.float32) * (2 * jnp.pi / tracker.n_candidates)
    # The last frames' f^-1 move on by f^-1 of this hull, or on an unusable frame by
    # where the dynamics carry them (the missed detection predicted), so that after a
    # bridged gap the jump's target and the detection particles' histories are the
    # right number of frames old; a re-seed sets them at rest, as `init` does, and a
    # lost track keeps them.
    newest = jnp.where(valid, x_in, gpdm.mu_X(model.gpdm, state.last_inputs))
    pushed = jnp.concatenate([newest[None], state.last_inputs[:-1]])
    reseeded = jnp.where(valid, jnp.broadcast_to(x_in, pushed.shape), state.last_inputs)
    missed = jnp.where(valid, 0, state.missed + 1)
    new_state = new_prior._replace(key=key,
                                   last_inputs=jnp.where(state.lost, reseeded, pushed),
                                   theta_step=theta_step, rival_evidence=evidence,
                                   missed=missed,
                                   lost=~valid & (state.lost | (missed > tracker.max_gap)))
    return new_state, Estimate(angles, latent, theta, valid, ess, overflow,
                               jnp.asarray(nu, jnp.float32))


_step_compiled = eqx.filter_jit(step)


def step_jit(tracker: Tracker, params: TrackerParams, state: TrackerState, silhouettes):
    """`step` compiled once per configuration, after checking the silhouettes' shape and
    dtype against the tracker's rig (a clear error instead of a tracing failure)."""
    sil = carve.check_silhouettes(tracker.plan.rig, silhouettes)
    return _step_compiled(tracker, params, state, jnp.asarray(sil))


def unpack_silhouettes(packed, width: int):
    """(..., H, ceil(W / 8)) uint8 rows packed with np.packbits -> (..., H, W) bool."""
    return jnp.unpackbits(packed, axis=-1, count=width).astype(bool)


def track(tracker: Tracker, params: TrackerParams, state: TrackerState, packed_silhouettes):
    """A whole sequence as one `lax.scan` of `step`: (T, C, H, ceil(W/8)) uint8 packed
    silhouettes (as `jaxvh.synth` stores them) -> (final state, Estimate of (T, ...))."""
    width = tracker.plan.rig.width

    def body(s, packed):
        return step(tracker, params, s, unpack_silhouettes(packed, width))

    return jax.lax.scan(body, state, packed_silhouettes)


_track_compiled = eqx.filter_jit(track)


def track_jit(tracker: Tracker, params: TrackerParams, state: TrackerState, packed_silhouettes):
    """`track` compiled once per configuration, after checking the packed silhouettes."""
    rig = tracker.plan.rig
    packed = packed_silhouettes
    expected = (rig.n_cameras, rig.height, -(-rig.width // 8))
    if packed.ndim != 4 or tuple(packed.shape[1:]) != expected or packed.dtype != np.uint8:
        raise ValueError(f"packed silhouettes must be uint8 of shape (T, {expected[0]}, "
                         f"{expected[1]}, {expected[2]}) (np.packbits along the rows), got "
                         f"{packed.dtype} {tuple(packed.shape)}")
    return _track_compiled(tracker, params, state, jnp.asarray(packed))
