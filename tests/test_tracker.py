import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.special
from jax.test_util import check_grads

from jaxvh import gpdm, model, rvm, synth, tracker


@pytest.fixture(scope="module")
def test_seq():
    return synth.generate("walk", "loose", 8, 24, subject=2, seed=0, progress=False)


def _run(tr, params, seq, frames, key=0):
    state = tracker.init(tr, params, jax.random.key(key), frames[0])
    out = []
    for f in frames:
        state, est = tracker.step_jit(tr, params, state, jnp.asarray(f))
        out.append(est)
    return jax.tree.map(lambda *a: np.stack(a), *out)


# M1 and M2 (also tracked by the CI's demo smoke run) and the particles' orientation
# run with -m slow, to keep the default run short.
@pytest.mark.parametrize("method, orientation",
                         [pytest.param(m, "training",
                                       marks=[pytest.mark.slow] if m in ("M1", "M2") else [])
                          for m in tracker.METHODS]
                         + [pytest.param("M5", "particles", marks=pytest.mark.slow)])
def test_every_method_tracks_without_nan_and_finds_the_heading(method, orientation, trained,
                                                               test_seq):
    _, m, _ = trained
    tr = tracker.make_tracker(m, test_seq.rig, test_seq.grid, method=method,
                              body_height=test_seq.subject.height, n_particles=64,
                              orientation=orientation)
    frames = [test_seq.frame_silhouettes(t) for t in range(test_seq.n_frames)]
    est = _run(tr, tracker.default_params(), test_seq, frames)
    assert np.all(np.isfinite(est.joint_angles)) and est.valid.all()
    # Oracle: the mocap root's heading; the estimate is -theta.
    from jaxvh.model import heading
    err = np.degrees(np.abs((-est.theta - heading(test_seq.root_rotation) + np.pi)
                            % (2 * np.pi) - np.pi))
    assert np.median(err) < 30
    rms = np.sqrt(np.mean((est.joint_angles - test_seq.joint_angles) ** 2))
    assert rms < 2 * np.std(test_seq.joint_angles, axis=0).mean() + 5


def test_empty_frame_mid_sequence_is_survived_and_recovered(trained, test_seq):
    _, m, _ = trained
    tr = tracker.make_tracker(m, test_seq.rig, test_seq.grid, method="M5",
                              body_height=test_seq.subject.height, n_particles=64)
    frames = [test_seq.frame_silhouettes(t) for t in range(test_seq.n_frames)]
    gap = 12
    broken = list(frames)
    broken[gap] = np.zeros_like(frames[gap])
    good = _run(tr, tracker.default_params(), test_seq, frames)
    bad = _run(tr, tracker.default_params(), test_seq, broken)
    assert np.all(np.isfinite(bad.joint_angles)) and np.all(np.isfinite(bad.latent))
    assert not bad.valid[gap] and bad.valid[gap + 1:].all()
    err = lambda e: np.sqrt(np.mean((e.joint_angles - test_seq.joint_angles) ** 2, axis=1))
    # Within three frames of the gap the error is back near that of the unbroken track.
    assert err(bad)[gap + 3:].mean() < err(good)[gap + 3:].mean() + 3.0


def test_scan_over_packed_sequence_equals_python_loop(trained, test_seq):
    _, m, _ = trained
    tr = tracker.make_tracker(m, test_seq.rig, test_seq.grid, method="M5",
                              body_height=test_seq.subject.height, n_particles=64)
    params = tracker.default_params()
    frames = [test_seq.frame_silhouettes(t) for t in range(6)]
    loop = _run(tr, params, test_seq, frames)
    state = tracker.init(tr, params, jax.random.key(0), frames[0])
    _, scan = tracker.track_jit(tr, params, state, jnp.asarray(test_seq.packed_silhouettes[:6]))
    np.testing.assert_allclose(np.asarray(scan.joint_angles), loop.joint_angles, atol=1e-3)


def test_step_gradient_in_hyperparameters_matches_finite_differences(trained, test_seq):
    _, m, _ = trained
    tr = tracker.make_tracker(m, test_seq.rig, test_seq.grid, method="M5",
                              body_height=test_seq.subject.height, n_particles=32)
    base = tracker.default_params()._replace(ess_threshold=jnp.float32(0.0))  # no resampling
    frames = jnp.asarray(test_seq.packed_silhouettes[:3])
    state = tracker.init(tr, base, jax.random.key(0), test_seq.frame_silhouettes(0))
    truth = jnp.asarray(test_seq.joint_angles[:3])

    @jax.jit
    def loss(log_nu_scale, log_noise):
        p = base._replace(nu_scale=jnp.exp(log_nu_scale), process_noise=jnp.exp(log_noise))
        _, est = tracker.track(tr, p, state, frames)
        return jnp.mean((est.joint_angles - truth) ** 2)

    args = (jnp.log(base.nu_scale), jnp.log(base.process_noise))
    g = jax.grad(loss, argnums=(0, 1))(*args)
    assert all(np.isfinite(float(x)) for x in g) and any(abs(float(x)) > 0 for x in g)
    check_grads(loss, args, order=1, modes=("rev",), eps=1e-2, atol=0.05, rtol=0.05)


def test_gradient_through_an_empty_frame_is_finite(trained, test_seq):
    """An empty frame (no likelihood, no particle drawn around f^-1: log(0) terms in
    the proposal's density) leaves the hyperparameter gradient finite."""
    _, m, _ = trained
    tr = tracker.make_tracker(m, test_seq.rig, test_seq.grid, method="M5",
                              body_height=test_seq.subject.height, n_particles=32)
    base = tracker.default_params()
    packed = np.array(test_seq.packed_silhouettes[:5])
    packed[2] = 0
    state = tracker.init(tr, base, jax.random.key(0), test_seq.frame_silhouettes(0))
    truth = jnp.asarray(test_seq.joint_angles[:5])

    def loss(log_nu, log_noise):
        p = base._replace(nu=jnp.exp(log_nu), process_noise=jnp.exp(log_noise))
        _, est = tracker.track(tr, p, state, jnp.asarray(packed))
        return jnp.mean((est.joint_angles - truth) ** 2)

    g = jax.grad(loss, argnums=(0, 1))(jnp.log(base.nu), jnp.log(base.process_noise))
    assert all(np.isfinite(float(x)) for x in g) and any(abs(float(x)) > 0 for x in g)


