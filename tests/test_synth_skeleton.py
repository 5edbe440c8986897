import numpy as np
import pybullet as p
import pytest

from jaxvh.synth import mocap, skeleton


def _pybullet_fk(scale, pose, frames):
    """World joint-frame positions (len(frames), J, 3) of pybullet's own FK, y-up."""
    cid = p.connect(p.DIRECT)
    try:
        body = p.loadURDF(str(skeleton.URDF), [0, 0, 0], globalScaling=scale,
                          useFixedBase=False, flags=p.URDF_MAINTAIN_LINK_ORDER,
                          physicsClientId=cid)
        xyzw = lambda q: [q[1], q[2], q[3], q[0]]
        out = []
        for t in frames:
            p.resetBasePositionAndOrientation(body, pose.root_pos[t] * scale / 0.25,
                                              xyzw(pose.root_rot[t]), physicsClientId=cid)
            for i, j in enumerate(skeleton.JOINTS):
                if j.kind == "spherical":
                    q = pose.rotations[t, mocap.SPHERICAL.index(j.name)]
                    p.resetJointStateMultiDof(body, i, xyzw(q), physicsClientId=cid)
                elif j.kind == "revolute":
                    a = pose.hinges[t, mocap.HINGES.index(j.name)]
                    p.resetJointStateMultiDof(body, i, [a], physicsClientId=cid)
            out.append([p.getLinkState(body, i, computeForwardKinematics=1,
                                       physicsClientId=cid)[4]
                        for i in range(len(skeleton.JOINTS))])
        return np.array(out)
    finally:
        p.disconnect(cid)


@pytest.mark.parametrize("name,height", [("dance_a", skeleton.REFERENCE_HEIGHT),
                                         ("jump", 1.75), ("cartwheel", 1.5)])
def test_fk_matches_pybullet(name, height):
    pose = mocap.resample(mocap.load_clip(name), 40, phase=0.1)
    frames = [0, 13, 27, 39]
    skel = skeleton.make_skeleton(height)
    scale = skeleton.REFERENCE_SCALE * height / skeleton.REFERENCE_HEIGHT
    expected = _pybullet_fk(scale, pose, frames) @ mocap.Y_UP_TO_Z_UP.T
    positions, rotations = skeleton.forward_kinematics(skel, pose)
    np.testing.assert_allclose(np.asarray(positions)[frames], expected, atol=1e-5)
    assert rotations.shape == (40, len(skeleton.JOINTS), 3, 3)


def test_reference_humanoid_is_human_sized():
    assert 1.55 < skeleton.REFERENCE_HEIGHT < 1.7


def test_proportions_keep_the_height():
    a = skeleton.make_skeleton(1.7, legs=1.1, arms=0.9)
    b = skeleton.make_skeleton(1.7)
    assert skeleton._standing_height(a.segment_scale) == pytest.approx(1.7)
    assert a.root_scale > b.root_scale


def test_bad_height_is_rejected():
    with pytest.raises(ValueError, match="height"):
        skeleton.make_skeleton(-1.0)
