import json

import jax
import numpy as np
import pytest

from jaxvh import gpdm, model, rvm, synth


def test_training_descriptors_are_normalised_and_smooth_in_time():
    seq = synth.generate("walk", "tight", 8, 4, subject=1, seed=3, progress=False)
    V = model.training_descriptors(seq, progress=False)
    assert V.shape == (4, 160) and np.all(np.isfinite(V))
    np.testing.assert_allclose(V[:, :80].sum(1), 1.0, rtol=1e-5)
    # Walking forward: the heading barely changes, so neighbouring frames' descriptors
    # are close, far closer than to a different pose of another motion.
    jump = synth.generate("jump", "tight", 8, 1, subject=1, seed=3, progress=False)
    W = model.training_descriptors(jump, progress=False)
    assert np.linalg.norm(V[1] - V[0]) < np.linalg.norm(W[0] - V[0])


def test_heading_is_the_twist_about_the_vertical_even_with_the_forward_axis_vertical():
    from scipy.spatial.transform import Rotation
    rng = np.random.default_rng(0)
    psi = rng.uniform(-np.pi, np.pi, 200)
    # Oracle: R = R_z(psi) S with S a rotation by up to 179 degrees about a random
    # horizontal axis (scipy builds both), whose twist about z is psi by construction.
    axis_angle = rng.uniform(0, 2 * np.pi, 200)
    swing = np.radians(rng.uniform(0, 179, 200))
    rotvec = swing[:, None] * np.stack([np.cos(axis_angle), np.sin(axis_angle),
                                        np.zeros(200)], 1)
    R = (Rotation.from_euler("z", psi[:, None]) * Rotation.from_rotvec(rotvec)).as_matrix()
    np.testing.assert_allclose(np.angle(np.exp(1j * (model.heading(R) - psi))), 0, atol=1e-9)
    # With a pure pitch it is the yaw of the forward axis on the floor, at pitches up to
    # 89.9 degrees too, where that projection is down to 0.002 long.
    R = Rotation.from_euler("ZY", np.stack([psi, np.radians(rng.uniform(-89.9, 89.9, 200))],
                                           1)).as_matrix()
    fwd = R[:, :, 0]
    np.testing.assert_allclose(model.heading(R), np.arctan2(fwd[:, 1], fwd[:, 0]), atol=1e-9)


def test_train_summary_and_maps(trained):
    seq, m, summary = trained
    assert summary["latent_dim"] == 6 and summary["frames"] == 60
    assert 1 <= summary["pose_dim"] <= 28
    # A map is reported full exactly when its relevance vectors and bias fill the slots.
    slots = min(m.config.rvm_capacity, summary["frames"] + 1)
    for name in summary["relevance_vectors"]:
        rvm_map = getattr(m, name)
        used = rvm_map.n_relevance + int(np.isfinite(np.asarray(rvm_map.alpha)[-1]))
        assert (name in summary["rvm_full"]) == (used == slots)
        assert all(np.all(np.isfinite(np.asarray(a)))
                   for a in (rvm_map.weights, rvm_map.cov, rvm_map.noise))
    X = np.asarray(m.gpdm.X)
    # f^-1 maps the training descriptors back near their own latent points.
    Xhat, _ = jax.vmap(lambda v: rvm.predict(m.inverse_map, v))(m.train_descriptors)
    err = np.linalg.norm(np.asarray(Xhat) - X, axis=1)
    spread = np.linalg.norm(X - X.mean(0), axis=1).mean()
    assert np.median(err) < 0.2 * spread
    # The pose chain latent -> pose latent -> joint angles reproduces the training poses.
    Z, _ = jax.vmap(lambda x: rvm.predict(m.pose_map, x))(m.gpdm.X)
    angles = jax.vmap(lambda z: m.pose_pca.mean + z @ m.pose_pca.components)(Z)
    rms = np.sqrt(np.mean((np.asarray(angles) - seq.joint_angles) ** 2))
    assert rms < 0.5 * np.std(seq.joint_angles, axis=0).mean() + 1.0


