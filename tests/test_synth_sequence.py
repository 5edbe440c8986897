import numpy as np
import pytest

from jaxvh import carve, synth


@pytest.fixture(scope="module")
def seq():
    return synth.generate("walk", "loose", 4, 6, subject=2, seed=3, progress=False)


def test_sequence_has_the_documented_shapes(seq):
    assert seq.silhouettes.shape == (6, 4, 768, 1024) and seq.silhouettes.dtype == bool
    assert seq.joint_angles.shape == (6, 28) and len(seq.joint_names) == 28
    assert seq.refined_volume(3).shape == seq.grid.shape
    assert seq.root_position.shape == (6, 3) and seq.root_rotation.shape == (6, 3, 3)
    assert seq.silhouettes.any(axis=(2, 3)).all()


def test_save_load_is_bit_exact(seq, tmp_path):
    path = tmp_path / "s.npz"
    synth.save(seq, path)
    back = synth.load(path)
    np.testing.assert_array_equal(back.silhouettes, seq.silhouettes)
    np.testing.assert_array_equal(back.joint_angles, seq.joint_angles)
    np.testing.assert_array_equal(back.refined_volume(5), seq.refined_volume(5))
    for k in ("K", "R", "t", "dist"):
        np.testing.assert_array_equal(getattr(back.rig, k), getattr(seq.rig, k))
    assert back.grid == seq.grid and back.subject == seq.subject
    assert back.provenance == seq.provenance


def test_silhouettes_are_the_renders_of_the_geometry(seq):
    from jaxvh.synth import render
    np.testing.assert_array_equal(render.silhouettes(seq.rig, seq.geometry.frame(2))[0],
                                  seq.frame_silhouettes(2))


def test_subjects_differ_within_the_documented_ranges():
    subjects = [synth.make_subject(k, seed=0) for k in range(6)]
    assert len({s.height for s in subjects}) == 6
    for s in subjects:
        assert 1.65 * 0.9 <= s.height <= 1.65 * 1.1 and 0.85 <= s.speed <= 1.15
    assert synth.make_subject(3, seed=1) == synth.make_subject(3, seed=1)


def test_walk_stays_in_the_capture_area():
    seq = synth.generate("walk", "tight", 8, 90, progress=False)
    assert np.abs(seq.root_position[:, :2]).max() < 0.4
    assert seq.geometry.frusta.shape[1] == 0


def test_bad_requests_name_the_problem(tmp_path):
    with pytest.raises(ValueError, match="clothing"):
        synth.generate("walk", "baggy", 8, 2, progress=False)
    for n in (0, 2.5):
        with pytest.raises(ValueError, match="cameras"):
            synth.generate("walk", "tight", n, 2, progress=False)
    with pytest.raises(ValueError, match="available"):
        synth.generate("moonwalk", "tight", 8, 2, progress=False)
    bad = tmp_path / "x.npz"
    np.savez(bad, meta=np.frombuffer(b'{"format": "other"}', np.uint8))
    with pytest.raises(ValueError, match="not a jaxvh sequence"):
        synth.load(bad)


def test_synth_command_writes_a_file(tmp_path):
    out = tmp_path / "cmd.npz"
    summary = synth.synth_command("jump", "tight", 8, 3, 1, 0, out, progress=False)
    assert out.is_file() and summary["bytes"] == out.stat().st_size
    assert synth.load(out).n_frames == 3


def test_root_rotation_columns_are_forward_left_up(seq):
    R = seq.root_rotation
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-5)
    assert (R[:, 2, 2] > 0.8).all()                   # walking upright: up is +z
    hips = seq.joints[:, 9] - seq.joints[:, 3]        # right hip -> left hip
    assert (np.einsum("ti,ti->t", hips, R[:, :, 1]) > 0).all()


@pytest.mark.parametrize("name", synth.mocap.available())
def test_every_shipped_clip_renders_in_a_skirt(name):
    seq = synth.generate(name, "loose", 4, 2, subject=1, progress=False)
    assert seq.packed_silhouettes.any(axis=(2, 3)).all()
    assert seq.refined_volume(1).any()


def test_six_cameras_render_the_same_body_as_eight():
    """A count that does not divide 8 gets its own ring; the frame's refined volume does
    not depend on the rig, and the 6 cameras' visual hull contains it."""
    six = synth.generate("walk", "loose", 6, 1, subject=1, seed=0, progress=False)
    eight = synth.generate("walk", "loose", 8, 1, subject=1, seed=0, progress=False)
    assert six.packed_silhouettes.shape[1] == 6
    np.testing.assert_array_equal(six.refined_volume(0), eight.refined_volume(0))
    hull = np.asarray(carve.visual_hull(six.rig, six.grid, six.frame_silhouettes(0)))
    refined = six.refined_volume(0)
    assert (hull & refined).sum() >= 0.99 * refined.sum()
    assert hull.sum() > refined.sum()
