import numpy as np

from jaxvh import demo, synth


def test_skeleton_from_joint_angles_matches_the_studio_joints():
    """Oracle: the studio's own forward kinematics of the clip pose (seq.joints)."""
    seq = synth.generate("dance_a", "loose", 8, 5, subject=2, seed=1, progress=False)
    for t in range(seq.n_frames):
        np.testing.assert_allclose(demo.skeleton_world(seq, t, seq.joint_angles[t]),
                                   seq.joints[t], atol=1e-4)
