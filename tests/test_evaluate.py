import jax
import numpy as np
import pytest

from jaxvh import evaluate, model, synth, tracker
from jaxvh.synth import mocap


def _rodrigues(r_deg):
    """(3,) rotation vector, degrees -> (3, 3) matrix, the textbook formula."""
    r = np.radians(np.asarray(r_deg, np.float64))
    a = np.linalg.norm(r)
    if a < 1e-12:
        return np.eye(3)
    k = r / a
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K


def _angle_from_trace(R1, R2):
    return np.degrees(np.arccos(np.clip((np.trace(R1.T @ R2) - 1) / 2, -1, 1)))


def test_rms_matches_constructed_errors():
    true = np.zeros((4, 2))
    est = np.tile([3.0, 4.0], (4, 1))
    assert evaluate.rms_deg(est, true) == pytest.approx(np.sqrt(12.5))
    np.testing.assert_allclose(evaluate.rms_per_frame(est, true), np.sqrt(12.5))
    # A constant offset c on every component is an RMS error of |c|.
    rng = np.random.default_rng(0)
    t = rng.normal(size=(10, 28))
    assert evaluate.rms_deg(t - 2.5, t) == pytest.approx(2.5)
    with pytest.raises(ValueError, match="one shape"):
        evaluate.rms_deg(np.zeros((3, 28)), np.zeros((4, 28)))


def test_rotation_angle_matches_known_pairs():
    # Quarter turns about x and about y differ by a 120-degree rotation.
    assert evaluate.rotation_angle_between([90, 0, 0], [0, 90, 0]) == pytest.approx(120)
    # About one axis the angle is the difference; 200 and -160 deg are one rotation.
    assert evaluate.rotation_angle_between([0, 0, 30], [0, 0, 75]) == pytest.approx(45)
    assert evaluate.rotation_angle_between([0, 0, 200], [0, 0, -160]) == pytest.approx(0, abs=1e-6)
    assert evaluate.rotation_angle_between([10, -20, 5], [10, -20, 5]) == pytest.approx(0, abs=1e-6)


def test_rotation_angle_matches_matrix_trace_formula(rng):
    r1 = rng.uniform(-150, 150, size=(50, 3))
    r2 = rng.uniform(-150, 150, size=(50, 3))
    expected = [_angle_from_trace(_rodrigues(a), _rodrigues(b)) for a, b in zip(r1, r2)]
    np.testing.assert_allclose(evaluate.rotation_angle_between(r1, r2), expected, atol=1e-6)


def test_joint_layout_matches_mocap():
    spherical, hinges = evaluate.joint_layout(mocap.JOINT_NAMES)
    assert len(spherical) == len(mocap.SPHERICAL) and len(hinges) == len(mocap.HINGES)
    assert [mocap.JOINT_NAMES[h] for h in hinges] == [j for j in mocap.CLIP_ORDER
                                                      if j in mocap.HINGES]
    assert [mocap.JOINT_NAMES[s[0]][:-2] for s in spherical] == [
        j for j in mocap.CLIP_ORDER if j in mocap.SPHERICAL]
    with pytest.raises(ValueError, match="triple"):
        evaluate.joint_layout(["a_x", "a_z", "knee"])


def test_geodesic_matches_hand_computed_mean():
    names = mocap.JOINT_NAMES
    spherical, hinges = evaluate.joint_layout(names)
    true = np.zeros((2, len(names)))
    est = np.zeros((2, len(names)))
    est[0, list(spherical[0])] = [90, 0, 0]         # chest: 90 deg
    true[0, list(spherical[0])] = [0, 90, 0]        # -> 120 deg apart
    est[1, hinges[0]] = -30                         # right knee: 30 deg
    expected = np.array([120, 30]) / (len(spherical) + len(hinges))
    np.testing.assert_allclose(evaluate.geodesic_per_frame(est, true, names), expected)
    assert evaluate.geodesic_deg(est, true, names) == pytest.approx(expected.mean())