def test_model_file_roundtrip(trained, tmp_path):
    _, m, _ = trained
    model.save(m, tmp_path / "m.npz")
    back = model.load(tmp_path / "m.npz")
    leaves, tree = jax.tree.flatten(m)
    back_leaves, back_tree = jax.tree.flatten(back)
    assert tree == back_tree
    for a, b in zip(leaves, back_leaves):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    x = m.gpdm.X[3]
    np.testing.assert_array_equal(gpdm.mu_V(back.gpdm, x), gpdm.mu_V(m.gpdm, x))


def test_a_file_written_before_the_dynamics_order_reads_as_order_1(trained, tmp_path):
    """TrainConfig gained dynamics_order last: a file whose config lacks it (as every
    file written before) decodes with the default, the paper's first order."""
    _, m, _ = trained
    model.save(m, tmp_path / "m.npz")
    with np.load(tmp_path / "m.npz") as data:
        arrays = {k: data[k] for k in data.files}
    header = json.loads(arrays["header"].tobytes())
    config = header["tree"]["fields"]["config"]
    assert config["tuple"][-1] == {"value": 1}
    config["tuple"] = config["tuple"][:-1]
    arrays["header"] = np.frombuffer(json.dumps(header).encode(), np.uint8)
    np.savez(tmp_path / "before.npz", **arrays)
    back = model.load(tmp_path / "before.npz")
    assert back.config.dynamics_order == 1 and back.gpdm.order == 1


def test_auto_keeps_the_dynamics_order_of_the_lower_objective(trained):
    """dynamics_order="auto" fits both orders and keeps the lower negative log
    posterior: its objectives are those of gpdm.fit run on its own with each order."""
    seq, m1, _ = trained
    V = np.asarray(m1.train_descriptors, np.float64)
    m, summary = model.train(seq, model.TrainConfig(gpdm_steps=30), progress=False,
                             descriptors=V)
    alone = {o: gpdm.fit(V, 6, order=o, max_steps=30, progress=False)[1].objective
             for o in (1, 2)}
    assert summary["gpdm_objectives"] == pytest.approx({str(o): f for o, f in alone.items()},
                                                       rel=1e-9)
    best = min(alone, key=alone.get)
    assert summary["dynamics_order"] == best == m.gpdm.order == m.config.dynamics_order
    with pytest.raises(ValueError, match="dynamics_order must be one of"):
        model.train(seq, model.TrainConfig(dynamics_order=3), descriptors=V)


def test_foreign_corrupt_newer_and_older_model_files_are_rejected(trained, tmp_path):
    _, m, _ = trained
    (tmp_path / "text.npz").write_text("hello")
    with pytest.raises(ValueError, match="not a jaxvh model file"):
        model.load(tmp_path / "text.npz")
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(ValueError, match="not a jaxvh model file"):
        model.load(tmp_path / "other.npz")
    model.save(m, tmp_path / "m.npz")
    with np.load(tmp_path / "m.npz") as data:
        arrays = {k: data[k] for k in data.files}
    header = json.loads(arrays["header"].tobytes())
    header["version"] = model.VERSION + 1
    arrays["header"] = np.frombuffer(json.dumps(header).encode(), np.uint8)
    np.savez(tmp_path / "newer.npz", **arrays)
    with pytest.raises(ValueError, match="newer"):
        model.load(tmp_path / "newer.npz")
    header["version"] = model.VERSION - 1
    arrays["header"] = np.frombuffer(json.dumps(header).encode(), np.uint8)
    np.savez(tmp_path / "older.npz", **arrays)
    with pytest.raises(ValueError, match="older than this jaxvh reads"):
        model.load(tmp_path / "older.npz")
    header["version"] = model.VERSION
    header["tree"]["class"] = "os:system"
    arrays["header"] = np.frombuffer(json.dumps(header).encode(), np.uint8)
    np.savez(tmp_path / "evil.npz", **arrays)
    with pytest.raises(ValueError, match="foreign class"):
        model.load(tmp_path / "evil.npz")
    raw = (tmp_path / "m.npz").read_bytes()
    (tmp_path / "cut.npz").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ValueError, match="not a jaxvh model file"):
        model.load(tmp_path / "cut.npz")