def test_bad_tracker_settings_are_rejected(trained, test_seq):
    _, m, _ = trained
    with pytest.raises(ValueError, match="method"):
        tracker.make_tracker(m, test_seq.rig, test_seq.grid, method="M9")
    with pytest.raises(ValueError, match="method"):
        tracker.with_method(tracker.make_tracker(m, test_seq.rig, test_seq.grid), "M0")
    with pytest.raises(ValueError, match="orientation"):
        tracker.make_tracker(m, test_seq.rig, test_seq.grid, orientation="compass")
    with pytest.raises(ValueError, match="inverse"):
        tracker.make_tracker(m, test_seq.rig, test_seq.grid, inverse="lookup")
    with pytest.raises(ValueError, match="inverse"):
        tracker.inverse(m, m.train_descriptors[0], "lookup")
    with pytest.raises(ValueError, match="likelihood"):
        tracker.make_tracker(m, test_seq.rig, test_seq.grid, likelihood="wide")
    with pytest.raises(ValueError, match="body_height"):
        tracker.make_tracker(m, test_seq.rig, test_seq.grid, body_height=17.0)
    tr = tracker.make_tracker(m, test_seq.rig, test_seq.grid, n_particles=8)
    params = tracker.default_params()
    with pytest.raises(ValueError, match="shape"):
        tracker.init(tr, params, jax.random.key(0), np.zeros((4, 768, 1024), bool))
    state = tracker.init(tr, params, jax.random.key(0))
    with pytest.raises(ValueError, match="8 cameras"):
        tracker.step_jit(tr, params, state, np.zeros((4, 768, 1024), bool))
    with pytest.raises(TypeError, match="bool"):
        tracker.step_jit(tr, params, state, np.zeros((8, 768, 1024), np.uint8))
    with pytest.raises(ValueError, match="packed silhouettes"):
        tracker.track_jit(tr, params, state, np.zeros((3, 8, 768, 1024), np.uint8))


def test_parse_params_overrides_defaults_and_rejects_bad_pairs():
    params, pairs = tracker.parse_params("process_noise=0.2, nu=0.03")
    assert pairs == {"process_noise": 0.2, "nu": 0.03}
    assert float(params.process_noise) == pytest.approx(0.2)
    assert float(params.nu) == pytest.approx(0.03)
    assert float(params.w_input) == float(tracker.default_params().w_input)
    assert tracker.parse_params("")[1] == {}
    assert tracker.parse_params("process_noise=0")[1] == {"process_noise": 0.0}
    for bad, match in [("nu", "name=<finite number>"), ("nu=abc", "name=<finite number>"),
                       ("nu=inf", "name=<finite number>"), ("speed=2", "unknown tracker"),
                       ("nu=0", "nu must be positive"), ("process_noise=-0.1", "be >= 0"),
                       ("nu_scale=0", "nu_scale must be positive"),
                       ("detection_fraction=1.5", r"detection_fraction must lie in \[0, 1\]"),
                       ("jump_probability=-0.01", "jump_probability must lie in")]:
        with pytest.raises(ValueError, match=match):
            tracker.parse_params(bad)


@pytest.mark.parametrize("extra", [0.0, 0.05])
def test_particles_move_by_the_gpdm_dynamics_noise_plus_process_noise(extra, trained, test_seq):
    """From particles all at one training latent point, the next frame's predictive
    prior is centred on mu_X with the GPDM's learned dynamics noise variance plus
    process_noise^2, and its particles scatter so."""
    _, m, _ = trained
    tr = tracker.make_tracker(m, test_seq.rig, test_seq.grid, method="M5",
                              body_height=test_seq.subject.height, n_particles=512)
    params = tracker.default_params()._replace(process_noise=jnp.float32(extra),
                                               detection_fraction=jnp.float32(0.0))
    frame = test_seq.frame_silhouettes(0)
    x0 = m.gpdm.X[10]
    state = tracker.init(tr, params, jax.random.key(1), frame)
    state = state._replace(particles=jnp.broadcast_to(x0, state.particles.shape))
    new, est = tracker.step_jit(tr, params, state, jnp.asarray(frame))
    assert bool(est.valid)
    centre = np.asarray(gpdm.mu_X(m.gpdm, x0))
    expected = float(m.gpdm.dyn.kernel.noise()) + extra**2
    np.testing.assert_allclose(np.asarray(new.prior_means), np.broadcast_to(centre, (512, 6)),
                               atol=1e-4)   # float32 summation order, as below
    assert float(new.prior_spread) ** 2 == pytest.approx(expected, rel=1e-5)
    moved = np.asarray(new.particles, np.float64) - centre
    assert np.abs(moved.mean(0)).max() < 4 * np.sqrt(expected / len(moved))
    assert np.var(moved) == pytest.approx(expected, rel=0.1)     # 3072 samples: +-2.6 %


@pytest.fixture(scope="module")
def trained_second_order(trained):
    """The walking model of `trained`, its GPDM's dynamics of order 2."""
    seq, _, _ = trained
    m, _ = model.train(seq, model.TrainConfig(gpdm_steps=60, dynamics_order=2),
                       progress=False)
    return m