def test_heading_error_wraps_the_circle():
    h = np.radians([0.0, 179.0, -90.0])
    fwd = np.stack([np.cos(h), np.sin(h), np.zeros(3)], 1)
    up = np.tile([0.0, 0.0, 1.0], (3, 1))
    R = np.stack([fwd, np.cross(up, fwd), up], axis=2)       # columns forward, left, up
    theta = -np.radians([10.0, -179.0, -90.0])               # heading estimate = -theta
    np.testing.assert_allclose(evaluate.heading_error_deg(theta, R), [10, 2, 0], atol=1e-9)


def test_camera_subset_matches_rendering_four_cameras():
    eight = synth.generate("walk", "loose", 8, 2, subject=1, seed=0, progress=False)
    four = synth.generate("walk", "loose", 4, 2, subject=1, seed=0, progress=False)
    sub = evaluate.camera_subset(eight)
    np.testing.assert_array_equal(sub.packed_silhouettes, four.packed_silhouettes)
    np.testing.assert_array_equal(sub.rig.K, four.rig.K)
    np.testing.assert_array_equal(sub.rig.t, four.rig.t)


def test_limbs_swapped_flags_exchanged_knees_and_elbows():
    names = list(mocap.JOINT_NAMES)
    rk, lk, re, le = (names.index(n) for n in ("right_knee", "left_knee", "right_elbow",
                                                "left_elbow"))
    rng = np.random.default_rng(0)
    true = rng.uniform(-60, 60, size=(6, len(names)))
    true[:, rk], true[:, lk] = -10.0, -90.0            # the knees 80 degrees apart
    true[:, re], true[:, le] = 40.0, 100.0             # the elbows 60 apart
    true[5, le] = 50.0                                 # ... but 10 apart in frame 5
    noise = rng.normal(0, 3, size=true.shape)
    crossed = true.copy()
    crossed[:3, [rk, lk]] = true[:3, [lk, rk]]         # legs swapped in frames 0-2
    crossed[1:4, [re, le]] = true[1:4, [le, re]]       # arms in frames 1-3
    got = evaluate.limbs_swapped(crossed + noise, true, names)
    np.testing.assert_array_equal(got[:, 0], [1, 1, 1, 0, 0, 0])
    np.testing.assert_array_equal(got[:5, 1], [0, 1, 1, 1, 0])
    assert np.isnan(got[5, 1])                         # no side to swap
    assert not np.any(evaluate.limbs_swapped(true + noise, true, names)[:5] == 1)
    with pytest.raises(ValueError, match="right_knee"):
        evaluate.limbs_swapped(true, true, [f"j{i}" for i in range(len(names))])


@pytest.mark.slow
def test_run_sequence_returns_per_frame_arrays():
    train = synth.generate("walk", "loose", 8, 30, subject=0, seed=0, progress=False)
    m, _ = model.train(train, model.TrainConfig(gpdm_steps=30), progress=False)
    seq = evaluate.camera_subset(synth.generate("walk", "loose", 8, 4, subject=1, seed=0,
                                                progress=False))
    tr = tracker.make_tracker(m, seq.rig, seq.grid, method="M5", n_particles=32,
                              body_height=seq.subject.height)
    out = evaluate.run_sequence(tr, tracker.default_params(), jax.random.PRNGKey(0), seq,
                                progress=False)
    assert out["joint_angles"].shape == (4, 28) and out["latent"].shape == (4, m.latent_dim)
    for k in ("theta", "valid", "ess", "overflow", "step_s", "rms_deg", "geodesic_deg",
              "heading_error_deg"):
        assert out[k].shape == (4,), k
    assert out["limbs_swapped"].shape == (4, 2)
    assert np.all(np.isfinite(out["joint_angles"])) and out["valid"].all()
    np.testing.assert_allclose(np.sqrt(np.mean(out["rms_deg"] ** 2)),
                               evaluate.rms_deg(out["joint_angles"], seq.joint_angles))
