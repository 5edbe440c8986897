import numpy as np
import pytest

from jaxvh import cameras, carve


@pytest.fixture
def rig():
    """A small 8-camera studio rig (320x240) that sees the small grid."""
    return cameras.studio_rig(8, width=320, height=240, focal_px=240.0)


@pytest.fixture
def grid():
    """A 1.28 m cube at 20 mm over the centre of the capture area."""
    return carve.Grid((-0.64, -0.64, 0.26), 0.02, (64, 64, 64))


@pytest.fixture
def rng():
    return np.random.default_rng(0)