def test_second_order_prior_reads_each_particle_and_the_point_before_it(
        trained_second_order, test_seq):
    """With dynamics of order 2 the predictive prior of a particle at x0 whose path came
    from x_before is centred on mu_X([x0, x_before]), the closed-form GP mean checked
    in test_gpdm, and x0 becomes the history of its successor; a sequence, an empty
    frame in it included, tracks without NaN."""
    m = trained_second_order
    assert m.gpdm.order == 2 and m.config.dynamics_order == 2
    tr = tracker.make_tracker(m, test_seq.rig, test_seq.grid, method="M5",
                              body_height=test_seq.subject.height, n_particles=64)
    params = tracker.default_params()._replace(detection_fraction=jnp.float32(0.0))
    frames = [test_seq.frame_silhouettes(t) for t in range(test_seq.n_frames)]
    state = tracker.init(tr, params, jax.random.key(1), frames[0])
    assert state.history.shape == (64, 1, m.latent_dim)
    assert state.last_inputs.shape == (2, m.latent_dim)
    x0, x_before = m.gpdm.X[10], m.gpdm.X[9]
    state = state._replace(particles=jnp.broadcast_to(x0, state.particles.shape),
                           history=jnp.broadcast_to(x_before, state.history.shape))
    new, _ = tracker.step_jit(tr, params, state, jnp.asarray(frames[0]))
    centre = np.asarray(gpdm.mu_X(m.gpdm, jnp.stack([x0, x_before])))
    # float32: the step and the eager mu_X sum the GP mean in different orders (about
    # 1e-5 apart); a centre that misreads the history (mu_X([x0, x0]), the points
    # swapped, the point two frames back) lies 0.1 or more away.
    np.testing.assert_allclose(np.asarray(new.prior_means), np.broadcast_to(centre, (64, 6)),
                               atol=1e-4)
    np.testing.assert_allclose(np.asarray(new.history)[:, 0], np.broadcast_to(x0, (64, 6)))
    frames[12] = np.zeros_like(frames[12])
    est = _run(tr, tracker.default_params(), test_seq, frames)
    assert np.all(np.isfinite(est.joint_angles)) and not est.valid[12]


def test_a_bridged_gap_predicts_the_missed_inputs_and_a_reseed_sets_them_at_rest(
        trained_second_order, test_seq):
    """Through unusable frames the last frames' f^-1 move on by the dynamics (mu_X, the
    closed-form GP mean checked in test_gpdm), newest first, so the next good frame's
    history is one frame old; once the track is lost they stay, and the re-seed sets
    them all to f^-1 of its frame."""
    m = trained_second_order
    tr = tracker.make_tracker(m, test_seq.rig, test_seq.grid, method="M4", n_particles=16,
                              body_height=test_seq.subject.height, max_gap=2)
    params = tracker.default_params()
    good = jnp.asarray(test_seq.frame_silhouettes(0))
    empty = jnp.zeros_like(good)
    state = tracker.init(tr, params, jax.random.key(0), good)
    for frame in (empty, empty):
        before = np.asarray(state.last_inputs)
        state, _ = tracker.step_jit(tr, params, state, frame)
        predicted = np.asarray(gpdm.mu_X(m.gpdm, jnp.asarray(before)))
        np.testing.assert_allclose(np.asarray(state.last_inputs),
                                   np.stack([predicted, before[0]]), atol=1e-4)  # float32, as above
    before = np.asarray(state.last_inputs)
    state, _ = tracker.step_jit(tr, params, state, good)
    np.testing.assert_array_equal(np.asarray(state.last_inputs)[1], before[0])
    for k in range(4):                # the third empty frame loses the track
        state, _ = tracker.step_jit(tr, params, state, empty)
        if k == 2:
            kept = np.asarray(state.last_inputs)
        assert bool(state.lost) == (k >= 2)
    np.testing.assert_array_equal(np.asarray(state.last_inputs), kept)
    state, _ = tracker.step_jit(tr, params, state, good)
    inputs = np.asarray(state.last_inputs)
    assert not bool(state.lost) and not np.allclose(inputs[0], kept[0])
    np.testing.assert_array_equal(inputs[1], inputs[0])


def test_proposal_weights_give_the_prior_mean_by_importance_sampling(trained):
    """Weighted by exp(log p - log q), the proposed particles (a share drawn around
    f^-1, broad enough to cover the jump target) estimate the prior's first two
    moments in closed form: a mixture of the three-centre predictive prior (weight
    1 - eps) and the jump target N(mu_X(last_inputs), (seed_spread^2 + spread^2) I)."""
    _, m, _ = trained
    P, d = 3000, m.latent_dim
    rng = np.random.default_rng(0)
    centres = rng.normal(size=(3, d)).astype(np.float32)
    comp = rng.integers(0, 3, P)
    log_w = np.log(np.array([0.6, 0.3, 0.1])[comp])
    log_w -= np.log(np.exp(log_w).sum())
    spread, seed_spread = 0.2, 1.0
    means = centres[comp]
    last_input = m.train_latent[5]
    state = tracker.TrackerState(
        key=jax.random.key(0), particles=jnp.asarray(means + spread * rng.normal(size=(P, d))),
        prior_means=jnp.asarray(means), log_weights=jnp.asarray(log_w, jnp.float32),
        prior_spread=jnp.float32(spread), history=jnp.zeros((P, 0, d)),
        last_inputs=last_input[None], theta_step=jnp.int32(0),
        rival_evidence=jnp.float32(0.0), missed=jnp.int32(0), lost=jnp.bool_(False))
    eps, share = 0.2, 0.3
    params = tracker.default_params()._replace(jump_probability=jnp.float32(eps),
                                               detection_fraction=jnp.float32(share),
                                               seed_spread=jnp.float32(seed_spread))
    target = np.asarray(gpdm.mu_X(m.gpdm, last_input), np.float64)
    x_in = jnp.asarray(target + 0.1, jnp.float32)
    x, _, log_ratio = tracker.propose(m, params, state, jax.random.key(3), x_in,
                                      jnp.bool_(True))
    drawn = np.any(np.asarray(x) != np.asarray(state.particles), axis=1)
    assert 0.27 < drawn.mean() < 0.33                   # 3000 draws: +-0.025 at 3 sigma
    x, w = np.asarray(x, np.float64), np.exp(np.asarray(log_ratio, np.float64))
    w /= w.sum()
    jump_var = seed_spread**2 + spread**2
    truth = (1 - eps) * (np.exp(log_w) @ means) + eps * target
    second = ((1 - eps) * (np.exp(log_w) @ (means**2 + spread**2))
              + eps * (target**2 + jump_var))
    ess = 1 / np.sum(w**2)
    for estimate, expected, var in [(w @ x, truth, second - truth**2),
                                    (w @ x**2, second, 2 * second**2)]:
        tol = 5 * np.sqrt(var / ess)
        assert np.all(np.abs(estimate - expected) < tol), (estimate, expected, tol)


