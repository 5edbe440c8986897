import numpy as np
import pytest

from jaxvh.synth import mocap, skeleton


@pytest.mark.parametrize("name", mocap.available())
def test_every_shipped_clip_loads(name):
    clip = mocap.load_clip(name)
    pose = mocap.resample(clip, 40, speed=1.1, phase=0.3)
    angles = mocap.joint_angles(pose)
    assert angles.shape == (40, 28) and np.all(np.isfinite(angles))
    assert len(mocap.JOINT_NAMES) == 28


def test_short_names_include_the_paper_motions():
    assert {"dance_a", "walk", "jump", "run", "spin"} <= set(mocap.available())


def test_unknown_name_lists_the_clips():
    with pytest.raises(ValueError, match="dance_a"):
        mocap.load_clip("moonwalk")


def test_load_by_path_equals_by_name():
    a = mocap.load_clip("walk")
    b = mocap.load_clip(mocap.motions_dir() / "humanoid3d_walk.txt")
    np.testing.assert_array_equal(a.rotations, b.rotations)


@pytest.mark.parametrize("name", ["walk", "punch"])
def test_samples_at_keyframe_times_equal_the_clip(name):
    clip = mocap.load_clip(name)
    pose = mocap.sample(clip, clip.times[:-1])
    np.testing.assert_allclose(pose.root_pos, clip.root_pos[:-1], atol=1e-12)
    same_sign = lambda q, r: np.abs(np.sum(q * r, -1))
    np.testing.assert_allclose(same_sign(pose.rotations, clip.rotations[:-1]), 1, atol=1e-12)
    np.testing.assert_allclose(pose.hinges, clip.hinges[:-1], atol=1e-12)


def test_slerp_midpoint_of_known_pair():
    a = mocap.qexp(np.array([0.0, 0.0, 0.0]))
    b = mocap.qexp(np.array([0.0, 0.0, np.pi / 2]))
    mid = mocap.slerp(a, b, 0.5)
    np.testing.assert_allclose(mid, mocap.qexp(np.array([0.0, 0.0, np.pi / 4])), atol=1e-12)
    # shortest path: -b is the same rotation
    np.testing.assert_allclose(mocap.slerp(a, -b, 0.5), mid, atol=1e-12)


@pytest.mark.parametrize("name", ["walk", "dance_a", "spin"])
def test_loop_is_continuous_across_the_wrap(name):
    clip = mocap.load_clip(name)
    T, eps = clip.duration, 1e-7
    for c in (1, 2):
        before, after = mocap.sample(clip, [c * T - eps]), mocap.sample(clip, [c * T + eps])
        np.testing.assert_allclose(before.root_pos, after.root_pos, atol=1e-5)
        np.testing.assert_allclose(np.abs(np.sum(before.root_rot * after.root_rot, -1)), 1,
                                   atol=1e-8)
        np.testing.assert_allclose(mocap.joint_angles(before), mocap.joint_angles(after),
                                   atol=1e-3)


def test_walk_carries_on_forward():
    clip = mocap.load_clip("walk")
    pose = mocap.resample(clip, 300)
    assert np.linalg.norm(pose.root_pos[-1, [0, 2]] - pose.root_pos[0, [0, 2]]) > 5.0


def test_non_wrapping_clip_plays_back():
    clip = mocap.load_clip("kick")
    assert not clip.loop
    T = clip.duration
    a, b = mocap.sample(clip, [0.3 * T]), mocap.sample(clip, [1.7 * T])
    np.testing.assert_allclose(a.root_pos, b.root_pos, atol=1e-12)


def _swap_sides(names):
    """Index of each name's other side (itself for a joint on the midline)."""
    def other(n):
        return n.replace("right_", "left_") if n.startswith("right_") else n.replace(
            "left_", "right_")
    return [list(names).index(other(n)) for n in names]


def _mirrored_pose(pose: mocap.Pose) -> mocap.Pose:
    """The clip's pose reflected in its own frame (y up, right side towards +z) about
    z = 0, built from quaternions: a rotation about (x, y, z) by alpha becomes one about
    (-x, -y, z) by alpha, sides exchanged."""
    reflect = lambda q: q * np.array([1.0, -1.0, -1.0, 1.0])
    return mocap.Pose(pose.root_pos * np.array([1.0, 1.0, -1.0]), reflect(pose.root_rot),
                      reflect(pose.rotations)[:, _swap_sides(mocap.SPHERICAL)],
                      pose.hinges[:, _swap_sides(mocap.HINGES)])


def test_mirror_angles_is_the_joint_angles_of_the_reflected_body():
    """Oracle: the pose reflected through its quaternions, whose forward kinematics
    (pybullet's, to 1e-5 m: test_skeleton) are the reflected joint positions with the
    sides exchanged; its joint angles are mirror_angles of the clip's."""
    pose = mocap.resample(mocap.load_clip("walk"), 20, phase=0.3)
    mirrored = _mirrored_pose(pose)
    body = skeleton.make_skeleton()
    pos, _ = skeleton.forward_kinematics(body, pose)
    pos_m, _ = skeleton.forward_kinematics(body, mirrored)
    names = [j.name for j in skeleton.JOINTS]
    np.testing.assert_allclose(np.asarray(pos_m)[:, _swap_sides(names)],
                               np.asarray(pos) * np.array([1.0, -1.0, 1.0]), atol=1e-4)
    got = mocap.mirror_angles(mocap.joint_angles(pose), mocap.JOINT_NAMES)
    np.testing.assert_allclose(got, mocap.joint_angles(mirrored), atol=1e-6)
    assert np.abs(got - mocap.joint_angles(pose)).max() > 10   # a walk is not its mirror


def test_mirror_partners_find_the_half_cycle_of_a_symmetric_gait():
    """Frames T/2 apart are each other's mirror image: each partner is exactly there."""
    pose = mocap.resample(mocap.load_clip("walk"), 10, phase=0.1)
    first = mocap.joint_angles(pose)
    angles = np.concatenate([first, mocap.mirror_angles(first, mocap.JOINT_NAMES)])
    partners, dist = mocap.mirror_partners(angles, mocap.JOINT_NAMES)
    np.testing.assert_array_equal(partners, (np.arange(20) + 10) % 20)
    np.testing.assert_allclose(dist, 0, atol=1e-9)
