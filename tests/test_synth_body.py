import numpy as np
import pytest

from jaxvh import synth
from jaxvh.cameras import FOUR_OF_EIGHT
from jaxvh.carve import dense_visual_hull
from jaxvh.synth import body, mocap, skeleton


def _rest_pose(T, yaw_rate=0.0, hip_swing_from=None, swing_deg=35.0):
    """T frames standing at rest; the root turns at yaw_rate rad/s; from frame
    hip_swing_from both thighs swing forward by swing_deg."""
    t = np.arange(T) / mocap.FPS
    ident = np.tile([1.0, 0, 0, 0], (T, 8, 1))
    if hip_swing_from is not None:
        q = mocap.qexp(np.array([0, 0, np.radians(swing_deg)]))   # about URDF z (right)
        for j in ("right_hip", "left_hip"):
            ident[hip_swing_from:, mocap.SPHERICAL.index(j)] = q
    return mocap.Pose(np.tile([0, 0.9, 0], (T, 1)), mocap.qyaw(yaw_rate * t), ident,
                      np.zeros((T, 4)))


def _frusta(pose):
    skel = skeleton.make_skeleton(1.65)
    P, R = map(np.asarray, skeleton.forward_kinematics(skel, pose))
    return body.skirt_frusta(skel, body.BodyShape(), body.Skirt(), P, R)[:, 0]


def test_skirt_flares_when_the_hips_turn():
    still, turning = _frusta(_rest_pose(60)), _frusta(_rest_pose(60, yaw_rate=5.0))
    assert turning[-1, 7] > still[-1, 7] + 0.08


def test_a_waist_under_the_floor_is_refused():
    pose = _rest_pose(20)
    sunk = pose._replace(root_pos=pose.root_pos - np.array([0.0, 1.2, 0.0]))  # y-up clip
    with pytest.raises(ValueError, match="waist is under the floor at frame 0"):
        _frusta(sunk)


def test_hem_follows_the_legs_with_lag():
    f = _frusta(_rest_pose(90, hip_swing_from=10))
    fwd = f[:, 3] - f[:, 0]               # hem ahead of the waist, world x (forward)
    settled = fwd[-1]
    assert settled > 0.1
    assert fwd[11] < 0.3 * settled        # one frame after the step: still behind
    assert np.max(fwd) > settled          # and it swings past before it settles


@pytest.mark.slow
@pytest.mark.parametrize("motion,clothing", [("dance_a", "loose"), ("walk", "tight")])
def test_visual_hull_on_the_studio_grid_contains_refined_volume(motion, clothing):
    seq = synth.generate(motion, clothing, 8, 31, subject=1, progress=False)
    four = list(FOUR_OF_EIGHT)
    for t in (0, 30):
        ref, sil = seq.refined_volume(t), seq.frame_silhouettes(t)
        h8 = dense_visual_hull(seq.rig, seq.grid, sil)
        h4 = dense_visual_hull(seq.rig.subset(four), seq.grid, sil[four])
        assert (h8 & ref).sum() >= 0.98 * ref.sum() and (h4 & ref).sum() >= 0.98 * ref.sum()
        assert h4.sum() > 1.08 * h8.sum()