def test_a_cloud_locked_far_off_is_recovered_by_the_detection_proposal(trained, test_seq):
    """Particles moved to the training latent point farthest from the track (~3 latent
    units) are back near f^-1 of the hulls at the next frame with the proposal and
    the jump prior; without them the cloud has to travel there (~5 frames). With the
    paper's fixed nu: the adaptive width of this small model (60 training frames) is
    0.3-2.5, as broad as that of walking seen by 4 cameras in Table 1 (median 0.71),
    and so broad a likelihood leaves a far cloud too much weight for a handover in one
    frame."""
    _, m, _ = trained
    tr = tracker.make_tracker(m, test_seq.rig, test_seq.grid, method="M4",
                              body_height=test_seq.subject.height, n_particles=64,
                              likelihood="fixed")
    frames = [jnp.asarray(test_seq.frame_silhouettes(t)) for t in range(test_seq.n_frames)]
    detect = tracker.with_method(tr, "M3")

    def distance_to_detection(params):
        state = tracker.init(tr, params, jax.random.key(0), frames[0])
        for f in frames[:8]:
            state, est = tracker.step_jit(tr, params, state, f)
        X = m.train_latent
        far = X[jnp.argmax(jnp.sum((X - est.latent) ** 2, 1))]
        state = state._replace(particles=jnp.broadcast_to(far, state.particles.shape),
                               prior_means=jnp.broadcast_to(far, state.particles.shape))
        dist = []
        for f in frames[8:]:
            state, est = tracker.step_jit(tr, params, state, f)
            x_in = tracker.step_jit(detect, params, state, f)[1].latent
            dist.append(float(jnp.linalg.norm(est.latent - x_in)))
        return np.array(dist)

    base = tracker.default_params()
    plain = distance_to_detection(base._replace(detection_fraction=jnp.float32(0.0),
                                                jump_probability=jnp.float32(0.0)))
    mixed = distance_to_detection(base)
    assert mixed[:3].max() < 0.5 * plain[:3].min(), (mixed, plain)


def test_adaptive_likelihood_width_scales_the_invert_variance_and_fixed_is_the_papers(
        trained, test_seq):
    _, m, _ = trained
    v = m.train_descriptors[7] + 0.05
    x = tracker.inverse(m, v)
    params = tracker.default_params()
    tr = tracker.make_tracker(m, test_seq.rig, test_seq.grid)
    assert tr.likelihood == "adaptive"
    widths = {how: float(tracker.likelihood_width(dataclasses.replace(tr, likelihood=how),
                                                  params, v, x))
              for how in tracker.LIKELIHOODS}
    assert widths["fixed"] == pytest.approx(float(params.nu))
    assert widths["adaptive"] == pytest.approx(
        2 * float(params.nu_scale) * float(gpdm.invert_variance(m.gpdm, v, x)), rel=1e-5)
    # A training descriptor, explained exactly: the floor, not zero.
    x_train = tracker.inverse(m, m.train_descriptors[7])
    exact = float(tracker.likelihood_width(tr, params, m.train_descriptors[7], x_train))
    assert tracker.MIN_LIKELIHOOD_WIDTH <= exact < widths["adaptive"]


def test_visual_hull_constraint_carves_and_penalises_as_equations_8_and_9():
    # Two bins: counts [3, 4], hull radii [0.30, 0.10]. The particle's volume lies
    # inside the hull in bin 0 (0.20 < 0.30: a phantom to carve) and outside it in
    # bin 1 (0.15 > 0.10: penalised by 0.05).
    v = jnp.array([3.0, 4.0, 0.30, 0.10])
    f = jnp.array([[9.0, 9.0, 0.20, 0.15]])
    for c, c_in, carved_r0 in ((1.0, 0.0, 0.20),           # full carving onto r_rv
                               (1.0, 1.0, 0.30),           # a reliable input: none
                               (0.5, 0.5, 0.30 - 0.10 * 0.25)):
        carved, penalty = tracker.visual_hull_constraint(v, f, jnp.array([c]), c_in, 0.1)
        np.testing.assert_allclose(carved[0], [3.0, 4.0, carved_r0, 0.10], rtol=1e-6)
        np.testing.assert_allclose(penalty, [0.05 + 0.1], rtol=1e-6)


def _likelihood_inputs(m, frame: int, scale: float, seed: int):
    """Ten particles near training latents, a training descriptor scaled by `scale`,
    its RVM and refined f^-1, and the default params without carving (w_input 1e6)."""
    rng = np.random.default_rng(seed)
    particles = jnp.asarray(np.asarray(m.train_latent)[::6]
                            + 0.05 * rng.standard_normal((10, m.latent_dim)), jnp.float32)
    v = jnp.asarray(m.train_descriptors[frame]) * scale
    x_rvm, _ = rvm.predict(m.inverse_map, v)
    params = tracker.default_params()._replace(w_input=jnp.float32(1e6))
    return particles, v, x_rvm, tracker.inverse(m, v), params


