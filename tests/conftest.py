import os

import jax
import numpy as np
import pytest

from jaxvh import cameras, carve, model, synth


@pytest.fixture(scope="session", autouse=True)
def compilation_cache(tmp_path_factory):
    """One JAX compilation cache per test run, shared by the xdist workers: a tracker
    that two workers compile compiles once (the default run 12-28 % shorter on one
    2-core machine, 9 % on another: README, *Set up and run*). It lives in the run's
    temporary folder, so every run starts cold, and pytest keeps the last three."""
    root = tmp_path_factory.getbasetemp()
    shared = root.parent if os.environ.get("PYTEST_XDIST_WORKER") else root
    jax.config.update("jax_compilation_cache_dir", str(shared / "jax-compilation-cache"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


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


@pytest.fixture(scope="session")
def trained():
    """A small walking model (60 frames in a skirt, the paper's first-order dynamics):
    (sequence, Model, summary)."""
    seq = synth.generate("walk", "loose", 8, 60, subject=0, seed=0, progress=False)
    m, summary = model.train(seq, model.TrainConfig(gpdm_steps=60, dynamics_order=1),
                             progress=False)
    return seq, m, summary


@pytest.fixture
def x64():
    """Float64 for the tests that check training numerics."""
    with jax.enable_x64(True):
        yield
