import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from jaxvh import gpdm, synth, tracker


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


@pytest.mark.parametrize("method, orientation",
                         [(m, "training") for m in tracker.METHODS] + [("M5", "particles")])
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
                              body_height=test_seq.subject.height, n_particles=32)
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

    def loss(log_nu, log_noise):
        p = base._replace(nu=jnp.exp(log_nu), process_noise=jnp.exp(log_noise))
        _, est = tracker.track(tr, p, state, frames)
        return jnp.mean((est.joint_angles - truth) ** 2)

    args = (jnp.log(base.nu), jnp.log(base.process_noise))
    g = jax.grad(loss, argnums=(0, 1))(*args)
    assert all(np.isfinite(float(x)) for x in g) and any(abs(float(x)) > 0 for x in g)
    check_grads(loss, args, order=1, modes=("rev",), eps=1e-2, atol=0.05, rtol=0.05)


def test_bad_tracker_settings_are_rejected(trained, test_seq):
    _, m, _ = trained
    with pytest.raises(ValueError, match="method"):
        tracker.make_tracker(m, test_seq.rig, test_seq.grid, method="M9")
    with pytest.raises(ValueError, match="method"):
        tracker.with_method(tracker.make_tracker(m, test_seq.rig, test_seq.grid), "M0")
    with pytest.raises(ValueError, match="orientation"):
        tracker.make_tracker(m, test_seq.rig, test_seq.grid, orientation="compass")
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
    for bad, match in [("nu", "name=<finite number>"), ("nu=abc", "name=<finite number>"),
                       ("nu=inf", "name=<finite number>"), ("speed=2", "unknown tracker")]:
        with pytest.raises(ValueError, match=match):
            tracker.parse_params(bad)


@pytest.mark.parametrize("extra", [0.0, 0.05])
def test_particles_move_by_the_gpdm_dynamics_noise_plus_process_noise(extra, trained, test_seq):
    """From particles all at one training latent point, the predicted particles scatter
    around mu_X with the GPDM's learned dynamics noise variance plus process_noise^2."""
    _, m, _ = trained
    tr = tracker.make_tracker(m, test_seq.rig, test_seq.grid, method="M5",
                              body_height=test_seq.subject.height, n_particles=512)
    params = tracker.default_params()._replace(process_noise=jnp.float32(extra))
    frame = test_seq.frame_silhouettes(0)
    x0 = m.gpdm.X[10]
    state = tracker.init(tr, params, jax.random.key(1), frame)
    state = state._replace(particles=jnp.broadcast_to(x0, state.particles.shape))
    new, est = tracker.step_jit(tr, params, state, jnp.asarray(frame))
    assert bool(est.valid)
    moved = np.asarray(new.particles, np.float64) - np.asarray(gpdm.mu_X(m.gpdm, x0))
    expected = float(m.gpdm.dyn.kernel.noise()) + extra**2
    assert np.abs(moved.mean(0)).max() < 4 * np.sqrt(expected / len(moved))
    assert np.var(moved) == pytest.approx(expected, rel=0.1)     # 3072 samples: +-2.6 %