def test_m5_likelihood_without_carving_is_m4s_less_the_log_penalty(trained):
    # w_input = 1e6 pins c(f^-1(v)) to 1 - 1e-6: the carving moves nothing, so (6)
    # of M5 is M4's minus log P_i, with P_i of (8) summed here by numpy over the
    # radius bins of each particle's f(x_i).
    _, m, _ = trained
    particles, v, x_rvm, x_in, params = _likelihood_inputs(m, 7, 0.97, 3)
    nu = jnp.float32(0.05)
    m4, m5 = (np.asarray(tracker.log_likelihood(m, params, meth, v, x_rvm, x_in, nu, particles))
              for meth in ("M4", "M5"))
    f = np.asarray(jax.vmap(lambda x: gpdm.mu_V(m.gpdm, x))(particles))
    c = np.exp(-np.asarray(jax.vmap(lambda x: gpdm.sigma2_V(m.gpdm, x))(particles)))
    nb = v.shape[0] // 2
    penalty = np.sum(np.maximum(f[:, nb:] - np.asarray(v)[nb:], 0), 1) + 0.1
    assert np.ptp(penalty) > 0.01                      # the particles differ in (8)
    distance = np.sum((np.asarray(x_in) - np.asarray(particles)) ** 2, 1)
    np.testing.assert_allclose(m4, -distance / 0.05 + np.log(c), rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(m5, m4 - np.log(penalty), rtol=1e-4, atol=1e-3)
    with pytest.raises(ValueError, match="only M4 and M5"):
        tracker.log_likelihood(m, params, "M3", v, x_rvm, x_in, nu, particles)


def test_refined_inverse_finds_the_training_latents_better_than_the_rvm(trained):
    # Each training descriptor came from its own latent point of the GPDM: the refined
    # f^-1 (the GPDM's observation map inverted) lands well within the trajectory's
    # spacing of it; the RVM, which averages over its relevance vectors, farther.
    _, m, _ = trained
    X = np.asarray(m.train_latent)
    gap = {how: np.linalg.norm(np.asarray(jax.vmap(lambda v, how=how: tracker.inverse(m, v, how))(
        m.train_descriptors)) - X, axis=1) for how in tracker.INVERSES}
    np.testing.assert_allclose(gap["rvm"], np.linalg.norm(np.asarray(jax.vmap(
        lambda v: rvm.predict(m.inverse_map, v)[0])(m.train_descriptors)) - X, axis=1))
    spacing = np.median(np.sort(np.linalg.norm(X[:, None] - X[None], axis=-1), 1)[:, 1])
    assert np.median(gap["refined"]) < 0.5 * np.median(gap["rvm"])
    assert np.max(gap["refined"]) < 0.25 * spacing


def test_the_default_carving_share_is_substantial_where_the_papers_w_is_inert(trained, test_seq):
    # (9) moves r_vh by (1 - c(f^-1(v))) c(x_i) of the gap. sigma_V^2 of our
    # unit-variance kernel lies in [0, 1], so the paper's w = 10 caps that share at
    # 1 - e^-0.1; the default w_input must carve a test subject's hull for real.
    _, m, _ = trained
    tr = tracker.make_tracker(m, test_seq.rig, test_seq.grid, body_height=test_seq.subject.height)
    w_default = float(tracker.default_params().w_input)
    shares = {w_default: [], 10.0: []}

    @eqx.filter_jit
    def input_variance(silhouettes):
        V, valid, _ = tracker._observe(tr, silhouettes)
        k, _ = tracker._choose_orientation(tr, tracker.default_params(),
                                           tracker._training_scores(tr, V), True, 0, 0.0)
        return gpdm.sigma2_V(m.gpdm, tracker.inverse(m, V[k], tr.inverse)), valid

    for t in range(0, test_seq.n_frames, 4):
        s2, valid = input_variance(jnp.asarray(test_seq.frame_silhouettes(t)))
        s2 = float(s2)
        assert valid and 0.0 <= s2 <= 1.0
        for w, share in shares.items():
            share.append(1 - np.exp(-s2 / w))
    assert np.median(shares[w_default]) > 0.1, shares
    assert np.median(shares[10.0]) < 0.02, shares


def test_overflowing_carving_lists_are_flagged_per_frame_and_warned(trained, test_seq):
    """A partial-cell list too short for the hull: a frame is flagged exactly when the
    hull (carved with the default lists) needs more partial cells than the list holds,
    and run_sequence warns."""
    from jaxvh import carve, evaluate
    _, m, _ = trained
    short = 2800     # this walk's frames need 2500-3200 partial cells
    tr = tracker.make_tracker(m, test_seq.rig, test_seq.grid, method="M1",
                              body_height=test_seq.subject.height, max_partial=short,
                              max_coarse=2048, max_tests=16384)   # the others at their defaults
    default_plan = carve.plan(test_seq.rig, test_seq.grid)
    carve_jit = eqx.filter_jit(carve.carve)
    need = np.array([int(carve_jit(default_plan, jnp.asarray(test_seq.frame_silhouettes(t))).n_partial)
                     for t in range(test_seq.n_frames)])
    assert (need > short).any() and (need <= short).any()
    with pytest.warns(UserWarning, match="overflowed the carving lists"):
        out = evaluate.run_sequence(tr, tracker.default_params(), jax.random.key(0), test_seq,
                                    progress=False)
    np.testing.assert_array_equal(out["overflow"], need > short)


def test_orientation_scores_are_the_best_cross_correlation_with_a_training_descriptor(
        trained, test_seq):
    # Oracle: numpy, the paper's NCC (no mean removal) of each candidate with each
    # training descriptor, best per candidate.
    _, m, _ = trained
    tr = tracker.make_tracker(m, test_seq.rig, test_seq.grid, body_height=test_seq.subject.height)
    V, _, _ = tracker._observe(tr, jnp.asarray(test_seq.frame_silhouettes(5)))
    a = np.asarray(V, np.float64)
    b = np.asarray(m.train_descriptors, np.float64)
    ncc = (a @ b.T) / np.sqrt((a * a).sum(1)[:, None] * (b * b).sum(1)[None])
    assert np.ptp(ncc.max(1)) > 1e-3             # the candidates differ
    np.testing.assert_allclose(np.asarray(tracker._training_scores(tr, V)), ncc.max(1),
                               rtol=1e-5)


def test_a_rival_orientation_takes_over_when_its_evidence_passes_the_margin(trained, rig, grid):
    """Candidates scored 0.95 within the window and 0.95 + g at the rival, 32 steps
    away, frame after frame: the evidence after k frames is the geometric sum
    g (1 - gamma^k) / (1 - gamma), so theta-hat jumps at the first k where that exceeds
    the margin, and never for a g whose limit g / (1 - gamma) stays under it."""
    _, m, _ = trained
    tr = tracker.make_tracker(m, rig, grid)
    n = tr.n_candidates
    gamma, margin = 0.8, 0.05
    params = tracker.default_params()._replace(rival_decay=jnp.float32(gamma),
                                               rival_margin=jnp.float32(margin))
    choose = jax.jit(lambda s, prev, e: tracker._choose_orientation(tr, params, s, False, prev, e))
    for gain in (0.004, 0.012, 0.03, 0.2):
        scores = np.full(n, 0.5, np.float32)
        scores[[3, 4, 5]] = [0.93, 0.95, 0.94]       # the window's best: 4
        scores[36] = 0.95 + gain                     # the rival
        evidence, prev, jumped = 0.0, 4, None
        for k in range(1, 40):
            prev, evidence = choose(jnp.asarray(scores), prev, evidence)
            if int(prev) != 4:
                jumped = k
                break
        geometric = [gain * (1 - gamma**k) / (1 - gamma) for k in range(1, 40)]
        expected = next((k + 1 for k, e in enumerate(geometric) if e > margin), None)
        assert jumped == expected and (expected is None) == (gain / (1 - gamma) <= margin)
        if jumped is not None:
            assert int(prev) == 36 and float(evidence) == 0.0
    # A rival that loses adds negative evidence, and the window's best stays.
    scores = np.full(n, 0.5, np.float32)
    scores[4], scores[36] = 0.95, 0.9
    prev, evidence = choose(jnp.asarray(scores), 4, 0.03)
    assert int(prev) == 4 and np.isclose(float(evidence), gamma * 0.03 - 0.05)


def test_a_heading_turned_back_to_front_is_recovered_by_the_rival(trained, test_seq):
    """The state's orientation turned by 180 degrees after the first frame: with the
    rival the heading is back (under 30 degrees off the mocap root's) within 12
    frames (10 on this walk) and stays; with the window alone (a margin no evidence
    reaches) it stays turned for all 23 frames."""
    from jaxvh.model import heading
    _, m, _ = trained
    tr = tracker.make_tracker(m, test_seq.rig, test_seq.grid, method="M1",
                              body_height=test_seq.subject.height)
    frames = [jnp.asarray(test_seq.frame_silhouettes(t)) for t in range(test_seq.n_frames)]
    truth = heading(test_seq.root_rotation)

    def turned_frames(params):
        state = tracker.init(tr, params, jax.random.key(0), frames[0])
        state = state._replace(theta_step=(state.theta_step + tr.n_candidates // 2)
                               % tr.n_candidates, lost=jnp.bool_(False))
        err = []
        for t, f in enumerate(frames[1:], 1):
            state, est = tracker.step_jit(tr, params, state, f)
            err.append(np.degrees(np.abs((-float(est.theta) - truth[t] + np.pi)
                                         % (2 * np.pi) - np.pi)))
        err = np.array(err)
        return int(np.argmax(err < 30)) if (err < 30).any() else len(err), err

    with_rival, err = turned_frames(tracker.default_params())
    alone, _ = turned_frames(tracker.default_params()._replace(rival_margin=jnp.float32(1e9)))
    assert with_rival <= 12 and np.median(err[with_rival:]) < 15, err
    assert alone == len(err)          # the window alone never turns it back here


@pytest.mark.parametrize("max_gap", [0, 2])
def test_a_gap_longer_than_max_gap_loses_the_track_and_a_good_frame_finds_it(trained, test_seq,
                                                                              max_gap):
    _, m, _ = trained
    tr = tracker.make_tracker(m, test_seq.rig, test_seq.grid, method="M4", n_particles=16,
                              body_height=test_seq.subject.height, max_gap=max_gap)
    params = tracker.default_params()
    good = jnp.asarray(test_seq.frame_silhouettes(0))
    state = tracker.init(tr, params, jax.random.key(0), good)
    assert not bool(state.lost)
    seen = []
    for f in [jnp.zeros_like(good)] * 3 + [good]:
        state, est = tracker.step_jit(tr, params, state, f)
        seen.append((int(state.missed), bool(state.lost), bool(est.valid)))
    lost_after = [missed > max_gap for missed in (1, 2, 3)]
    assert seen == [(1, lost_after[0], False), (2, lost_after[1], False),
                    (3, lost_after[2], False), (0, False, True)]


def test_hull_templates_are_the_hulls_descriptors_at_the_true_heading(trained):
    """Oracle: the descriptor of the dense reference hull (`carve.dense_visual_hull`,
    `model.volume_descriptor`) at the candidate orientation nearest each frame's true
    heading; an empty frame gives no template; with_hull_templates scores against
    the training descriptors and those (numpy NCC)."""
    import types

    from jaxvh import carve
    seq, m, _ = trained
    tr = tracker.make_tracker(m, seq.rig, seq.grid, body_height=seq.subject.height)
    frames = [0, 17, 33]
    sil = lambda t: (np.zeros_like(seq.frame_silhouettes(0)) if t == 1
                     else seq.frame_silhouettes(frames[t if t < 1 else t - 1]))
    few = types.SimpleNamespace(root_rotation=seq.root_rotation[[0, 0, 17, 33]],
                                frame_silhouettes=sil)
    templates = tracker.hull_templates(tr, few)
    assert templates.shape == (3, m.train_descriptors.shape[1])
    step = 2 * np.pi / tr.n_candidates
    for row, t in zip(templates, frames):
        theta = -model.heading(seq.root_rotation[t:t + 1])[0]
        hull = carve.dense_visual_hull(seq.rig, seq.grid, seq.frame_silhouettes(t))
        expected = model.volume_descriptor(seq.grid, hull, float(seq.subject.height),
                                           np.round(theta / step) * step)
        # The fine histogram's shifts bin a voxel on a bin's edge either side (as
        # test_descriptor's cloud test allows, 2e-3): a few bins move by a voxel's share.
        off = np.abs(row - expected)
        assert np.mean(off < 2e-3) > 0.97 and off.max() < 0.01, off.max()
        assert tracker._ncc(jnp.asarray(row), jnp.asarray(expected, jnp.float32)) > 0.999

    both = tracker.with_hull_templates(tr, few)
    V, _, _ = tracker._observe(both, jnp.asarray(seq.frame_silhouettes(5)))
    a = np.asarray(V, np.float64)
    b = np.concatenate([np.asarray(m.train_descriptors, np.float64), templates])
    ncc = (a @ b.T) / np.sqrt((a * a).sum(1)[:, None] * (b * b).sum(1)[None])
    np.testing.assert_allclose(np.asarray(tracker._training_scores(both, V)), ncc.max(1),
                               rtol=1e-5)
    with pytest.raises(ValueError, match="no frame"):
        tracker.hull_templates(tr, types.SimpleNamespace(
            root_rotation=seq.root_rotation[:1], frame_silhouettes=lambda t: sil(1)))
    # A hull that overflows the carving lists gives no template, and says so.
    short = tracker.make_tracker(m, seq.rig, seq.grid, max_partial=64, max_coarse=64)
    with pytest.warns(UserWarning, match="1 frames of the template sequence overflowed"), \
            pytest.raises(ValueError, match="no frame"):
        tracker.hull_templates(short, types.SimpleNamespace(
            root_rotation=seq.root_rotation[:1], frame_silhouettes=lambda t: sil(0)))
    with pytest.raises(ValueError, match="rig is not the tracker's"):
        tracker.hull_templates(tr, seq._replace(rig=seq.rig.subset([0, 2, 4, 6])))


def test_mirror_partners_pair_each_training_pose_with_its_mirror_image(trained):
    """Oracle: the training subject's mocap angles, mirrored (`mocap.mirror_angles`,
    checked against the reflected body's forward kinematics) and matched to the nearest
    mocap frame; the tracker pairs from the model's reconstructed poses instead."""
    seq, m, _ = trained
    tr = tracker.make_tracker(m, seq.rig, seq.grid, mirror_mode=True)
    X = np.asarray(m.train_latent)
    got = np.argmin(np.sum((np.asarray(tr.mirror_partners)[:, None] - X[None]) ** 2, -1), 1)
    A = np.asarray(seq.joint_angles, np.float64)
    mirrored = synth.mocap.mirror_angles(A, seq.joint_names)
    want = np.argmin(np.mean((mirrored[:, None] - A[None]) ** 2, -1), 1)
    assert np.mean(np.abs(got - want) <= 1) > 0.8
    gap = lambda k: np.sqrt(np.mean((mirrored - A[k]) ** 2, 1))   # from the mirrored pose
    assert np.median(gap(got)) < np.median(gap(np.arange(len(A)))) / 2


def test_mirror_mode_likelihood_is_the_mixture_of_both_modes(trained):
    """log_likelihood with the mirror mode is, by numpy, logaddexp of the Gaussian term at
    f^-1 and the weighted one at b (M4; M5 without carving: the same less log P_i), and
    the mode's weight is the residuals' evidence at the adaptive width's scale."""
    seq, m, _ = trained
    tr = tracker.make_tracker(m, seq.rig, seq.grid, mirror_mode=True)
    particles, v, x_rvm, x_in, params = _likelihood_inputs(m, 20, 0.98, 4)
    b, log_w = tracker.mirror_mode(tr, params, v, x_in)
    W = np.exp(np.asarray(m.gpdm.log_w))
    r = lambda x: np.sum((W * (np.asarray(v) - np.asarray(gpdm.mu_V(m.gpdm, x)))) ** 2)
    D, d = v.shape[0], m.latent_dim
    want = min(-(r(b) - r(x_in)) * (D - d) / (2 * 15.0 * r(x_in)), 0.0)
    np.testing.assert_allclose(log_w, want, rtol=1e-3, atol=1e-3)
    X = np.asarray(m.train_latent)
    near = np.argmin(np.sum((X - np.asarray(x_in)) ** 2, 1))
    np.testing.assert_allclose(b, np.asarray(tr.mirror_partners)[near] + np.asarray(x_in)
                               - X[near], atol=1e-6)
    nu = jnp.float32(0.05)
    c = np.exp(-np.asarray(jax.vmap(lambda x: gpdm.sigma2_V(m.gpdm, x))(particles)))
    sq = lambda x: np.sum((np.asarray(x) - np.asarray(particles)) ** 2, 1)
    for log_weight in (log_w, jnp.float32(-0.5)):   # the hull's own weight and a strong one
        m4, m5, m5_alone = (np.asarray(tracker.log_likelihood(
            m, params, meth, v, x_rvm, x_in, nu, particles, modes))
            for meth, modes in (("M4", ((b, log_weight),)), ("M5", ((b, log_weight),)),
                                ("M5", ())))
        mixture = np.logaddexp(-sq(x_in) / 0.05, float(log_weight) - sq(b) / 0.05)
        np.testing.assert_allclose(m4, mixture + np.log(c), rtol=1e-4, atol=1e-3)
        log_penalty = m5_alone - (-sq(x_in) / 0.05 + np.log(c))
        np.testing.assert_allclose(m5, m4 + log_penalty, rtol=1e-4, atol=1e-3)
    assert np.abs(m4 - (-sq(x_in) / 0.05 + np.log(c))).max() > 0.1   # the mode matters


@pytest.mark.parametrize("option, off, on", [("mirror_mode", False, True),
                                             ("direct_mode", False, True),
                                             ("start", "rvm", "direct")])
def test_a_likelihood_option_tracks_without_nan_and_differs(trained, test_seq, option, off, on):
    _, m, _ = trained
    frames = [test_seq.frame_silhouettes(t) for t in range(test_seq.n_frames)]
    est = {}
    for value in (off, on):
        tr = tracker.make_tracker(m, test_seq.rig, test_seq.grid, method="M5",
                                  body_height=test_seq.subject.height, n_particles=64,
                                  **{"mirror_mode": False, "direct_mode": False, option: value})
        est[value] = _run(tr, tracker.default_params(), test_seq, frames)
    assert np.all(np.isfinite(est[on].joint_angles)) and est[on].valid.all()
    assert np.abs(est[on].joint_angles - est[off].joint_angles).max() > 1e-3


def test_direct_mode_is_the_residuals_optimum_from_the_direct_detections_pose(trained):
    """The mode is `gpdm.invert` (tested against scipy's least squares) started at the
    latent point of the training pose nearest M1's angles, found by numpy, and its
    residual is no worse than there; its weight is `mode_weight`'s formula by numpy.
    The three-mode likelihood is scipy's logsumexp of the Gaussian terms."""
    seq, m, _ = trained
    tr = tracker.make_tracker(m, seq.rig, seq.grid, mirror_mode=True, direct_mode=True)
    particles, v, x_rvm, x_in, params = _likelihood_inputs(m, 40, 0.97, 5)
    c = tracker.direct_detection(m, v)
    np.testing.assert_array_equal(tracker.tracker_input(tr, v, x_in), (x_in, c))
    np.testing.assert_array_equal(
        tracker.tracker_input(tracker.with_start(tr, "direct"), v, x_in), (c, x_in))
    log_w = tracker.mode_weight(tr, params, v, x_in, c)
    angles = np.asarray(rvm.predict(m.direct_map, v)[0])
    A, X = np.asarray(m.train_joint_angles), np.asarray(m.train_latent)
    start = X[np.argmin(np.sum((A - angles) ** 2, 1))]
    W = np.exp(np.asarray(m.gpdm.log_w, np.float64))
    res = lambda x: W * (np.asarray(v) - np.asarray(gpdm.mu_V(m.gpdm, jnp.asarray(x, jnp.float32))))
    np.testing.assert_allclose(c, gpdm.invert(m.gpdm, v, jnp.asarray(start)), atol=1e-6)
    r = lambda x: np.sum(res(x) ** 2)
    assert r(c) < r(start) and np.linalg.norm(c - start) > 1e-3   # it moved, downhill
    D, d = v.shape[0], m.latent_dim
    np.testing.assert_allclose(log_w, min(-(r(c) - r(x_in)) * (D - d) / (2 * 15.0 * r(x_in)),
                                          0.0), rtol=1e-3, atol=1e-3)
    b, _ = tracker.mirror_mode(tr, params, v, x_in)
    modes = ((b, jnp.float32(-0.3)), (c, jnp.float32(-0.7)))
    got = np.asarray(tracker.log_likelihood(m, params, "M4", v, x_rvm, x_in, jnp.float32(0.05),
                                            particles, modes))
    sq = lambda x: np.sum((np.asarray(x) - np.asarray(particles)) ** 2, 1)
    reliability = np.exp(-np.asarray(jax.vmap(lambda x: gpdm.sigma2_V(m.gpdm, x))(particles)))
    terms = np.stack([-sq(x_in) / 0.05, -0.3 - sq(b) / 0.05, -0.7 - sq(c) / 0.05])
    np.testing.assert_allclose(got, scipy.special.logsumexp(terms, 0) + np.log(reliability),
                               rtol=1e-4, atol=1e-3)


def test_start_direct_seeds_around_the_direct_detection(trained, test_seq):
    """With start="direct" the first frame's particles are drawn around the refinement
    (`gpdm.invert`) from the training pose nearest M1's angles, found by numpy, and with
    "rvm" around the one from the inverse RVM's prediction; on a frame where the two
    differ (M1-M3 read neither start)."""
    _, m, _ = trained
    A, X = np.asarray(m.train_joint_angles), np.asarray(m.train_latent)
    tr = tracker.make_tracker(m, test_seq.rig, test_seq.grid, method="M5",
                              body_height=test_seq.subject.height, n_particles=16)
    params = tracker.default_params()
    # Compiled once, as the tracker's own step is (eager, each frame costs seconds).
    m1_angles = jax.jit(lambda v: rvm.predict(m.direct_map, v)[0])
    invert = jax.jit(lambda v, x0: gpdm.invert(m.gpdm, v, x0))
    refine = jax.jit(lambda v: tracker.inverse(m, v))
    for t in range(test_seq.n_frames):
        sil = jnp.asarray(test_seq.frame_silhouettes(t))
        state = tracker.init(tr, params, jax.random.PRNGKey(t), sil)
        V, _, _ = tracker._observe_jit(tr, sil)
        v = V[state.theta_step]
        near = np.argmin(np.sum((A - np.asarray(m1_angles(v))) ** 2, 1))
        direct = np.asarray(invert(v, jnp.asarray(X[near])))
        refined = np.asarray(refine(v))
        if np.linalg.norm(direct - refined) > 0.4:
            break
    else:
        pytest.fail("no frame whose two starts' optima differ by 0.4")
    # The seeds' prior is N(x_in, seed_spread^2 I). Where the two optima differ the
    # residual is flat, and jit and eager runs of the refinement part by up to ~0.1.
    gap = lambda state, x: np.linalg.norm(np.asarray(state.prior_means[0]) - x)
    started = tracker.init(tracker.with_start(tr, "direct"), params, jax.random.PRNGKey(t), sil)
    assert int(started.theta_step) == int(state.theta_step)
    assert gap(state, refined) < gap(state, direct) / 2
    assert gap(started, direct) < gap(started, refined) / 2
    with pytest.raises(ValueError, match="start must be one of"):
        tracker.make_tracker(m, test_seq.rig, test_seq.grid, start="inverse")
