import jax.numpy as jnp
import mirror_modes  # experiments/, on the tests' path (pyproject.toml)
import numpy as np

from jaxvh import descriptor as D


def test_mirror_descriptor_is_the_descriptor_of_the_reflected_volume(rng):
    """Points reflected about the vertical plane through the axis along the forward
    axis of orientation theta (world azimuth -theta) give the reflected descriptor."""
    axis, H, theta = np.array([0.3, -0.2]), 1.7, 0.4
    pts = np.column_stack([axis + rng.normal(0, 0.25, (500, 2)), rng.uniform(0, 2, 500)])
    u = np.array([np.cos(-theta), np.sin(-theta)])        # the forward axis, world xy
    rel = pts[:, :2] - axis
    reflected = pts.copy()
    reflected[:, :2] = axis + 2 * (rel @ u)[:, None] * u - rel
    w = jnp.ones(500)
    base = D.descriptor(jnp.asarray(pts), w, jnp.asarray(axis), H, theta)
    want = D.descriptor(jnp.asarray(reflected), w, jnp.asarray(axis), H, theta)
    np.testing.assert_allclose(mirror_modes.mirror_descriptor(base), want, atol=1e-6)
    assert np.abs(np.asarray(base) - np.asarray(want)).max() > 1e-3


def test_summary_counts_by_hand():
    frames = {"partner_deg": np.array([1.0, 2.0, 9.0]),
              "swapped": np.array([1, 1, 0, 0, np.nan]),
              "err_a": np.array([30.0, 20.0, 5.0, 4.0, 9.0]),
              "err_desc": np.array([10.0, 25.0, 6.0, 3.0, 1.0]),
              "err_pose": np.array([40.0, 40.0, 40.0, 40.0, 1.0]),
              "ratio_desc": np.array([1.0, 3.0, 2.0, 8.0, 1.0]),
              "ratio_pose": np.array([4.0, 4.0, 4.0, 4.0, 1.0]),
              "logw_desc": np.array([0.0, -5.0, -1.0, -9.0, 0.0]),
              "logw_pose": np.array([-4.0, -4.0, -4.0, -4.0, 0.0]),
              "err_refined": np.array([25.0, 30.0, 5.0, 5.0, 1.0]),
              "ratio_refined": np.array([0.5, 0.5, 0.5, 0.5, 1.0]),
              "logw_refined": np.array([0.0, 0.0, 0.0, 0.0, 0.0]),
              "err_truth": np.array([2.0, 2.0, 1.0, 6.0, 1.0]),
              "ratio_truth": np.array([0.5, 1.5, 3.0, 2.0, 1.0]),
              "logw_truth": np.array([1.0, -1.0, -2.0, -1.0, 0.0])}
    got = mirror_modes.summary(frames)
    assert got["mirror_partner_deg"] == 2.0
    assert got["swapped"]["frames"] == 2 and got["straight"]["frames"] == 2
    assert got["swapped"]["rms_a"] == round(np.sqrt((900 + 400) / 2), 2)
    assert got["swapped"]["desc"] == {"rms": round(np.sqrt((100 + 625) / 2), 2),
                                      "better_pct": 50.0, "median_ratio": 2.0,
                                      "weight_over_5pct": 50.0}
    assert got["straight"]["desc"]["better_pct"] == 50.0
    assert got["straight"]["pose"] == {"rms": 40.0, "better_pct": 0.0, "median_ratio": 4.0,
                                       "weight_over_5pct": 0.0}
    assert got["swapped"]["truth"] == {"rms": 2.0, "better_pct": 100.0, "median_ratio": 1.0,
                                       "weight_over_5pct": 100.0}
    assert got["straight"]["truth"]["better_pct"] == 50.0
    assert got["swapped"]["refined"]["better_pct"] == 50.0
    assert got["straight"]["refined"] == {"rms": 5.0, "better_pct": 0.0, "median_ratio": 0.5,
                                          "weight_over_5pct": 100.0}
    none_swapped = mirror_modes.summary(frames | {k: v[2:4] for k, v in frames.items()
                                                       if k != "partner_deg"})
    assert none_swapped["swapped"] == {"frames": 0} and none_swapped["straight"]["frames"] == 2


def test_figure_draws_every_ratio(tmp_path):
    """Ratios far outside the default range widen the bins instead of falling off."""
    frames = {"swapped": np.array([1.0, 0.0, 0.0]), "ratio_desc": np.array([1e-3, 2.0, 1e4]),
              "ratio_pose": np.array([1.0, 3.0, 5.0]), "ratio_refined": np.array([1.0, 1.0, 1.0]),
              "ratio_truth": np.array([1e-4, 1.0, 1.0])}
    edges = mirror_modes.ratio_bins(frames)
    assert edges[0] == -4.0 and edges[-1] == 4.0 and len(edges) == 51
    assert mirror_modes.ratio_bins({k: v[1:2] for k, v in frames.items()})[[0, -1]].tolist() \
        == [-0.5, 2.0]
    mirror_modes.figure(frames, "walking-crawl-loose-c8", tmp_path / "m.png")
    assert (tmp_path / "m.png").stat().st_size > 0
